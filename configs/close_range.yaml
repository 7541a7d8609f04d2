# Close-range scenes with large parallax jumps (objects in front of a wall):
# the keys that differ from configs/default.yaml. The wider search reaches
# across jumps that the coarser levels have blurred; the dense stage takes
# longer. The default's window (9 px) is already small enough not to spread
# a nearer surface far over its background. On Middlebury's motorcycle it is
# denser with fewer large errors (scripts/bench_match.py); on the aerial pairs
# the default is better (urban, hills) or about as good (the Pleiades pair):
# python scripts/bench_run.py --config configs/close_range.yaml. The figures
# of both are in BENCHMARKS.md.
# No retries of rejected pixels: behind the objects of such scenes much is
# hidden from one view, and a fifth of what the retries matched on the
# motorcycle was wrong. No fill points around failed grid points either
# (matching.fill_points_px: 0): there they lie beside occlusions, and over a
# quarter of those on the motorcycle are over 2 px wrong.
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  search_radius: 8
  retries: 0
  fill_points_px: 0
