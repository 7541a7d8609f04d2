# Close-range scenes with large parallax jumps (objects in front of a wall,
# buildings seen obliquely from low altitude): the keys that differ from
# configs/default.yaml. Census costs at the discontinuities spread a nearer
# surface over its background less than NCC does, and the wider search range
# reaches across jumps that the coarser levels have blurred. About twice the
# dense stage's time. Measured (scripts/bench_match.py, bench_run.py):
# Middlebury's motorcycle 76.7 % dense with 3.4 % of errors > 2 px (default:
# 78.4 %, 5.5 %); height NMAD on urban 0.89 m (default 1.02), on the Pleiades
# pair 0.36 m (0.39); on the smooth hills 0.22 m, where the default's 0.19 m
# is better.
#   stereo run <pair> --out <dir> --config configs/close_range.yaml

matching:
  search_radius: 8
  discontinuity_cost: census
  discontinuity_p1: 0.15
  discontinuity_p2: 0.8
