"""``eventvla inspect-log``: the listing of a real sim log, and a drafted topic map that imports the sim's
MCAP and bag unchanged, to the same frames as the hand-written sim preset."""

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.ingest import import_logs
from eventvla.ingest.errors import EXIT_BAD_INPUT
from eventvla.ingest.inspect import inspect_log


def data_columns(root, *names):
    files = sorted((root / "data").rglob("*.parquet"))
    return {n: np.concatenate([np.asarray(pq.read_table(f, columns=[n])[n].to_pylist()) for f in files]) for n in names}


def test_inspect_lists_types_rates_joint_names_and_images(sim_logs):
    path = next(sim_logs.rglob("dynamic/*.mcap"))
    info = {t.topic: t for t in inspect_log(path).topics}
    js = info["/joint_states"]
    assert js.msgtype == "sensor_msgs/msg/JointState" and js.names == ["x", "y", "z", "gripper"]
    assert js.rate_hz == pytest.approx(100, rel=0.02) and 0 < js.jitter_ms < 6 and js.gaps == 0
    assert info["/camera/front/compressed"].image == "jpeg 64x64"
    assert info["/camera/wrist/compressed"].rate_hz == pytest.approx(30, rel=0.02)
    assert {"task", "condition", "instruction"} <= set(info["/episode/info"].json_keys)
    assert "kind" in info["/sim/perturbation"].json_keys and info["/sim/perturbation"].zero_stamps == 0


def test_inspect_finds_a_gap(make_log):
    from eventvla.ingest.synthetic import sim_messages

    msgs = [m for m in sim_messages(seed=1, duration_s=2.0)
            if not (m.topic == "/camera/wrist/compressed" and 1.0 <= m.log_time_ns * 1e-9 < 1.33)]
    wrist = {t.topic: t for t in inspect_log(make_log("gap.mcap", msgs)).topics}["/camera/wrist/compressed"]
    assert wrist.gaps == 1 and wrist.longest_gap_s == pytest.approx(0.367, abs=0.01)


@pytest.mark.parametrize("fmt", ["mcap", "bag"])
def test_the_drafted_topic_map_imports_the_sim_logs_unchanged(sim_logs, cfg_for, tmp_path, fmt):
    draft = tmp_path / "maps" / "drafted.yaml"
    draft.parent.mkdir()
    res = CliRunner().invoke(app, ["inspect-log", str(next(sim_logs.rglob(f"dynamic/*.{fmt}"))),
                                   "--draft-topic-map", str(draft)])
    assert res.exit_code == 0, res.output
    assert "/joint_states" in res.output and "names x y z gripper" in res.output and "wrote a draft" in res.output
    text = draft.read_text()
    assert "CHECK" in text and "/teleop/command" in text and "perturbation:" in text

    logs = sorted(sim_logs.rglob(f"*.{fmt}"))  # the static log too, which has no perturbation message
    drafted = import_logs(cfg_for(logs, f"topic_map={draft}", output=tmp_path / "drafted"))
    preset = import_logs(cfg_for(logs, "topic_map=sim", output=tmp_path / "preset"))
    assert drafted.exit_code == 0 and drafted.episodes == 2 and drafted.frames_dropped == 0
    assert [s["condition"] for s in drafted.episode_summaries] == [s["condition"] for s in preset.episode_summaries]
    keys = ("observation.state", "action", "stamp.front", "stamp.state", "event.perturbation", "episode.condition")
    a, b = data_columns(tmp_path / "drafted", *keys), data_columns(tmp_path / "preset", *keys)
    for key in keys:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert a["event.perturbation"].sum() >= 1


def test_inspect_of_a_missing_or_broken_log_names_it(tmp_path):
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"not an mcap")
    res = CliRunner().invoke(app, ["inspect-log", str(bad)])
    assert res.exit_code == EXIT_BAD_INPUT and str(bad) in res.output and "not a readable MCAP" in res.output
