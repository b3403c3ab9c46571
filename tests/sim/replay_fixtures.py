"""Tiny replay artifacts for the replay and benchmark tests: the runtime tests' session fixture
(a random-init tiny policy saved via the adapter, a random-init decoder, thresholds.json and the
bundle exported from them, 64 px cameras), reused rather than rebuilt a second way."""

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "_runtime_conftest", Path(__file__).resolve().parents[1] / "runtime" / "conftest.py")
_runtime = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_runtime)

#: Session fixture: the run folder (finetune/final, decoder/, thresholds.json, bundle/).
run_dir = _runtime.run_dir
THRESHOLDS = _runtime.THRESHOLDS
