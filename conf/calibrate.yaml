# eventvla calibrate: per-task P90 thresholds + simulated two-consecutive rule
# (schema: eventvla/events/calibrate.py CalibrateConfig). The paper: P90, two consecutive, 15 Hz.
defaults:
  - _schema
  - _self_

decoder_dir: runs/sim/decoder
output_dir: runs/sim/calibration
thresholds_path: runs/sim/thresholds.json
percentile: 90
consecutive: 2
estimator_every: 2      # every 2nd control step = 15 Hz at 30 Hz
