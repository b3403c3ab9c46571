"""Success rate of the scripted teleoperator per task and condition (stage checks of the world).

Usage:
    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sim_teleop_success.py --episodes 20
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from eventvla.sim.scene import CONDITIONS, TASKS
from eventvla.sim.teleop import ScriptedTeleop
from eventvla.sim.world import World, WorldConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reaction-delay", type=float, default=0.3)
    parser.add_argument("--layout", default="default", choices=["default", "wide"])
    args = parser.parse_args()
    table = {}
    start = time.perf_counter()
    for task in TASKS:
        for condition in CONDITIONS:
            ok, durations, events, failures = 0, [], [], []
            for seed in range(args.seed, args.seed + args.episodes):
                with World(WorldConfig(task=task, condition=condition, seed=seed, render=False,
                                       layout=args.layout)) as w:
                    obs = w.reset()
                    teleop = ScriptedTeleop(w, reaction_delay_s=args.reaction_delay, seed=seed)
                    while not w.done:
                        obs = w.step(teleop.act(obs))
                    full = w.stages()["full"]
                    ok += full
                    durations.append(w.t)
                    events.append(len(w.perturbations))
                    if not full:
                        failures.append({"seed": seed, **w.stages(), "contact": w.obstacle_contact})
            table[f"{task}/{condition}"] = {
                "success": ok, "episodes": args.episodes, "rate": ok / args.episodes,
                "duration_s_mean": round(float(np.mean(durations)), 2),
                "duration_s_range": [round(min(durations), 2), round(max(durations), 2)],
                "perturbations_mean": round(float(np.mean(events)), 2), "failures": failures}
            cell = table[f"{task}/{condition}"]
            print(f"{task:14s} {condition:8s} success {ok:3d}/{args.episodes} ({cell['rate']:.0%})  "
                  f"duration {cell['duration_s_mean']:.2f} s {cell['duration_s_range']}  "
                  f"perturbations/ep {cell['perturbations_mean']:.2f}")
    print(f"wall {time.perf_counter() - start:.1f} s")
    print(json.dumps(table))


if __name__ == "__main__":
    main()
