"""Closed-loop replay speed as a multiple of real time, against bare world stepping.

Baseline: the same World (same image size, both cameras rendered) stepped with a constant action:
physics + rendering only. Replay: ``Replayer.run_trial`` (policy inference at the scheduler's
rate, the bundle's estimator at 15 Hz, accounting) per method, on the tiny random-init policy and
decoder (built here in a temporary folder, as the tests do) or on ``--run-dir``'s bundle and policy.
Both run in this process with one torch thread (the benchmark's worker setting).

Usage:
    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/replay_speed.py --seconds 8 \
        --methods event gap5 dynamicvla sync [--threshold 0]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def bare_world(seconds: float, image_size: int) -> float:
    """Sim seconds per wall second of physics + rendering only."""
    from eventvla.sim.world import World, WorldConfig

    steps = int(seconds * 30)
    with World(WorldConfig(image_size=image_size, seed=0, time_limit_s=1e9)) as w:
        action = np.array(w.reset().state)
        start = time.perf_counter()
        for _ in range(steps):
            w.step(action)
        return steps / 30 / (time.perf_counter() - start)


def tiny_run(root: Path, image_size: int, threshold: float) -> Path:
    """A random-init tiny policy (via the adapter), a random-init decoder, thresholds and the bundle."""
    import torch

    from eventvla.events.decoder import DecoderConfig, EventDecoder, save_decoder
    from eventvla.export import ExportConfig, export_bundle
    from eventvla.io import atomic_write_json
    from eventvla.policy.adapter import ABS_ACTION_STATS, build_policy, save_policy
    from eventvla.policy.variants import PolicyConfig

    names = ["x", "y", "z", "gripper"]
    feats = {**{c: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
                for c in ("observation.images.front", "observation.images.wrist")},
             "observation.state": {"dtype": "float32", "shape": (4,), "names": names},
             "action": {"dtype": "float32", "shape": (4,), "names": names}}
    lo, hi = np.array([-0.3, -0.25, 0.0, 0.0]), np.array([0.3, 0.25, 0.3, 1.0])
    absolute = {"q01": lo, "q99": hi, "mean": (lo + hi) / 2, "std": np.ones(4), "min": lo, "max": hi}
    rel = {"q01": -0.1 * np.ones(4), "q99": 0.1 * np.ones(4), "mean": np.zeros(4), "std": np.ones(4),
           "min": -np.ones(4), "max": np.ones(4)}
    policy = build_policy(PolicyConfig(variant="tiny", device="cpu"), feats,
                          {"observation.state": absolute, "action": rel, ABS_ACTION_STATS: absolute}, seed=0)
    save_policy(policy, root / "finetune" / "final")
    n, t, w = policy.feature_shape
    torch.manual_seed(1)
    dcfg = DecoderConfig(n_cams=n, tokens=t, width=w, pool_grid=2, score_scale=0.05)
    save_decoder(EventDecoder(dcfg), dcfg, root / "decoder", metadata={"note": "random init"})
    atomic_write_json(root / "thresholds.json", {"percentile": 90, "consecutive": 2, "tasks": {
        t: {"threshold": threshold, "n_static_pairs": 1} for t in ("pick_place", "moving_target")}})
    export_bundle(ExportConfig(run_dir=str(root), policy_dir=str(root / "finetune/final"),
                               decoder_dir=str(root / "decoder"), thresholds=str(root / "thresholds.json"),
                               output_dir=str(root / "bundle")))
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, help="Use <run-dir>/bundle and <run-dir>/finetune/final.")
    ap.add_argument("--image-size", type=int, default=64, help="Camera size of the tiny policy built here.")
    ap.add_argument("--seconds", type=float, default=8.0, help="Sim seconds per measurement.")
    ap.add_argument("--setting", default="dynamic_obstacle")
    ap.add_argument("--methods", nargs="+", default=["event", "gap5", "dynamicvla", "sync"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--threshold", type=float, default=1.0,
                    help="Event threshold of the tiny bundle. The random decoder scores about 0.05: 1.0 = events "
                         "as rare as after calibration (the estimator runs, the gap H - d rules); 0 = an event "
                         "every second evaluation (the worst case).")
    args = ap.parse_args()

    import torch

    from eventvla.sim.closed_loop import Replayer

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run_dir or tiny_run(Path(tmp), args.image_size, args.threshold)
        rep = Replayer(run / "bundle", run / "finetune" / "final", threads=args.threads)
        rep.run_trial("event", args.setting, trial=0, time_limit_s=0.5)  # warm-up (lazy init, caches)
        base = bare_world(args.seconds, rep.image_size)
        print(f"bare world ({rep.image_size} px, 2 cameras): {base:.2f}x real time")
        print(f"{'method':12s} {'x real time':>12s} {'vs bare':>8s} {'inferences':>11s} {'events':>7s} {'estimator evals':>16s}")
        for method in args.methods:
            start = time.perf_counter()
            rec = rep.run_trial(method, args.setting, trial=0, time_limit_s=args.seconds)
            speed = rec["sim_time_s"] / (time.perf_counter() - start)
            acc = rec["accounting"]
            print(f"{method:12s} {speed:11.2f}x {speed / base:8.2f} {acc['inferences']:11d} "
                  f"{acc['causes'].get('event', 0):7d} {acc['estimator_evaluations']:16d}")


if __name__ == "__main__":
    main()
