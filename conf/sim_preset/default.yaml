# @package _global_
# The demonstration logs: 20 static + 80 dynamic episodes per task at 128x128 (the paper: 40 + 160).
# The fine-tune reads the static ones; the event decoder learns from all of them, and with 40 dynamic
# episodes per task it saw too few perturbations to tell the hand from the arm (docs/events.md, "Event labels").
episodes:
  static: 20
  dynamic: 80
