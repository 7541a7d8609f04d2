# Example search space for `stereo tune` (4 x 3 = 12 points):
#   stereo tune sample_pairs --space configs/tune_space_example.yaml --out out/tune
# For each config key (dotted, or nested by section) a list of values, or a
# range {from: A, to: B, step: S} (B included). Every value is checked against
# the config schema before any run; configs/default.yaml lists the keys.

matching.window: [7, 9, 11, 15]                       # correlation window side, px; odd
matching.min_score: {from: 0.5, to: 0.7, step: 0.1}   # 0.5, 0.6, 0.7
