# eventvla calibrate: per-task P90 thresholds + simulated two-consecutive rule
# (schema: eventvla/events/calibrate.py CalibrateConfig, which holds the paper's values: P90, two
# consecutive, the estimator every 2nd control step = 15 Hz at 30 Hz). H and d come from the events.
defaults:
  - _schema
  - _self_
