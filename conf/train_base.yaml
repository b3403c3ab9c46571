# eventvla train-base: trains the tiny pi05 from scratch (full training, no LoRA) on a large corpus of
# static sim episodes; stands in for pi05's pretraining. The policy group (last) wins over this file.
defaults:
  - _schema
  - _self_
  - policy: tiny
dataset_root: runs/sim/base_corpus
output_dir: runs/sim/base
episodes: static
steps: 5000
batch_size: 32
checkpoint_every: 500
# augment.shift_px stays 0: 4 px shifts (of 64) made the base miss the cube by 55-112 mm at its
# closest (10-26 mm without), seeds 1000-1005: with a fixed front camera the pixel position is the
# cube's position.
optim:
  lr: 1.0e-3
  warmup_steps: 200
lora:
  enabled: false
