# eventvla replay-log: open-loop replay of a recorded episode through the bundle
# (schema: eventvla/sim/openloop.py ReplayLogConfig).
defaults:
  - _schema
  - _self_

run_dir: runs/sim
match_window_s: 1.5
