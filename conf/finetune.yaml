# eventvla finetune: LoRA on the base checkpoint, static episodes of the dataset only (the sidecar's
# condition), in the base's normalisation (normalization=auto: the spaces match). The policy group
# (last) wins over this file.
defaults:
  - _schema
  - _self_
  - policy: tiny
dataset_root: runs/sim/dataset
output_dir: runs/sim/finetune
init_from: runs/sim/base
episodes: static
heldout_episodes: 0
steps: 1000
batch_size: 32
checkpoint_every: 250
optim:
  lr: 1.0e-3
  warmup_steps: 100
lora:
  enabled: true
  r: 16
  alpha: 32
  dropout: 0.0
