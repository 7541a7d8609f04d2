# Close-range scenes with large parallax jumps (objects in front of a wall):
# the keys that differ from configs/default.yaml. A smaller window spreads a
# nearer surface less far over its background, and the wider search reaches
# across jumps that the coarser levels have blurred. The dense stage takes
# about 1.4 times as long. Measured (scripts/bench_match.py, bench_run.py):
# Middlebury's motorcycle 76.3 % dense with 3.3 % of errors > 2 px (default:
# 75.9 %, 3.7 %). On the aerial pairs the default is as good or better:
# height NMAD on urban 0.79 m (default 0.69), on hills 0.28 m (0.19), on the
# Pleiades pair 0.36 m (0.36).
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  window: 9
  search_radius: 8
