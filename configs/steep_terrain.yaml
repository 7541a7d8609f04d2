# Steep, rough terrain (mountains, steep hills at a fine ground sample
# distance): the keys that differ from configs/default.yaml. There the
# parallax bends within a window, the square window's pixels lie off the
# centre's parallax and its correlation peak wanders; where the field bends,
# the finest level's field is refined by least squares along the lines, each
# pixel's sample following its own parallax (stereo/match/lsq.py). It is not
# the default because the towns of scripts/bench_corpus.py's corpus and the
# real Pleiades pair and triplet (trees, roofs) err more with it; the
# mountains and steep hills err less. The figures are in BENCHMARKS.md:
#   python scripts/bench_run.py --config configs/steep_terrain.yaml
#   python scripts/bench_corpus.py --corpus DIR --mountains --config configs/steep_terrain.yaml
#   stereo run <pair> --out <dir> --config configs/steep_terrain.yaml

matching:
  lsq_sigma: 2.0
