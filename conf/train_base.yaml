# eventvla train-base: trains the tiny pi05 from scratch (full training, no LoRA) on the base corpus
# (static and dynamic sim episodes); stands in for pi05's pretraining. The policy group (last) wins
# over this file.
defaults:
  - _schema
  - _self_
  - policy: tiny
dataset_dir: runs/sim/base_corpus
steps: 10000
# every episode: the dynamic ones teach re-planning from what the cameras show
episodes: all
# privileged supervision: the vision tokens also regress the scene state (cube, plate, hand), through a
# head that only training holds (off, with a message, on a dataset without the feature)
aux:
  weight: 0.2
