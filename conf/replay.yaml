# eventvla replay: N seeded closed-loop trials of one method in one setting
# (schema: eventvla/sim/replay.py ReplayConfig). Methods: sync dynamicvla rtc gap0 gap5 gap25 gap45 event;
# settings: static_obstacle dynamic_obstacle moving_target.
defaults:
  - _schema
  - _self_

run_dir: runs/sim
method: event
setting: dynamic_obstacle
trials: 5
video:
  trials: 5          # every trial of a replay gets its mp4 when video.enabled=true
