# eventvla finetune: LoRA on the base checkpoint, static episodes of the dataset (the sidecar's
# condition; episodes=... and per task episodes_by_task={task: all} choose others), in the base's
# normalisation (normalization=auto: the spaces match). The policy group (last) wins over this file.
defaults:
  - _schema
  - _self_
  - policy: tiny
output_dir: runs/sim/finetune
init_from: runs/sim/base
steps: 1000
checkpoint_every: 250
optim:
  warmup_steps: 100
lora:
  enabled: true
