# eventvla build-events: Algorithm 1 event pairs. Every field and default lives in the schema
# (eventvla/events/build.py: BuildEventsConfig; the paper's d = 5, H from the checkpoint = 50);
# see them with `eventvla build-events --print-config`. Presets go here as differences only.
defaults:
  - _schema
  - _self_
