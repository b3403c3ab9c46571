# eventvla import-logs: teleop logs -> LeRobot v3 dataset (schema: eventvla/ingest/config.py ImportConfig,
# which holds every default). Choose the topic map with topic_map=<preset> (conf/topic_map/*.yaml)
# or topic_map=/path/to/your_rig.yaml.
defaults:
  - _schema
  - topic_map: sim
  - _self_
