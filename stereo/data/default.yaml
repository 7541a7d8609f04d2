# Default configuration of `stereo`. Every key is listed with its default; a
# config file given with --config may set any subset, and a pair's pair.yaml
# may override keys too. Unknown keys and out-of-range values are rejected.

matching:            # hierarchical area correlation (002 sections 2, 2.1, 3)
  window: 9          # correlation window side in pixels; odd, >= 3
  min_score: 0.6     # least normalised cross-correlation to accept a match; in (-1, 1)
  lr_tolerance: 1.0  # left-right check: max round-trip distance in pixels; > 0
  min_texture: 0.003 # a dense window is textureless below this grey-value standard deviation (images scaled to [0, 1]); >= 0
  grid_step: 2       # dense matching grid spacing in pixels of the first image; >= 1
  pyramid_min_size: 64   # the coarsest pyramid level's short side in pixels; >= 16
  interest_cell: 32  # interest points are spread over square cells of this side (px); >= 4
  interest_per_cell: 4   # at most this many interest points per cell; >= 1
  search_radius: 5   # dense stage: search range along the epipolar lines, px around the prediction at each level; >= 1
  retries: 4         # the finest level's rejected pixels are searched again this many times, from the lowest, highest and nearest accepted parallax around them, then the other search's matches, in turn; >= 0
  fill_points_px: 3  # off-grid pixels this close to a grid point rejected on score, texture or round trip are taken too where their own match is accepted; they enter only the DEM cells no grid match falls in (dem_filled.tif: 2) and move no geometry; 0: off; >= 0
  second_pass_sigma: 1.5  # the finest level is searched again (+-1 px) with windows along its own parallax field smoothed by a Gaussian of this sigma (px), where it bends, away from parallax steps; 0: off; >= 0
  discontinuity_window: 5  # where the parallax jumps, choose again with windows of this side and semi-global aggregation; 0 (off) or odd >= 3
  discontinuity_px: 1.0    # a zone: the parallax ranges over more than this (px) within one window; > 0
  discontinuity_p1: 0.15   # semi-global penalty on a parallax step of one pixel, in units of the cost; >= 0
  discontinuity_p2: 0.8    # semi-global penalty on a larger jump, in units of the cost; >= 0
  discontinuity_bin_px: 500000  # pyramid levels of more pixels than this aggregate on 2x2 bins (a quarter of the time); 0: never; >= 0
  discontinuity_cost: census  # the small windows' cost: census (Hamming distance of census codes, 0 to 1; less fattening) or ncc (1 - NCC, 0 to 2)
  discontinuity_refine_window: 9  # then the sub-pixel parallax near parallax steps is measured again with slanted windows of this side over the pixels on the same surface (off with discontinuity_window 0); 0 (off) or odd >= 3
  window_shape_sigma: 0.0  # > 0: where the parallax field bends within a window away from steps, the sub-pixel parallax is measured again, both ways, with windows sampled along the field smoothed by a Gaussian of this sigma (px), kept where they correlate better than square ones (configs/steep_terrain.yaml); 0: off; >= 0
  lsq_sigma: 0.0  # > 0: where the parallax field bends, the finest level's field is refined by least squares along the epipolar lines, the sums over a Gaussian of this sigma (px), but at the slanted stage's two-plane matches (configs/steep_terrain.yaml); 0: off; >= 0

geometry:            # robust estimation of M_I and Q (002 sections 2.1-2.3)
  ransac_threshold_px: 1.0   # inlier threshold, symmetric epipolar distance in px; > 0
  ransac_confidence: 0.999   # RANSAC stops when this sure of an all-inlier sample; in (0, 1)
  ransac_max_iters: 10000    # RANSAC iteration cap; >= 1
  seed: 0                    # random seed: runs are deterministic for a given seed; >= 0

gcp:                 # absolute orientation from ground control (002 section 2.5)
  reject_blunders: false     # drop GCPs flagged as blunders and solve H again
  blunder_factor: 5.0        # a GCP is a blunder when its residual exceeds this many robust sigmas; > 1
  refine_with_matches: true  # move each GCP's pair of clicks onto the dense match field (parallax from the matcher)

dem:                 # the elevation grid
  resolution: null   # cell size in metres; null: pair.yaml's dem_resolution, else the median ground sample distance
  fill_max_px: 12    # holes up to this many cells across are filled by interpolation (flagged in dem_filled.tif); >= 0
  edge_fill_px: 6    # the band along the images' edges that no window fits is filled this far from the data (flagged in dem_filled.tif); 0: off; >= 0
  median_px: 5      # median filter of the grid, in cells: 0 (off), 3 or 5; keeps steps, removes the matches' noise
  smooth_sigma: 0.0  # Gaussian smoothing of the grid in cells; 0 turns it off

io:                  # reading the inputs (set in the --config file, not in pair.yaml: it applies before the pair is read)
  max_pixels: 400000000  # an image of more pixels is refused from its header, before it is decoded; >= 1

tiling:              # large pairs: geometry once on a coarse level, then the dense matching tile by tile, read by window
  tile_px: 0         # tile side in pixels of the first image; 0: the whole image up to 2 tiles of 1024 px, else tiles the memory ceiling allows; 0 or >= 64
  max_memory_gb: null  # the ceiling the run's processes stay under (stereo run --max-memory); null: half the machine's memory
