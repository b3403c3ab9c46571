# eventvla train-decoder: the event decoder (schema: eventvla/events/train.py TrainDecoderConfig;
# its defaults suit the sim world on 2 CPU cores: 4 x 4 pooled tokens per camera, d_model 64, 2 layers,
# the teleoperator's 0.3 s reaction delay). `decoder.*` sets the architecture (shape from the shards).
# Tiny preset for tests/smoke runs: steps=20 eval_every=10 decoder.d_model=32 decoder.n_layers=1
defaults:
  - _schema
  - _self_
