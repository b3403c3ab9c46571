"""Recording speed as a multiple of real time, against bare physics stepping + rendering.

Baseline: the same World stepped with a constant action and both cameras rendered (no teleop, no
JPEG, no log writing). Recorder: ``eventvla.sim.record.record`` in-process (1 worker) and with
``--workers`` processes. Optionally times the base-corpus preset (``--corpus N`` episodes) and
extrapolates to 400 episodes.

Usage:
    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sim_record_speed.py --episodes 8 --workers 2
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from eventvla.config import load_config
from eventvla.sim.record import EpisodeCounts, RecordConfig, record
from eventvla.sim.world import World, WorldConfig


def baseline(steps: int, image_size: int) -> float:
    """Sim seconds per wall second of physics + rendering only."""
    with World(WorldConfig(image_size=image_size, seed=0, time_limit_s=1e9)) as w:
        obs = w.reset()
        action = np.array(obs.state)
        start = time.perf_counter()
        for _ in range(steps):
            w.step(action)
        wall = time.perf_counter() - start
        return steps / 30 / wall


def timed_record(cfg: RecordConfig) -> tuple[float, dict]:
    start = time.perf_counter()
    summary = record(cfg)
    return time.perf_counter() - start, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per recorder run (half per task)")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--format", default="mcap")
    parser.add_argument("--corpus", type=int, default=0, help="also time N base-corpus episodes")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    per_task = max(args.episodes // 2, 1)
    dynamic = max(per_task // 2, 1)
    counts = EpisodeCounts(static=per_task - dynamic, dynamic=dynamic)
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        # Baseline and recorder alternate, so that load from other processes hits both alike.
        for rep in range(args.repeats):
            base = baseline(300, args.image_size)
            print(f"[{rep}] baseline physics+render {args.image_size}px: {base:.1f}x real time "
                  f"({1000 / (base * 30):.2f} ms per control step)")
            for workers in sorted({1, args.workers}):
                cfg = RecordConfig(output_dir=f"{tmp}/r{rep}w{workers}", episodes=counts, image_size=args.image_size,
                                   format=args.format, workers=workers)
                wall, s = timed_record(cfg)
                speed = s["sim_s"] / wall
                ratios.append((workers, speed, speed / base))
                print(f"[{rep}] record {args.format} {args.image_size}px workers={workers}: {s['episodes']} episodes, "
                      f"{s['sim_s']:.1f} s sim in {wall:.1f} s wall = {speed:.1f}x real time "
                      f"({speed / base:.2f}x the baseline)")
        for workers in sorted({1, args.workers}):
            mine = [r for r in ratios if r[0] == workers]
            print(f"median over {len(mine)} runs, workers={workers}: {np.median([r[1] for r in mine]):.1f}x real time, "
                  f"{np.median([r[2] for r in mine]):.2f}x the baseline")
        if args.corpus:
            cfg = load_config("sim_record", RecordConfig, ["sim_preset=base_corpus", f"output_dir={tmp}/corpus",
                                                          f"episodes.static={max(args.corpus // 2, 1)}",
                                                          f"workers={args.workers}"])
            wall, s = timed_record(cfg)
            print(f"base corpus ({cfg.image_size}px, layout {cfg.layout}, workers={cfg.workers}): {s['episodes']} "
                  f"episodes in {wall:.1f} s = {s['sim_s'] / wall:.1f}x real time; 400 episodes ~ "
                  f"{wall / s['episodes'] * 400 / 60:.1f} min; success {s['success']}")


if __name__ == "__main__":
    main()
