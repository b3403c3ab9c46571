"""When and where the gripper closes on the cube, from a benchmark's trial records: pick_place's Pick
stage, method by method.

A static ``pick_place`` trial's world has no perturbation, so its executed actions (the record's
``actions``) replayed in a fresh world of the same seed retrace the trial's free-space approach to the
cube. The record keeps the actions to 6 decimals, and contact is chaotic: after the fingers touch the
cube a replay can come out otherwise than the trial did, so the outcome is the record's (``pick``) and
the replay's agreement is counted (``replay_agrees``). At the first tick where the gripper command closes,
it reads the gripper's offset from the cube (mm) and which chunk was executing (the last to arrive): under a long gap the
whole grasp runs open loop from the chunk predicted at the trial's first observation, so the Pick rate
under g = 45 measures the policy's open-loop precision from one frame.

Usage:
    .venv/bin/python benchmarks/grasp_replay.py --bench runs/default/benchmark [--methods gap0 gap45]
        [--setting static_obstacle] [--out runs/x/grasp.json]
Prints one JSON object: {method: {trials, pick, replay_agrees, closed, close_tick_median, close_in_first_chunk,
offset_mm_median {picked, missed}, offset_mm_p90 {...}}}.
"""

from __future__ import annotations

import argparse

import numpy as np
from _records import add_arguments, per_method


def replay_trial(record: dict) -> dict:
    """The close tick, the chunk executing then and the gripper-cube offset (mm) of one static trial."""
    from eventvla.sim.world import World, WorldConfig

    if record.get("condition") != "static" or record.get("task") != "pick_place":
        raise SystemExit(f"trial {record.get('setting')}/{record.get('trial')}: replay needs a static pick_place "
                         "trial (a dynamic one's perturbations react to the policy's motion)")
    cfg = WorldConfig(task=record["task"], condition=record["condition"], seed=int(record["seed"]),
                      time_limit_s=float(record["time_limit_s"]))
    arrivals = [int(c["arrival_tick"]) for c in record["chunks"] if c.get("arrival_tick") is not None
                and not c.get("rejected")]
    close_tick, offset = None, None
    with World(cfg, lazy_images=True) as world:
        world.reset()
        previous = None
        for tick, action in enumerate(np.asarray(record["actions"], dtype=np.float64)):
            if close_tick is None and previous is not None and previous > 0.5 >= action[3]:
                close_tick, offset = tick, (world.hand_pos() - world.cube_pos()) * 1000.0
            previous = action[3]
            world.step(action)
        stages = world.stages()
    chunk = 0 if close_tick is None else sum(a <= close_tick for a in arrivals)  # the last to arrive executes
    return {"pick": bool(record["stages"]["pick"]), "replay_agrees": stages == record["stages"],
            "close_tick": close_tick, "chunk": chunk,
            "offset_mm": None if offset is None else float(np.linalg.norm(offset))}


def summarise(rows: list[dict]) -> dict:
    closed = [r for r in rows if r["close_tick"] is not None]

    def stat(picked: bool, q: float) -> float | None:
        values = [r["offset_mm"] for r in closed if r["pick"] == picked]
        return round(float(np.quantile(values, q)), 1) if values else None

    return {"trials": len(rows), "pick": sum(r["pick"] for r in rows), "replay_agrees": sum(r["replay_agrees"] for r in rows),
            "closed": len(closed),
            "close_tick_median": float(np.median([r["close_tick"] for r in closed])) if closed else None,
            "close_in_first_chunk": sum(r["chunk"] == 1 for r in closed),
            "offset_mm_median": {"picked": stat(True, 0.5), "missed": stat(False, 0.5)},
            "offset_mm_p90": {"picked": stat(True, 0.9), "missed": stat(False, 0.9)}}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser, "static_obstacle", "a static pick_place setting")
    args = parser.parse_args(argv)
    return per_method(args, lambda records: summarise([replay_trial(r) for r in records]))


if __name__ == "__main__":
    main()
