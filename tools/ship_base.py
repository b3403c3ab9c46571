"""Copies a cached base policy into the repository, so that `make demo` on a fresh clone starts from it.

The base stands in for pi05's pretraining; building it takes most of an hour on 2 cores. This writes
the checkpoint that `pipelines/embedded.sh PRESET` built (``~/.cache/eventvla/base/<key>/train/final``)
to ``pipelines/base/<PRESET>/final`` with a ``provenance.json``: the key (the hash of the configs that
build it, see ``pipelines/base_key.sh``), the command that rebuilds it, the commit, versions and
machine it was built on, and its training numbers. embedded.sh uses the shipped copy only while the
key matches the preset's configs; with other configs it builds its own.

Usage (after `EVENTVLA_REBUILD_BASE=1 pipelines/embedded.sh default` finished its train-base stage):
    .venv/bin/python tools/ship_base.py default
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

from eventvla.io import atomic_dir, atomic_write_json

REPO = Path(__file__).resolve().parents[1]


def _cpu_name() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _seconds(timings: Path, stage: str) -> int | None:
    if not timings.is_file():
        return None
    rows = [line.split("\t") for line in timings.read_text().splitlines() if line.strip()]
    found = [int(r[1]) for r in rows if len(r) == 2 and r[0] == stage]
    return found[-1] if found else None


def ship(preset: str, run_dir: Path) -> Path:
    # the cache folder of this preset's base (pipelines/base_key.sh owns that rule); its name is the key
    base = Path(subprocess.run([REPO / "pipelines/base_key.sh", "--cache-dir", preset], check=True,
                               capture_output=True, text=True).stdout.strip())
    key = base.name
    train = base / "train"
    if not (train / "_SUCCESS").is_file():
        sys.exit(f"{train}/_SUCCESS: missing; the base of preset {preset!r} (key {key}) is not built here. "
                 f"Run `EVENTVLA_REBUILD_BASE=1 pipelines/embedded.sh {preset}` first.")
    final = train / "final"
    meta = json.loads((final / "eventvla.json").read_text())
    metrics = [json.loads(line) for line in (train / "metrics.jsonl").read_text().splitlines() if line.strip()]
    losses = [m["loss"] for m in metrics if "loss" in m]
    record = json.loads((base / "logs" / "record_summary.json").read_text())
    timings = run_dir / "timings.tsv"
    provenance = {
        "key": key,
        "preset": preset,
        "rebuild": f"EVENTVLA_REBUILD_BASE=1 pipelines/embedded.sh {preset} && "
                   f".venv/bin/python tools/ship_base.py {preset}",
        "built_from_cache": str(base),
        "git": meta.get("git"),
        "versions": meta.get("versions"),
        "machine": {"cpu": _cpu_name(), "cores": os.cpu_count(),
                    "python": platform.python_version()},
        "train": {**json.loads((train / "_SUCCESS").read_text()),
                  "final_loss_mean_last_100": sum(losses[-100:]) / max(1, len(losses[-100:])),
                  "num_parameters": meta.get("num_parameters")},
        "corpus": {k: record[k] for k in ("episodes", "recorded", "skipped", "success") if k in record},
        "stage_seconds": {s: _seconds(timings, s) for s in ("base-record", "base-import", "train-base")},
        # every field of the three configs, which tests/test_shipped_base.py holds the current ones to
        "configs": json.loads(subprocess.run([REPO / "pipelines/base_key.sh", "--configs", preset], check=True,
                                             capture_output=True, text=True).stdout),
    }
    target = REPO / "pipelines" / "base" / preset
    # final/ is the policy alone (the training state stays in the cache's train/checkpoints/)
    with atomic_dir(target, overwrite=True) as tmp:
        shutil.copytree(final, tmp / "final")
        atomic_write_json(tmp / "provenance.json", provenance)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"shipped {final} -> {target} ({size / 1e6:.1f} MB, key {key})")
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("preset", nargs="?", default="default", help="pipelines/presets/<preset>.sh")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="the run whose timings.tsv holds the base stages' times (default runs/<preset>)")
    args = parser.parse_args()
    ship(args.preset, args.run_dir or REPO / "runs" / args.preset)


if __name__ == "__main__":
    main()
