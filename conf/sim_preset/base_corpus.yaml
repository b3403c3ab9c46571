# @package _global_
# The base corpus that stands in for pi05's pretraining, over scattered layouts (gripper, cube and
# plate anywhere on the reachable table: every direction of travel, every gripper-to-plate placement),
# at a smaller image size (same cameras; the dataset resizes anyway):
# - 200 static episodes per task;
# - 150 dynamic episodes per task, both perturbation protocols (the hand moved into the path, the
#   plate moved away) with the operator re-planning from what it sees: the reactive skills a
#   generalist's pretraining data holds. The task's own fine-tune stays on its static demos.
# Seeds start at 100000 (static) and 150000 (dynamic), so that they never repeat a demonstration
# layout (seeds 0 up) or a benchmark trial (1000 up), nor each other.
output_dir: runs/sim/base_logs
condition: all
layout: scatter
seed: 100000
dynamic_seed: 150000
image_size: 96
episodes:
  static: 200
  dynamic: 150
# DART-style corrective noise: the world executes command + a smooth 1 cm offset while the log keeps
# the clean command, so the corpus shows recoveries (teleop success stays 10/10 per task at 1.5 cm).
dart:
  sigma_m: 0.01
  tau_s: 0.4
