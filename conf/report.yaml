defaults:
  - _schema
  - _self_
