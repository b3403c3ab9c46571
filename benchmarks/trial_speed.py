"""Seconds per closed-loop trial: the lockstep runner against the one-trial-at-a-time runner it
replaced, side by side in one process on the same jobs.

* before: ``Replayer(lazy_images=False)`` and one trial at a time (``batch_trials=1``): both cameras
  rendered and JPEG round-tripped every tick, one policy forward per request, one estimator call
  per evaluation (the runner of the benchmark before lockstep trials);
* after: frames rendered on demand and ``--batch`` trials of a cell in lockstep, their policy
  requests and estimator scores batched (``Replayer.run_trials``, the benchmark's default).

Both use one torch thread, the benchmark worker's setting, and the same seeds; the script also
checks that the two give the same stage outcomes and chunk starts per trial, and reports where they
differ (float rounding of batched products can flip a borderline closed-loop outcome).

Usage:
    MUJOCO_GL=egl .venv/bin/python benchmarks/trial_speed.py --run-dir runs/default --trials 10 \
        --methods sync dynamicvla rtc gap0 gap5 gap25 gap45 event event_featdist event_oracle
    (without --run-dir: the tiny random-init artifacts of benchmarks/replay_speed.py)
Prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, help="Use <run-dir>/bundle and <run-dir>/finetune/final.")
    ap.add_argument("--trials", type=int, default=4, help="Trials per method and setting (seeds 1000 up).")
    ap.add_argument("--batch", type=int, default=20, help="Trials in lockstep (the benchmark's batch_trials).")
    ap.add_argument("--settings", nargs="+", default=["dynamic_obstacle"])
    ap.add_argument("--methods", nargs="+", default=["gap0", "gap45", "event"])
    ap.add_argument("--chunk-source", default="policy", choices=["policy", "expert"])
    ap.add_argument("--render-size", type=int, default=128)
    ap.add_argument("--time-limit", type=float, default=12.0)
    args = ap.parse_args()

    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from replay_speed import tiny_run

    from eventvla.sim.closed_loop import Replayer

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run_dir or tiny_run(Path(tmp), 64, 1.0)
        kw = dict(threads=1, render_size=args.render_size, chunk_source=args.chunk_source)
        runners = {"before": Replayer(run / "bundle", run / "finetune" / "final", lazy_images=False, **kw),
                   "after": Replayer(run / "bundle", run / "finetune" / "final", lazy_images=True, **kw)}
        seconds = {name: 0.0 for name in runners}
        cells, differ = {}, []
        for setting in args.settings:
            for method in args.methods:
                out = {}
                for name, rep in runners.items():
                    start = time.perf_counter()
                    if name == "before":
                        recs = [rep.run_trial(method, setting, trial=i, seed=1000, time_limit_s=args.time_limit)
                                for i in range(args.trials)]
                    else:
                        recs = []
                        for first in range(0, args.trials, args.batch):
                            recs += rep.run_trials(method, setting, list(range(first, min(first + args.batch,
                                                                                          args.trials))),
                                                   seed=1000, time_limit_s=args.time_limit)
                    spent = time.perf_counter() - start
                    seconds[name] += spent
                    out[name] = {"s_per_trial": spent / args.trials,
                                 "full": sum(r["stages"]["full"] for r in recs), "records": recs}
                for a, b in zip(out["before"]["records"], out["after"]["records"], strict=True):
                    starts = [[(c["cause"], c["start_tick"]) for c in r["chunks"]] for r in (a, b)]
                    if a["stages"] != b["stages"] or starts[0] != starts[1]:
                        differ.append({"method": method, "setting": setting, "trial": a["trial"],
                                       "stages_equal": a["stages"] == b["stages"]})
                cells[f"{method}/{setting}"] = {
                    n: {"s_per_trial": round(v["s_per_trial"], 3), "full_successes": v["full"]} for n, v in out.items()}
                cells[f"{method}/{setting}"]["speedup"] = round(out["before"]["s_per_trial"] /
                                                                out["after"]["s_per_trial"], 2)
        n = args.trials * len(args.methods) * len(args.settings)
        print(json.dumps({"trials": n, "batch": args.batch, "chunk_source": args.chunk_source,
                          "s_per_trial": {k: round(v / n, 3) for k, v in seconds.items()},
                          "speedup": round(seconds["before"] / seconds["after"], 2),
                          "trials_that_differ": differ, "cells": cells}, indent=2))


if __name__ == "__main__":
    main()
