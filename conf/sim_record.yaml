# eventvla sim record: teleop logs of the sim world (fields and defaults: eventvla.sim.record.RecordConfig).
# Presets: sim_preset=base_corpus (400 cheap static episodes over wide layouts), sim_preset=tiny (tests).
defaults:
  - _schema
  - sim_preset: default
  - _self_
