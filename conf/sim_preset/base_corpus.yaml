# @package _global_
# The base corpus that stands in for pi05's pretraining: 200 static episodes per task (400 in all)
# over scattered layouts (gripper, cube and plate anywhere on the reachable table: every direction
# of travel, every gripper-to-plate placement), at a smaller image size (same cameras; the dataset
# resizes anyway).
# Seeds start at 100000 so that they never repeat a demonstration layout.
output_dir: runs/sim/base_logs
condition: static
layout: scatter
seed: 100000
image_size: 96
episodes:
  static: 200
  dynamic: 0
# DART-style corrective noise: the world executes command + a smooth 1 cm offset while the log keeps
# the clean command, so the corpus shows recoveries (teleop success stays 10/10 per task at 1.5 cm).
dart:
  sigma_m: 0.01
  tau_s: 0.4
