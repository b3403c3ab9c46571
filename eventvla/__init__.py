"""eventvla: event-triggered asynchronous inference for VLA policies.

Data flows one way through the packages:
    sim (teleop logs) -> ingest (LeRobot datasets) -> policy (pi0.5 + LoRA)
    -> events (Algorithm 1 pairs, decoder, thresholds) -> runtime (scheduler, bundle) -> sim replay.
"""

__version__ = "0.1.0"

import warnings as _warnings

# lerobot 0.6 pins transformers < 5.6; PEFT warns about that on import in every policy command, which
# says nothing about the user's run (stack notes: harmless). Only that one message is filtered.
_warnings.filterwarnings("ignore", message="Support for Transformers < 5.6 is deprecated", category=FutureWarning)
