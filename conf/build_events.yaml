# eventvla build-events: Algorithm 1 event pairs (schema: eventvla/events/build.py BuildEventsConfig).
# The paper's settings: d = 5 (H comes from the checkpoint, 50); static and dynamic episodes.
defaults:
  - _schema
  - _self_

output_dir: events
delay_steps: 5
batch_size: 16
conditions: [static, dynamic]
