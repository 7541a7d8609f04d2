# Steep, rough terrain (mountains, steep hills at a fine ground sample
# distance): the keys that differ from configs/default.yaml. There the
# parallax bends within a window, the square window's pixels lie off the
# centre's parallax and its correlation peak wanders; where the field bends,
# windows sampled along it measure the sub-pixel parallax again, both ways,
# and are kept where they correlate better than the square windows. On the
# mountains of scripts/bench_corpus.py --mountains and most hill and mountain
# scenes of its corpus the heights err less; towns, the smooth sample pairs
# and the real Pleiades pair hardly change, and the Pleiades triplet errs a
# little more. It is not the default because two corpus scenes whose ground
# control is noisy swing the orientation the other way, which raises the
# corpus summary's median and worst. The dense stage takes a few seconds more
# per megapixel. The figures of both are in BENCHMARKS.md:
#   python scripts/bench_run.py --config configs/steep_terrain.yaml
#   python scripts/bench_corpus.py --corpus DIR --mountains --config configs/steep_terrain.yaml
#   stereo run <pair> --out <dir> --config configs/steep_terrain.yaml

matching:
  window_shape_sigma: 1.0
