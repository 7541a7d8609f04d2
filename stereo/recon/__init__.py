"""Reconstruction: absolute orientation, world points and their filtering (002 sections 2.4, 2.5)."""
