# Close-range scenes with large parallax jumps (objects in front of a wall):
# the keys that differ from configs/default.yaml. A smaller window spreads a
# nearer surface less far over its background, and the wider search reaches
# across jumps that the coarser levels have blurred. The dense stage takes
# about 1.4 times as long. Measured (scripts/bench_match.py, bench_run.py):
# Middlebury's motorcycle 76.3 % dense with 3.4 % of errors > 2 px (default:
# 75.9 %, 3.8 %). On the aerial pairs the default is better or as good:
# height NMAD on urban 0.70 m (default 0.60), on hills 0.19 m (0.17), on the
# Pleiades pair 0.341 m (0.344).
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  window: 9
  search_radius: 8
