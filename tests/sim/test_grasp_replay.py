"""benchmarks/grasp_replay.py on a scripted operator's static pick_place episode, written as a trial record."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _teleop_record(tmp_path: Path, teleop_episode, seed: int) -> Path:
    """A static pick_place trial record of the scripted operator: the fields grasp_replay reads."""
    actions = []
    world, _, _ = teleop_episode("pick_place", "static", seed, actions=actions, time_limit_s=12.0)
    folder = tmp_path / "bench" / "trials" / "gap45" / "static_obstacle"
    folder.mkdir(parents=True)
    record = {"task": "pick_place", "condition": "static", "setting": "static_obstacle", "trial": 0, "seed": seed,
              "time_limit_s": 12.0, "actions": actions, "stages": world.stages(),
              "chunks": [{"arrival_tick": 5, "rejected": None}, {"arrival_tick": 55, "rejected": None}]}
    (folder / "trial_0000.json").write_text(json.dumps(record))
    return folder / "trial_0000.json"


def test_grasp_replay_finds_the_operators_close_beside_the_cube_and_refuses_a_dynamic_trial(tmp_path, teleop_episode):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import grasp_replay

    path = _teleop_record(tmp_path, teleop_episode, seed=3)
    record = json.loads(path.read_text())
    assert record["stages"]["pick"]  # the operator picks this layout
    row = grasp_replay.replay_trial(record)
    assert row["pick"] and row["replay_agrees"] and row["close_tick"] is not None and row["offset_mm"] < 20.0
    assert row["chunk"] == (1 if row["close_tick"] < 55 else 2)
    out = grasp_replay.main(["--bench", str(tmp_path / "bench"), "--methods", "gap45", "--out", str(tmp_path / "g.json")])
    assert out["gap45"]["pick"] == 1 and json.loads((tmp_path / "g.json").read_text()) == out
    never_closed = grasp_replay.replay_trial(dict(record, actions=[a[:3] + [1.0] for a in record["actions"]]))
    assert never_closed["close_tick"] is None and not never_closed["replay_agrees"]  # it picks nothing
    with pytest.raises(SystemExit, match="static pick_place"):
        grasp_replay.replay_trial(dict(record, condition="dynamic"))
