# Synchronous baseline: infer, then execute the whole chunk; the robot holds during inference.
name: sync
