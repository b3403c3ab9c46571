dataset_dir: /root/.cache/eventvla/base/aa19148177b86bbd/dataset
output_dir: runs/split/px84/base
init_from: ''
episodes: all
episodes_by_task: {}
balance_tasks: false
heldout_episodes: 0
steps: 10000
batch_size: 32
checkpoint_every: 500
keep_checkpoints: 2
log_every: 10
num_workers: 0
seed: 0
resume: true
mixed_precision: 'no'
max_steps_per_run: 0
cache_in_memory: true
normalization: auto
augment:
  shift_px: 0
gradient_checkpointing: false
aux:
  weight: 0.2
  feature: observation.environment_state
  queries: 4
  hidden: 128
adapters: shared
policy:
  variant: tiny
  chunk_size: 50
  image_size: 84
  num_inference_steps: 10
  tokenizer_max_length: 64
  use_relative_actions: true
  dtype: float32
  device: auto
  pretrained_dir: ''
  tokenizer_dir: ''
optim:
  lr: 0.001
  warmup_steps: 200
  final_lr_ratio: 0.1
  weight_decay: 0.01
  beta1: 0.9
  beta2: 0.95
  eps: 1.0e-08
  grad_clip_norm: 1.0
lora:
  enabled: false
  r: 16
  alpha: 32
  dropout: 0.0
  target_modules: ''
