"""Every kind of bad input: the message names the file and the problem, the exit code says what
happened, and a failed import leaves nothing in the output folder."""

import json
import math
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.ingest.errors import EXIT_BAD_INPUT, EXIT_RECOVERED_WITH_LOSS, EXIT_SKIPPED, EXIT_USAGE
from eventvla.ingest.synthetic import JOINTS, Msg, sim_messages, with_fields, write_log


@pytest.fixture
def run(tmp_path):
    """run(*paths, *overrides) -> (exit code, output) of `eventvla import-logs ... --output tmp/dataset`."""

    def invoke(*args):
        result = CliRunner().invoke(app, ["import-logs", *map(str, args), "--output", str(tmp_path / "dataset"),
                                          "use_videos=false", "workers=1"])
        return result.exit_code, result.output

    return invoke


@pytest.fixture
def failed_cleanly(tmp_path, leftovers):
    """failed_cleanly(code, output, expected_code, *needles): the code, the message, nothing left behind."""

    def check(code, out, expected_code, *needles):
        assert code == expected_code, out
        for needle in needles:
            assert needle in out, (needle, out)
        assert leftovers(tmp_path / "dataset") == []

    return check


def js_msgs(**kw):
    return sim_messages(seed=1, duration_s=1.5, **kw)


def test_truncated_mcap_recovers_complete_chunks_with_exit_3(make_log, run, tmp_path):
    path = make_log("pick_place/dynamic/t.mcap", js_msgs())
    full = path.read_bytes()
    path.write_bytes(full[: int(len(full) * 0.6)])
    code, out = run(path)
    assert code == EXIT_RECOVERED_WITH_LOSS, out
    assert "recovered with loss" in out and str(path) in out and "truncated" in out
    lines = out.strip().splitlines()  # the result lines last: the count, the loss, what exit code 3 means
    assert lines[-3].startswith("imported 1 episode(s)") and lines[-2].startswith(f"recovered with loss: {path}")
    assert lines[-1].startswith("exit code 3: imported, but data was lost")
    summary = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())
    loss = summary["losses"][0]
    assert loss["kind"] == "truncated" and loss["bytes_in_file"] == int(len(full) * 0.6)
    assert 0 < loss["bytes_unusable"] < loss["bytes_in_file"] and loss["chunks_recovered"] >= 1
    assert 0.2 < loss["last_log_time_s"] < 1.2 and loss["messages_recovered"] > 50
    assert 5 < summary["frames"] < 40  # the first ~60 % of a 45-frame episode


def test_corrupt_chunk_fails_its_crc_and_is_skipped_with_exit_3(make_log, run, tmp_path):
    msgs = js_msgs()
    path = write_log(tmp_path / "logs" / "pick_place" / "dynamic" / "c.mcap", msgs, compression="none",
                     chunk_bytes=8 * 1024)
    data = bytearray(path.read_bytes())
    jpeg = [m for m in msgs if m.topic == "/camera/front/compressed"][20].fields["data"]
    at = bytes(data).find(jpeg) + len(jpeg) // 2
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    code, out = run(path, "condition=dynamic", "instruction=x")
    assert code == EXIT_RECOVERED_WITH_LOSS, out
    assert "CRC mismatch" in out and str(path) in out
    summary = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())
    assert summary["losses"][0]["kind"] == "corrupt_chunks" and summary["frames_dropped"] > 0


def test_not_an_mcap_file(tmp_path, run, failed_cleanly):
    path = tmp_path / "logs" / "junk.mcap"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"this is not an mcap file at all" * 10)
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "not a readable MCAP file")


def test_truncated_ros1_bag_recovers_complete_chunks_with_exit_3(make_log, run, tmp_path):
    path = make_log("pick_place/dynamic/b.bag", js_msgs(), fmt="bag")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])  # no index, the last chunk cut (tests/ingest/test_damaged_logs.py)
    code, out = run(path)
    assert code == EXIT_RECOVERED_WITH_LOSS and f"recovered with loss: {path}" in out and "truncated" in out, out


def test_not_a_ros1_bag(make_log, run, tmp_path, failed_cleanly):
    path = make_log("pick_place/dynamic/b.bag", js_msgs(), fmt="bag")
    path.write_bytes(b"#NOTABAG V9.9\n" + path.read_bytes()[13:])
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "cannot read the log: not a readable ROS 1 bag header")


def test_missing_topic(make_log, run, tmp_path, failed_cleanly):
    path = make_log("pick_place/dynamic/m.mcap", [m for m in js_msgs() if m.topic != "/teleop/command"])
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "missing topic /teleop/command")


@pytest.mark.parametrize("kind", ["no_messages", "zero_bytes"])
def test_empty_log(make_log, run, tmp_path, kind, failed_cleanly):
    path = make_log("pick_place/dynamic/e.mcap", [])
    if kind == "zero_bytes":
        path.write_bytes(b"")
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path),
                   "empty log" if kind == "no_messages" else "empty file")


def test_zero_stamps_fall_back_to_log_time(make_log, run, tmp_path):
    msgs = with_fields(js_msgs(), "/joint_states", lambda i, f: {**f, "stamp_s": 0.0})
    path = make_log("pick_place/dynamic/z.mcap", msgs)
    code, out = run(path)
    assert code == 0, out
    summary = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())
    ep = summary["episode_summaries"][0]
    assert ep["zero_stamps_fallback"] == {"state": 150}
    assert "warning: 150 message(s) had a zero header stamp and took their log time instead" in out, out
    assert "{'state': 150}" in out
    import pyarrow.parquet as pq

    table = pq.read_table(next((tmp_path / "dataset" / "data").rglob("*.parquet")))
    log_ns = {m.log_time_ns for m in msgs if m.topic == "/joint_states"}
    # stamps are stored relative to the episode's first frame, exact to the nanosecond
    assert all(ep["stamp_origin_ns"] + round(s * 1e9) in log_ns for s in table["stamp.state"].to_pylist())


def test_backwards_stamps(make_log, run, tmp_path, failed_cleanly):
    msgs = with_fields(js_msgs(), "/joint_states", lambda i, f: {**f, "stamp_s": f["stamp_s"] - (0.5 if i == 40 else 0)})
    path = make_log("pick_place/dynamic/back.mcap", msgs)
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "/joint_states: stamps go backwards at message 40")


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_or_inf_values(make_log, run, tmp_path, bad, failed_cleanly):
    msgs = with_fields(js_msgs(), "/teleop/command",
                       lambda i, f: {**f, "position": [bad, 0, 0, 0] if i == 7 else f["position"]})
    path = make_log("pick_place/dynamic/nan.mcap", msgs)
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "/teleop/command: NaN/Inf in position at message 7")


def test_joint_set_change_mid_log(make_log, run, tmp_path, failed_cleanly):
    msgs = with_fields(js_msgs(), "/joint_states", lambda i, f: {**f, "name": JOINTS[:3], "position": f["position"][:3]}
                       if i >= 60 else f)
    path = make_log("pick_place/dynamic/shape.mcap", msgs)
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "message 60", "lacks joint(s) ['gripper']")


def test_image_encoding_change_mid_log(make_log, run, tmp_path, failed_cleanly):
    import cv2

    def to_png(i, f):
        if i < 10:
            return f
        img = cv2.imdecode(np.frombuffer(f["data"], np.uint8), cv2.IMREAD_COLOR)
        return {**f, "format": "png", "data": cv2.imencode(".png", img)[1].tobytes()}

    path = make_log("pick_place/dynamic/enc.mcap", with_fields(js_msgs(), "/camera/wrist/compressed", to_png))
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "/camera/wrist/compressed",
                   "encoding/shape changed mid-log at message 10")


def test_image_size_change_mid_log(make_log, run, tmp_path, failed_cleanly):
    import cv2

    def shrink(i, f):
        if i < 20:
            return f
        img = cv2.imdecode(np.frombuffer(f["data"], np.uint8), cv2.IMREAD_COLOR)[:16, :16]
        return {**f, "data": cv2.imencode(".jpg", img)[1].tobytes()}

    path = make_log("pick_place/dynamic/size.mcap", with_fields(js_msgs(), "/camera/front/compressed", shrink))
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "image shape changed mid-log", "(32, 32) -> (16, 16)")


def test_unknown_message_type(make_log, run, tmp_path, failed_cleanly):
    msgs = [Msg(m.topic, "std_msgs/msg/String", m.log_time_ns, {"data": "{}"}) if m.topic == "/joint_states" else m
            for m in js_msgs()]
    path = make_log("pick_place/dynamic/type.mcap", msgs)
    code, out = run(path)
    failed_cleanly(code, out, EXIT_BAD_INPUT, str(path),
                   "/joint_states: unknown message type std_msgs/msg/String")


def test_skip_bad_continues_past_a_bad_log_and_lists_it(make_log, run, tmp_path):
    good = make_log("pick_place/dynamic/good.mcap", js_msgs())
    bad = make_log("pick_place/dynamic/bad.mcap", [m for m in js_msgs() if m.topic != "/joint_states"])
    code, out = run(good, bad, "--skip-bad")
    assert code == EXIT_SKIPPED, out
    assert f"skipped: {bad}" in out and "missing topic /joint_states" in out
    assert out.strip().splitlines()[-2].startswith(f"skipped: {bad}")
    assert out.strip().splitlines()[-1].startswith("exit code 4: imported, but bad logs or episodes were skipped")
    summary = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())
    assert summary["episodes"] == 1 and summary["skipped"][0]["source"] == str(bad)
    assert summary["episode_summaries"][0]["source"] == str(good)


def test_skip_bad_skips_one_episode_of_a_multi_episode_log(make_log, run, tmp_path):
    second = with_fields(sim_messages(seed=2, duration_s=1.5, start_s=2.0), "/joint_states",
                         lambda i, f: {**f, "position": [math.nan] * 4 if i == 3 else f["position"]})
    path = make_log("pick_place/dynamic/multi.mcap", sorted(js_msgs() + second, key=lambda m: m.log_time_ns))
    code, out = run(path, "--skip-bad")
    assert code == EXIT_SKIPPED and "(episode 1 of the log)" in out and "NaN/Inf" in out, out
    assert json.loads((tmp_path / "dataset" / "import_summary.json").read_text())["episodes"] == 1


def test_existing_output_and_bad_paths_are_usage_errors(make_log, run, tmp_path, failed_cleanly):
    good = make_log("pick_place/dynamic/good.mcap", js_msgs())
    (tmp_path / "dataset").mkdir()
    (tmp_path / "dataset" / "notes.txt").write_text("not a dataset")
    code, out = run(good)  # a folder that is not a stage output: refused, and kept
    assert code == EXIT_USAGE and "no run_config.json" in out and "overwrite=true" in out, out
    assert (tmp_path / "dataset" / "notes.txt").read_text() == "not a dataset"
    (tmp_path / "dataset" / "notes.txt").unlink()
    code, out = run(good)  # an empty folder is imported into
    assert code == 0 and (tmp_path / "dataset" / "_SUCCESS").is_file(), out
    shutil.rmtree(tmp_path / "dataset")
    code, out = run(tmp_path / "nope.mcap")
    failed_cleanly(code, out, EXIT_BAD_INPUT, "nope.mcap", "no such file")
    code, out = run(good, "on_missing=sometimes")
    failed_cleanly(code, out, EXIT_USAGE, "on_missing")


@pytest.mark.parametrize("on_missing", ["drop", "reject"])
def test_a_gap_beyond_max_age_drops_frames_or_rejects_the_episode(make_log, run, tmp_path, on_missing,
                                                                  failed_cleanly):
    msgs = [m for m in js_msgs() if not (m.topic == "/camera/front/compressed" and 1.0 <= m.log_time_ns * 1e-9 < 1.2)]
    path = make_log("pick_place/dynamic/gap.mcap", msgs)
    code, out = run(path, f"on_missing={on_missing}")
    if on_missing == "reject":
        failed_cleanly(code, out, EXIT_BAD_INPUT, str(path), "miss a stream beyond its max age", "'front'")
        return
    assert code == 0, out
    eps = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())["episode_summaries"]
    assert [(e["log_episode"], e["piece"], e["pieces"]) for e in eps] == [(0, 0, 2), (0, 1, 2)]  # on_gap=split
    # 6 images missing (1.0 .. 1.167 s): the grid points 1.05 .. 1.18 s hold an image older than 50 ms
    # (the one at ~1.017 s is 50 ms +- jitter away from the last image before the gap)
    # (state_at=camera: the first frame's image may predate the first joint state; that frame has no
    # state at its image's time and is dropped as well)
    missing = eps[0]["missing_per_stream"]
    assert missing["front"] in (5, 6) and sum(e["frames_dropped"] for e in eps) == missing["front"] + missing["state"]
    assert missing["state"] <= 1
    assert sum(e["frames_kept"] + e["frames_dropped"] for e in eps) == eps[0]["frames_grid"]
