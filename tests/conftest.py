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


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """The smoke preset of the embedded pipeline, run once per session through the real CLI (about 2
    minutes on 2 cores): the run folder, the pipeline's environment and its stdout (one ``[stage] CMD``
    line per stage)."""
    import subprocess
    from pathlib import Path
    from types import SimpleNamespace

    repo = Path(__file__).resolve().parents[1]
    root = tmp_path_factory.mktemp("smoke")
    run = root / "run"
    env = {**os.environ, "EVENTVLA_CACHE": str(root / "cache"), "EVENTVLA": str(repo / ".venv/bin/eventvla")}
    res = subprocess.run([repo / "pipelines/embedded.sh", "smoke", run], capture_output=True, text=True,
                         env=env, timeout=1500, cwd=repo)
    return SimpleNamespace(run=run, cache=root / "cache", env=env, repo=repo, returncode=res.returncode,
                           stdout=res.stdout, stderr=res.stderr)
