# @package _global_
# The tiny randomly initialised pi05 (CPU-sized, ~0.4 M parameters): tests and the embedded pipeline.
policy:
  variant: tiny
  chunk_size: 50
  image_size: 56
  num_inference_steps: 10
  tokenizer_max_length: 64
  use_relative_actions: true
  dtype: float32
  device: auto
