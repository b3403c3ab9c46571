# @package _global_
# The real pi05 (4.1 B parameters) on a GPU, as in the paper: LoRA fine-tuning, 30k steps, batch 32,
# H = 50. Needs local directories downloaded beforehand (no hub access at run time):
#   policy.pretrained_dir=/path/to/pi05_base  policy.tokenizer_dir=/path/to/paligemma-3b-pt-224
policy:
  variant: pi05
  chunk_size: 50
  image_size: 224
  num_inference_steps: 10
  tokenizer_max_length: 200
  use_relative_actions: true
  dtype: bfloat16
  device: auto
steps: 30000
batch_size: 32
checkpoint_every: 1000
mixed_precision: bf16
optim:
  lr: 2.5e-5
  warmup_steps: 1000
  final_lr_ratio: 0.1
