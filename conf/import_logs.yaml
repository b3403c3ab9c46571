# eventvla import-logs: teleop logs -> LeRobot v3 dataset (schema: eventvla/ingest/config.py).
# Choose the topic map with topic_map=<preset> (conf/topic_map/*.yaml).
defaults:
  - _schema
  - topic_map: sim
  - _self_

output_dir: dataset
repo_id: eventvla/dataset
