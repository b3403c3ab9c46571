# eventvla benchmark: the paper's comparison in simulation (schema: eventvla/sim/benchmark.py
# BenchmarkConfig: every method x every setting x 20 trials, the paper's count, 2 workers); the
# pipeline presets use fewer (e.g. trials=2 time_limit_s=6 for a smoke run).
defaults:
  - _schema
  - _self_
