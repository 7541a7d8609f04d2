# Close-range scenes with large parallax jumps (objects in front of a wall,
# buildings seen obliquely from low altitude): the keys that differ from
# configs/default.yaml. Census costs at the discontinuities spread a nearer
# surface over its background less than NCC does, a smaller window spreads it
# less far, and the wider search reaches across jumps that the coarser levels
# have blurred. The dense stage takes about 1.5 times as long. Measured
# (scripts/bench_match.py, bench_run.py): Middlebury's motorcycle 75.7 % dense
# with 3.3 % of errors > 2 px (default: 78.4 %, 5.5 %); height NMAD on urban
# 0.80 m (default 1.02), on the Pleiades pair 0.36 m (0.39); on the smooth
# hills 0.28 m, where the default's 0.19 m is better.
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  window: 9
  search_radius: 8
  discontinuity_cost: census
  discontinuity_p1: 0.15
  discontinuity_p2: 0.8
