# Example for a real ROS 2 arm (adapt topic names and joints to your rig): a raw rgb8 scene camera,
# a jpeg wrist camera, 7 joints + gripper from /joint_states, the teleop command as a
# Float64MultiArray, one episode per log. Instruction and condition usually come from the command
# line (instruction="pick up the cup" condition=static) or from the file name.
name: example_ros2_arm
robot_type: ros2_arm
fps: 30
image_size: [64, 64]
cameras:
  front: {topic: /camera/color/image_raw, max_age_s: 0.05}
  wrist: {topic: /wrist_camera/image_raw/compressed, max_age_s: 0.05}
state:
  topic: /joint_states
  field: position
  names: [joint1, joint2, joint3, joint4, joint5, joint6, joint7, gripper_joint]
  max_age_s: 0.05
action:
  topic: /teleop/joint_command
  field: data
  names: [joint1, joint2, joint3, joint4, joint5, joint6, joint7, gripper_joint]
  max_age_s: 0.1
events: {}
episode:
  marker_topic: ""
  info_topic: ""
  metadata_name: ""
  # e.g. logs/pick_cup/static/2026-01-02_10-00-00.mcap
  filename_pattern: '(?P<task>[A-Za-z0-9_]+)/(?P<condition>static|dynamic)/[^/]+$'
