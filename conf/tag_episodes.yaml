# eventvla tag-episodes: the per-episode condition, task name and perturbation frames of a dataset
# recorded with lerobot (schema: eventvla/ingest/tag.py TagConfig; every field and default lives there).
# Example: eventvla tag-episodes runs/lab/dataset static=[0-19] dynamic=[20-39] task=pick_place
defaults:
  - _schema
  - _self_
