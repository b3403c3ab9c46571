"""Where a closed-loop trial's time goes: policy forward, estimator, MuJoCo physics, rendering, the
recorder's JPEG round trip, the rest of the runtime, and the per-process start (imports and loading).

Each part is timed by wrapping the function that does it (``PolicyHandle.make_batch`` and
``predict_chunk``; ``BundleEstimator.encode`` and ``score``; ``World.step`` minus ``World._observe``;
``World._observe``, which renders both cameras; ``AsRecorded._convert``) while ``Replayer.run_trial``
runs the trials of each method in this process with one torch thread, as a benchmark worker does.

Usage:
    MUJOCO_GL=egl .venv/bin/python benchmarks/trial_cost.py --run-dir runs/default --trials 3 \
        --methods event gap45 gap0 dynamicvla --setting dynamic_obstacle
    (without --run-dir: the tiny random-init artifacts of benchmarks/replay_speed.py)
Prints one JSON document: per method, seconds per trial and the share of each part.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

PARTS = ("policy", "estimator", "physics", "render", "jpeg")


class Timers:
    def __init__(self):
        self.s = dict.fromkeys(PARTS, 0.0)

    def wrap(self, owner: type, name: str, part: str, minus: str | None = None) -> None:
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            before = self.s[minus] if minus else 0.0
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.perf_counter() - start
                self.s[part] += spent - ((self.s[minus] - before) if minus else 0.0)

        setattr(owner, name, timed)


def process_start_s() -> float:
    """Wall seconds of a fresh interpreter importing what a benchmark worker imports."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import torch, mujoco, eventvla.sim.closed_loop, eventvla.policy.adapter"],
                   check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, help="Use <run-dir>/bundle and <run-dir>/finetune/final.")
    ap.add_argument("--trials", type=int, default=2, help="Trials per method (seeds 1000 up).")
    ap.add_argument("--setting", default="dynamic_obstacle")
    ap.add_argument("--methods", nargs="+", default=["event", "gap45", "gap0", "dynamicvla"])
    ap.add_argument("--render-size", type=int, default=128, help="As the benchmark (0: the bundle's size, no JPEG).")
    ap.add_argument("--time-limit", type=float, default=12.0)
    args = ap.parse_args()

    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from replay_speed import tiny_run

    from eventvla.policy.adapter import PolicyHandle
    from eventvla.runtime.api import BundleEstimator
    from eventvla.sim.closed_loop import AsRecorded, Replayer
    from eventvla.sim.world import World

    torch.set_num_threads(1)
    out: dict = {"process_start_s": process_start_s()}
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run_dir or tiny_run(Path(tmp), 64, 1.0)
        start = time.perf_counter()
        rep = Replayer(run / "bundle", run / "finetune" / "final", threads=1, render_size=args.render_size)
        out["load_s"] = time.perf_counter() - start
        timers = Timers()
        for name in ("make_batch", "predict_chunk"):
            timers.wrap(PolicyHandle, name, "policy")
        for name in ("encode", "score"):
            timers.wrap(BundleEstimator, name, "estimator")
        timers.wrap(World, "_observe", "render")
        timers.wrap(World, "step", "physics", minus="render")
        timers.wrap(AsRecorded, "_convert", "jpeg", minus="render")
        rep.run_trial("gap45", args.setting, trial=0, time_limit_s=0.5)  # warm-up
        out["methods"] = {}
        for method in args.methods:
            timers.s = dict.fromkeys(PARTS, 0.0)
            start, ticks = time.perf_counter(), 0
            for trial in range(args.trials):
                ticks += rep.run_trial(method, args.setting, trial=trial, seed=1000,
                                       time_limit_s=args.time_limit)["steps"]
            total = time.perf_counter() - start
            parts = dict(timers.s)
            parts["runtime_and_rest"] = total - sum(parts.values())
            out["methods"][method] = {"s_per_trial": total / args.trials, "ticks_per_trial": ticks / args.trials,
                                      "share": {k: round(v / total, 3) for k, v in parts.items()},
                                      "s_per_trial_by_part": {k: round(v / args.trials, 3) for k, v in parts.items()}}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
