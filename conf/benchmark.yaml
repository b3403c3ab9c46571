# eventvla benchmark: the paper's comparison in simulation (schema: eventvla/sim/benchmark.py
# BenchmarkConfig). 9 methods x 4 settings x 20 trials (the paper's count); the pipeline presets
# use fewer (e.g. trials=2 time_limit_s=6 for a smoke run).
defaults:
  - _schema
  - _self_

run_dir: runs/sim
methods: [sync, dynamicvla, rtc, gap0, gap5, gap25, gap45, event, event_oracle]
settings: [static_obstacle, dynamic_obstacle, moving_target, moving_target_static]
trials: 20
workers: 2
