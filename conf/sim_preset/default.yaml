# @package _global_
# The demonstration logs: 20 static + 40 dynamic episodes per task at 128x128 (up to 40 + 160:
# episodes.static=40 episodes.dynamic=160).
