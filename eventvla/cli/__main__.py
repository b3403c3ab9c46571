"""``python -m eventvla.cli`` (and ``accelerate launch -m eventvla.cli ...``)."""

from eventvla.cli import main

main()
