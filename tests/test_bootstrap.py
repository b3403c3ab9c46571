"""The environment bootstrap: idempotent, and a clear failure when Python 3.12 is missing."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_second_run_is_a_no_op():
    stamp = REPO / ".venv" / ".eventvla-stamp"
    if not stamp.is_file():
        pytest.skip("not run from a bootstrapped clone")
    before = stamp.stat().st_mtime_ns
    result = subprocess.run([REPO / "tools" / "bootstrap.sh"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # nothing rebuilt, nothing linked
    assert stamp.stat().st_mtime_ns == before


def test_missing_python312_fails_naming_what_is_missing(tmp_path):
    clone = tmp_path / "clone"
    (clone / "tools").mkdir(parents=True)
    for name in ("tools/bootstrap.sh", "requirements.lock", "pyproject.toml"):
        shutil.copy(REPO / name, clone / name)
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "PYENV_ROOT": str(tmp_path / "no-pyenv"),
           "EVENTVLA_ENV_ROOT": str(tmp_path / "envs")}
    if any(os.access(Path(d) / "python3.12", os.X_OK) for d in env["PATH"].split(":")):
        pytest.skip("this machine has a system python3.12")
    result = subprocess.run([clone / "tools" / "bootstrap.sh"], capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 1
    assert "no Python 3.12 interpreter found" in result.stderr
    assert "PYTHON=/path/to/python3.12" in result.stderr
    assert not (tmp_path / "envs").exists() or not any((tmp_path / "envs").iterdir())
