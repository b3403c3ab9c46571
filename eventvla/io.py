"""Small filesystem helpers shared by every stage: atomic writes and completion markers.

Usage:
    with atomic_dir(out) as tmp: ...          # tmp is renamed to out only if the block succeeds
    atomic_write_text(path, text)
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from eventvla.errors import OutputExistsError

DONE_MARKER = "_SUCCESS"


def temp_sibling(path: Path | str, keep_suffix: bool = False) -> Path:
    """A hidden, unique name beside ``path`` (``.name.tmp-<pid>-<hex>``), ending in ``path``'s suffix
    if ``keep_suffix`` (for writers that pick the format from the extension)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                          + (path.suffix if keep_suffix else ""))



@contextlib.contextmanager
def atomic_path(path: Path | str, keep_suffix: bool = False) -> Iterator[Path]:
    """Yields a temporary sibling of ``path`` to write; it replaces ``path`` only when the block
    succeeds and is removed otherwise, so a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temporary sibling and a rename."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return path


def atomic_write_text(path: Path | str, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path | str, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


@contextlib.contextmanager
def atomic_dir(path: Path | str, overwrite: bool = False) -> Iterator[Path]:
    """Yields a temporary directory that replaces ``path`` only when the block succeeds.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} already exists (pass overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = temp_sibling(path)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def mark_done(directory: Path | str, info: dict[str, Any] | None = None) -> Path:
    """Writes the completion marker of a stage's output directory (last, after everything else)."""
    return atomic_write_json(Path(directory) / DONE_MARKER, info or {})


def is_done(directory: Path | str) -> bool:
    return (Path(directory) / DONE_MARKER).is_file()


def rounded(obj: Any, digits: int = 6) -> Any:
    """A JSON-able copy with floats rounded (stable across runs and last-bit noise; non-finite -> None),
    numpy scalars and arrays as Python values; containers recursively."""
    import math

    import numpy as np

    if isinstance(obj, float | np.floating):
        value = float(obj)
        return round(value, digits) if math.isfinite(value) else None
    if isinstance(obj, dict):
        return {str(k): rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [rounded(v, digits) for v in obj]
    if isinstance(obj, np.ndarray):
        return rounded(obj.tolist(), digits)
    if isinstance(obj, np.integer | np.bool_):
        return obj.item()
    return obj


def rank_and_world(rank: int = -1, world_size: int = 0) -> tuple[int, int]:
    """(rank, world_size) of a sharded stage: the given values, else the launcher's environment
    (``RANK``/``WORLD_SIZE`` from torchrun, Accelerate or a Slurm wrapper; else ``LOCAL_RANK``/
    ``LOCAL_WORLD_SIZE``; else 0 of 1).

    Raises:
        UsageError: the rank is outside the world size.
    """
    from eventvla.errors import UsageError

    env = os.environ
    world = world_size if world_size > 0 else int(env.get("WORLD_SIZE", env.get("LOCAL_WORLD_SIZE", 1)))
    rank = rank if rank >= 0 else int(env.get("RANK", env.get("LOCAL_RANK", 0)))
    if not 0 <= rank < world:
        raise UsageError(f"rank {rank} outside world_size {world} (from rank=/world_size= or RANK/WORLD_SIZE)")
    return rank, world
