# eventvla replay-log: open-loop replay of a recorded episode through the bundle
# (schema: eventvla/events/openloop.py ReplayLogConfig).
defaults:
  - _schema
  - _self_
