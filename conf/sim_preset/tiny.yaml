# @package _global_
# Smoke-test size: one episode per task and condition, small images, in-process.
output_dir: runs/sim/tiny_logs
image_size: 64
workers: 1
episodes:
  static: 1
  dynamic: 1
