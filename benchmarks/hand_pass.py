"""How closely the commanded path passes each hand moved into it, from a benchmark's trial records:
the dynamic obstacle's Avoid stage, method by method.

In a dynamic ``pick_place`` trial the operator's hand is put on the gripper's heading, 18-25 cm ahead
(``obstacle_moved`` perturbations, with the spot it moved ``to``). For each move this reads the record's
executed commands (``actions``, xy) from the move to the next move (or 3 s, the end of the trial) and
takes their closest approach to the hand's centre. The scripted expert passes at its clearance
(8.5-9.5 cm, a little less while it turns); a command path that does not bend comes within a few cm, and
the trial's ``obstacle_contact`` says whether the cube or gripper touched the hand.

Usage:
    .venv/bin/python benchmarks/hand_pass.py --bench runs/default/benchmark [--methods gap0 gap45]
        [--setting dynamic_obstacle] [--near-cm 6] [--out runs/x/hand_pass.json]
Prints one JSON object: {method: {trials, contact, moves, near (moves passed closer than --near-cm),
closest_cm_p10, closest_cm_median, closest_cm_p90}}.
"""

from __future__ import annotations

import argparse

import numpy as np
from _records import add_arguments, per_method

from eventvla.sim.scene import CONTROL_HZ

WINDOW_S = 3.0


def closest_approaches(record: dict) -> list[float]:
    """The command path's closest approach (m) to the hand after each of the trial's hand moves."""
    if record.get("task") != "pick_place":
        raise SystemExit(f"trial {record.get('setting')}/{record.get('trial')}: task {record.get('task')!r}, "
                         "expected pick_place (the hand moves only there)")
    xy = np.asarray(record["actions"], dtype=np.float64).reshape(-1, 4)[:, :2]  # (no actions: no approach)
    moves = [p for p in record["perturbations"] if p["kind"] == "obstacle_moved"]
    out = []
    for i, move in enumerate(moves):
        after = moves[i + 1] if i + 1 < len(moves) else None
        start = int(round(float(move["t"]) * CONTROL_HZ))
        stop = int(round(float(after["t"]) * CONTROL_HZ)) if after else start + int(WINDOW_S * CONTROL_HZ)
        path = xy[start:min(stop, len(xy))]
        if len(path):
            out.append(float(np.linalg.norm(path - np.asarray(move["to"], dtype=np.float64), axis=1).min()))
    return out


def summarise(records: list[dict], near_m: float) -> dict:
    closest = [d for r in records for d in closest_approaches(r)]

    def q(p: float) -> float | None:
        return round(100.0 * float(np.quantile(closest, p)), 1) if closest else None

    return {"trials": len(records), "contact": sum(bool(r["obstacle_contact"]) for r in records),
            "moves": len(closest), "near": sum(d < near_m for d in closest),
            "closest_cm_p10": q(0.1), "closest_cm_median": q(0.5), "closest_cm_p90": q(0.9)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser, "dynamic_obstacle", "a dynamic pick_place setting")
    parser.add_argument("--near-cm", type=float, default=6.0, help="count the moves passed closer than this")
    args = parser.parse_args(argv)
    return per_method(args, lambda records: summarise(records, args.near_cm / 100.0))


if __name__ == "__main__":
    main()
