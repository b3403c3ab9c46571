# eventvla export: the TorchScript deployment bundle (schema: eventvla/export.py ExportConfig).
# Inputs default to the run layout under run_dir (finetune/final, decoder, thresholds.json);
# the scheduler parameters recorded in the bundle come from conf/scheduler/<name>.yaml.
defaults:
  - _schema
  - scheduler: event
  - _self_
