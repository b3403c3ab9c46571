# eventvla train-decoder: the event decoder (schema: eventvla/events/train.py TrainDecoderConfig).
# Defaults suit the sim world on 2 CPU cores; `decoder.*` sets the architecture (shape from the shards).
# Tiny preset for tests/smoke runs: steps=20 eval_every=10 decoder.d_model=32 decoder.n_layers=1
defaults:
  - _schema
  - _self_

events_dir: runs/sim/events
output_dir: runs/sim/decoder
reaction_delay_s: 0.3   # the teleoperator's reaction delay: 9 frames at 30 Hz
decoder:
  pool_grid: 4          # tokens per camera after pooling: 4 x 4
  d_model: 64
  n_layers: 2
