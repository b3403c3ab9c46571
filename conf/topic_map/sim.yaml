# The sim world's logs (data/README.md section 1): two jpeg cameras at 30 Hz, JointState state at
# 100 Hz and command at 30 Hz with joints x y z gripper, one /episode/info per episode (the marker),
# perturbation events as JSON strings.
name: sim
robot_type: eventvla_gantry
fps: 30
image_size: [64, 64]
grid_phase: 0.5
cameras:
  front: {topic: /camera/front/compressed, max_age_s: 0.05}
  wrist: {topic: /camera/wrist/compressed, max_age_s: 0.05}
state: {topic: /joint_states, field: position, names: [x, y, z, gripper], max_age_s: 0.03}
action: {topic: /teleop/command, field: position, names: [x, y, z, gripper], max_age_s: 0.05}
events:
  perturbation: {topic: /sim/perturbation, kind_field: kind}
episode:
  marker_topic: /episode/info
  info_topic: /episode/info
  metadata_name: episode
  filename_pattern: '(?P<task>pick_place|moving_target)/(?P<condition>static|dynamic)/'
# Privileged scene state (cube xyz, plate xy, obstacle xy), logged by the sim at 30 Hz: training-time
# supervision only (train-base's auxiliary loss). A log without the topic imports without the feature.
environment_state: {topic: /sim/scene_state, field: position, max_age_s: 0.05}
