"""Opening and creating LeRobot datasets quietly: one place that pins the video backend.

lerobot picks its video decoder by importing torchcodec; where the system has no FFmpeg shared
libraries that import fails and prints its loading traceback (about 100 lines, per process) before
lerobot falls back to PyAV. :func:`video_backend` decides without importing torchcodec, and the HF
``datasets`` per-operation progress bars (one "Map" bar per saved episode) are turned off: eventvla's
stages show one progress bar of their own.

Usage:
    from eventvla.lerobot_datasets import lerobot_dataset
    ds = lerobot_dataset("local/x", root="runs/x/dataset", episodes=[0, 1])
"""

from __future__ import annotations

import ctypes.util
import functools
import importlib.util
from pathlib import Path
from typing import Any


@functools.cache
def video_backend() -> str:
    """``torchcodec`` when it is installed and FFmpeg's shared libraries are on the system, else ``pyav``."""
    if importlib.util.find_spec("torchcodec") is not None and ctypes.util.find_library("avutil"):
        return "torchcodec"
    return "pyav"


def _quiet() -> None:
    import datasets

    datasets.disable_progress_bars()


def lerobot_dataset(repo_id: str, root: Path | str, **kwargs: Any) -> Any:
    """``LeRobotDataset(repo_id, root=root, **kwargs)`` with the video backend pinned, quietly."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _quiet()
    kwargs.setdefault("video_backend", video_backend())
    return LeRobotDataset(repo_id, root=root, **kwargs)


def create_lerobot_dataset(repo_id: str, fps: int, features: dict, root: Path | str, **kwargs: Any) -> Any:
    """``LeRobotDataset.create(...)`` with the video backend pinned, quietly."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _quiet()
    kwargs.setdefault("video_backend", video_backend())
    return LeRobotDataset.create(repo_id, fps, features=features, root=root, **kwargs)
