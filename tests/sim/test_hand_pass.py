"""benchmarks/hand_pass.py on a scripted operator's dynamic pick_place episode, written as a trial record."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_hand_pass_reads_the_operators_clearance_and_a_path_that_goes_through_the_hand(tmp_path, teleop_episode):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import hand_pass

    actions = []
    world, _, _ = teleop_episode("pick_place", "dynamic", 41, actions=actions)
    moves = [{"t": p.t, "kind": p.kind, **p.details} for p in world.perturbations]
    assert moves and world.stages()["full"]
    record = {"task": "pick_place", "setting": "dynamic_obstacle", "trial": 0, "actions": actions,
              "perturbations": moves, "obstacle_contact": world.obstacle_contact}
    passed = hand_pass.closest_approaches(record)[0]
    assert 0.07 < passed < 0.15  # the operator's clearance (8.5-9.5 cm)

    # the same trial with the command driven straight through the spot the hand moved to
    straight = np.asarray(actions, dtype=np.float64)
    start = int(round(moves[0]["t"] * hand_pass.CONTROL_HZ))
    line = np.linspace(moves[0]["robot_xy"], moves[0]["to"], 30)
    straight[start:start + 30, :2] = line
    through = dict(record, actions=straight.tolist(), obstacle_contact=True)
    assert hand_pass.closest_approaches(through)[0] < 0.01

    folder = tmp_path / "bench" / "trials" / "gap0" / "dynamic_obstacle"
    folder.mkdir(parents=True)
    for i, r in enumerate((record, through)):
        (folder / f"trial_{i:04d}.json").write_text(json.dumps(r))
    out = hand_pass.main(["--bench", str(tmp_path / "bench"), "--methods", "gap0", "--out", str(tmp_path / "h.json")])
    assert out["gap0"]["trials"] == 2 and out["gap0"]["contact"] == 1 and out["gap0"]["near"] == 1
    assert json.loads((tmp_path / "h.json").read_text()) == out
    with pytest.raises(SystemExit, match="expected pick_place"):
        hand_pass.closest_approaches(dict(record, task="moving_target"))
