"""Seeded damage to logs, as disks, copies and killed recordings leave them: for tests and the fuzz
(``benchmarks/fuzz_damaged_logs.py``). Each kind rewrites a file's bytes in place, the same for the
same seed.

| kind | what |
|---|---|
| flip | 1-8 bytes flipped at random offsets |
| zero | a block of 16-512 bytes zeroed |
| cut | the file cut at 5-95 % of its length |
| splice | a block of 64-1024 bytes overwritten by another block of the same file |
| header | the first 8-64 bytes garbled |

Usage:
    damage_file(Path("run1.bag"), "splice", seed=3)
    damage_log(Path("rosbag2_folder"), "header", seed=4)  # a rosbag2 folder: its storage file or metadata.yaml
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

KINDS = ("flip", "zero", "cut", "splice", "header")


def damage_bytes(data: bytes, kind: str, seed: int) -> bytes:
    """``data`` damaged by ``kind`` (one of :data:`KINDS`), deterministically for ``seed``."""
    rng = np.random.default_rng(seed)
    out = bytearray(data)
    n = len(out)
    if n < 2:
        return bytes(out[:0])
    if kind == "flip":
        for at in rng.integers(0, n, int(rng.integers(1, 9))):
            out[at] ^= int(rng.integers(1, 256))
    elif kind == "zero":
        size = int(rng.integers(16, 513))
        at = int(rng.integers(0, max(1, n - size)))
        out[at:at + size] = bytes(len(out[at:at + size]))
    elif kind == "cut":
        del out[max(1, int(n * rng.uniform(0.05, 0.95))):]
    elif kind == "splice":
        size = min(int(rng.integers(64, 1025)), n // 2)
        src, dst = (int(x) for x in rng.integers(0, n - size, 2))
        out[dst:dst + size] = data[src:src + size]
    elif kind == "header":
        size = min(int(rng.integers(8, 65)), n)
        out[:size] = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    else:
        raise ValueError(f"damage kind {kind!r}, expected one of {KINDS}")
    return bytes(out)


def damage_file(path: Path, kind: str, seed: int) -> Path:
    """Damages the file ``path`` in place (see :func:`damage_bytes`)."""
    path.write_bytes(damage_bytes(path.read_bytes(), kind, seed))
    return path


def damage_log(path: Path, kind: str, seed: int) -> Path:
    """Damages a log in place: a file, or in a rosbag2 folder its first storage file (every other
    ``header`` seed: its metadata.yaml). Returns the file damaged."""
    if path.is_file():
        return damage_file(path, kind, seed)
    storage = sorted(q for q in path.iterdir() if q.suffix in (".db3", ".mcap"))
    target = path / "metadata.yaml" if kind == "header" and seed % 2 and (path / "metadata.yaml").is_file() \
        else storage[0]
    return damage_file(target, kind, seed)
