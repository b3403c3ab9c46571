# eventvla sim video: one teleop episode per task and condition as mp4
# (fields and defaults: eventvla.sim.video.VideoConfig).
defaults:
  - _schema
  - _self_
