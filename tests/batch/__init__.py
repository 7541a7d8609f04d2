"""Tests of `stereo batch` and `stereo tune`."""
