# eventvla benchmark: the paper's comparison in simulation (schema: eventvla/sim/benchmark.py
# BenchmarkConfig). 8 methods x 3 settings x 20 trials (the paper's count); the pipeline presets
# use fewer (e.g. trials=2 time_limit_s=6 for a smoke run).
defaults:
  - _schema
  - _self_

run_dir: runs/sim
methods: [sync, dynamicvla, rtc, gap0, gap5, gap25, gap45, event]
settings: [static_obstacle, dynamic_obstacle, moving_target]
trials: 20
workers: 2
