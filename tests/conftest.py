"""Shared fixtures. Nothing here touches the network; tiny artifacts are built in tmp_path."""

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


def sigkill_cli_when(args: list[str], ready, timeout_s: float = 240) -> None:
    """Runs ``eventvla ARGS`` in a subprocess (one torch thread) and SIGKILLs it once ``ready()`` holds: a
    real crash mid-stage, for the resume tests. Fails when the run ends before it could be killed."""
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "eventvla.cli", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + timeout_s
        while not ready() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the run finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)


@pytest.fixture()
def sigkill_cli():
    """:func:`sigkill_cli_when`, as a fixture (the test folders are not packages)."""
    return sigkill_cli_when
