# eventvla replay: N seeded closed-loop trials of one method in one setting
# (schema: eventvla/sim/replay.py ReplayConfig; the shared trial keys: eventvla/sim/trials.py
# TrialSettings). Methods: sync dynamicvla rtc gap0 gap5 gap25 gap45 event event_featdist event_oracle; settings:
# static_obstacle dynamic_obstacle moving_target moving_target_static distractor_static_obstacle
# distractor_static_target (with distractors: docs/sim.md); chunk_source: policy (default)
# or expert (the scripted teleoperator plans each chunk).
defaults:
  - _schema
  - _self_

video:
  trials: 5          # every trial of a replay gets its mp4 when video.enabled=true
