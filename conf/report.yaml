# eventvla report: the Markdown report of a run (schema and every default: eventvla/report.py ReportConfig).
# targets.* are the goals the report's first section reads the run against (Targets: the embedded
# default's, i.e. the paper's table in simulation); override any, e.g. targets.competence_min=0.9.
defaults:
  - _schema
  - _self_
