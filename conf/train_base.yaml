# eventvla train-base: trains the tiny pi05 from scratch (full training, no LoRA) on a large corpus of
# static sim episodes; stands in for pi05's pretraining. The policy group (last) wins over this file.
defaults:
  - _schema
  - _self_
  - policy: tiny
dataset_dir: runs/sim/base_corpus
steps: 10000
