# The method: largest stall-free gap H - d unless `consecutive` estimator scores in a row exceed the
# task's P90 threshold; then infer at once and blend the overlap with beta. The schema
# (eventvla/runtime/schedulers.py SchedulerConfig) holds the paper's values: H=50, d=5, beta=1.2,
# 30 Hz control, 15 Hz estimator, 2 consecutive.
name: event
