"""eventvla: event-triggered asynchronous inference for VLA policies.

Data flows one way through the packages:
    sim (teleop logs) -> ingest (LeRobot datasets) -> policy (pi0.5 + LoRA)
    -> events (Algorithm 1 pairs, decoder, thresholds) -> runtime (scheduler, bundle) -> sim replay.
"""

__version__ = "0.1.0"
