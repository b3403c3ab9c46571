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

``--baseline-ref REF`` adds a third runner: the one-trial-at-a-time ``Replayer.run_trial`` of the
code at git commit REF (checked out into a temporary worktree, run in a subprocess with one torch
thread, timed inside it around the trials only), cell by cell beside the other two, so a speedup
is measured against the runner of an older commit (the issue's "today's runner": 11473d5) and not
only against this code's own one-at-a-time path, which shares this code's faster world.

Usage:
    MUJOCO_GL=egl .venv/bin/python benchmarks/trial_speed.py --run-dir runs/default --trials 10 \
        --methods sync dynamicvla rtc gap0 gap5 gap25 gap45 event event_featdist event_oracle
    (without --run-dir: the tiny random-init artifacts of benchmarks/replay_speed.py)
    ... --baseline-ref 11473d5   (the runner of that commit too, side by side)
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
    ap.add_argument("--baseline-ref", help="Also time the one-at-a-time runner of this git commit (a worktree).")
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
        if args.baseline_ref:
            runners = {"baseline": _Baseline(args.baseline_ref, Path(tmp) / "baseline", run, kw), **runners}
        seconds = {name: 0.0 for name in runners}
        cells, differ = {}, []
        for setting in args.settings:
            for method in args.methods:
                out = {}
                for name, rep in runners.items():
                    start = time.perf_counter()
                    if name == "baseline":
                        spent, recs = rep.run(method, setting, args.trials, args.time_limit)
                        start = time.perf_counter() - spent
                    elif name == "before":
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
                refs = [n for n in out if n != "after"]
                for ref in refs:
                    for a, b in zip(out[ref]["records"], out["after"]["records"], strict=True):
                        starts = [[(c["cause"], c["start_tick"]) for c in r["chunks"]] for r in (a, b)]
                        if a["stages"] != b["stages"] or starts[0] != starts[1]:
                            differ.append({"against": ref, "method": method, "setting": setting, "trial": a["trial"],
                                           "stages_equal": a["stages"] == b["stages"]})
                cell = cells[f"{method}/{setting}"] = {
                    n: {"s_per_trial": round(v["s_per_trial"], 3), "full_successes": v["full"]} for n, v in out.items()}
                for ref in refs:
                    cell[f"speedup_vs_{ref}"] = round(out[ref]["s_per_trial"] / out["after"]["s_per_trial"], 2)
        n = args.trials * len(args.methods) * len(args.settings)
        print(json.dumps({"trials": n, "batch": args.batch, "chunk_source": args.chunk_source,
                          "baseline_ref": args.baseline_ref,
                          "s_per_trial": {k: round(v / n, 3) for k, v in seconds.items()},
                          **{f"speedup_vs_{ref}": round(seconds[ref] / seconds["after"], 2)
                             for ref in seconds if ref != "after"},
                          "trials_that_differ": differ, "cells": cells}, indent=2))


class _Baseline:
    """The one-trial-at-a-time runner of git commit ``ref``, in a subprocess over a worktree of it."""

    _SNIPPET = """
import json, sys, time
import torch
import eventvla
assert eventvla.__file__.startswith(sys.argv[1]), eventvla.__file__
from eventvla.sim.closed_loop import Replayer
torch.set_num_threads(1)
run, kw, method, setting, trials, limit = json.loads(sys.argv[2])
rep = Replayer(run + "/bundle", run + "/finetune/final", **kw)
start = time.perf_counter()
recs = [rep.run_trial(method, setting, trial=i, seed=1000, time_limit_s=limit) for i in range(trials)]
spent = time.perf_counter() - start
print(json.dumps({"seconds": spent, "records": [{"stages": r["stages"], "trial": r["trial"],
                  "chunks": [{"cause": c["cause"], "start_tick": c["start_tick"]} for c in r["chunks"]]}
                 for r in recs]}))
"""

    def __init__(self, ref: str, where: Path, run: Path, kw: dict):
        import atexit
        import subprocess

        repo = Path(__file__).resolve().parents[1]
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", "--quiet", str(where), ref], check=True)
        # (the temporary folder goes first; prune then drops the worktree's record)
        atexit.register(subprocess.run, ["git", "-C", str(repo), "worktree", "prune"])
        self.where, self.run_dir, self.kw = where, str(Path(run).resolve()), kw

    def run(self, method: str, setting: str, trials: int, limit: float) -> tuple[float, list[dict]]:
        import subprocess

        env = {**os.environ, "PYTHONPATH": str(self.where), "OMP_NUM_THREADS": "1"}
        args = json.dumps([self.run_dir, self.kw, method, setting, trials, limit])
        done = subprocess.run([sys.executable, "-c", self._SNIPPET, str(self.where), args], env=env, check=True,
                              capture_output=True, text=True, cwd=self.where)
        out = json.loads(done.stdout.strip().splitlines()[-1])
        return out["seconds"], out["records"]


if __name__ == "__main__":
    main()
