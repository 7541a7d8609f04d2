# A match at every pixel of the first image instead of every second one: the
# keys that differ from configs/default.yaml. Where the first image sees the
# ground foreshortened (steep slopes facing away from it, grazing views) its
# pixels cover several DEM cells each and fewer of them match, and every
# second pixel leaves holes wider than dem.fill_max_px; every pixel fills
# part of them. On the corpus of scripts/bench_corpus.py every scene gets as
# complete or more, and the real Pleiades pair too; on the cells both grids
# fill the heights of most towns err a little more, those of most hills and
# mountains a little less, and the cells it adds are the hard ones, so the
# corpus summary's NMAD lines rise. It is not the default for that, and
# because it takes about twice as long. The figures of both are in
# BENCHMARKS.md:
#   python scripts/bench_run.py --config configs/fine_grid.yaml
#   python scripts/bench_corpus.py --corpus DIR --config configs/fine_grid.yaml
#   stereo run <pair> --out <dir> --config configs/fine_grid.yaml

matching:
  grid_step: 1
