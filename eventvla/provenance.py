"""Provenance recorded inside every artifact: library versions, git commit, file hashes.

Usage:
    meta = {"versions": versions(), "git": git_commit(), "checkpoint_sha256": sha256_file(path)}
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("eventvla", "lerobot", "torch", "transformers", "peft", "datasets", "pyarrow", "mujoco",
            "mcap", "mcap-ros2-support", "rosbags", "hydra-core", "numpy")


def versions() -> dict[str, str]:
    """The Python version and the installed versions of the stack (``missing`` when absent)."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def git_commit() -> str:
    """The commit of the eventvla checkout, or ``unknown`` outside a git clone."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def sha256_file(path: Path | str, chunk_bytes: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            h.update(block)
    return h.hexdigest()


def sha256_tree(directory: Path | str) -> str:
    """Hash of every file's relative path and content under ``directory`` (sorted)."""
    h = hashlib.sha256()
    root = Path(directory)
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(sha256_file(p).encode())
    return h.hexdigest()
