# Close-range scenes with large parallax jumps (objects in front of a wall,
# buildings seen obliquely from low altitude): the keys that differ from
# configs/default.yaml. A smaller window spreads a nearer surface less far
# over its background, and the wider search reaches across jumps that the
# coarser levels have blurred. The dense stage takes about 1.4 times as long.
# Measured (scripts/bench_match.py, bench_run.py): Middlebury's motorcycle
# 75.7 % dense with 3.3 % of errors > 2 px (default: 76.0 %, 3.8 %); height
# NMAD on urban 0.80 m (default 0.93), on the Pleiades pair 0.36 m (0.36);
# on the smooth hills 0.28 m, where the default's 0.22 m is better.
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  window: 9
  search_radius: 8
