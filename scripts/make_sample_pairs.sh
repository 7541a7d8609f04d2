#!/usr/bin/env bash
# Regenerates the committed synthetic pairs under sample_pairs/ (see sample_pairs/README.md).
# Each pair is a deterministic function of its command line; --force replaces the old folder.
set -euo pipefail
cd "$(dirname "$0")/.."
stereo() { python -m stereo "$@"; }
stereo synth --out sample_pairs/hills --terrain hills --seed 1 --size 1024 --off-nadir 30 --roll-diff 40 --scale 1.2 --force
stereo synth --out sample_pairs/quick --terrain hills --seed 2 --size 256 --gsd 2 --force
stereo synth --out sample_pairs/urban --terrain urban --seed 3 --size 512 --force
