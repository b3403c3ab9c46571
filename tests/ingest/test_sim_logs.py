"""Logs recorded by the real sim world (``eventvla.sim.record``) import with the sim preset; the MCAP
and the ROS 1 bag of the same episode give identical frames; values match the log."""

import json

import numpy as np
import pytest

from eventvla.ingest import import_logs
from eventvla.ingest.decode import decode_log
from eventvla.ingest.readers import read_log


def test_sim_recorded_logs_import_with_the_sim_preset(sim_logs, cfg_for, tmp_path):
    mcaps = sorted(sim_logs.rglob("*.mcap"))
    assert len(mcaps) == 2
    report = import_logs(cfg_for(mcaps))
    assert report.exit_code == 0 and report.episodes == 2 and report.frames_dropped == 0
    infos = [json.loads(line) for line in (tmp_path / "dataset" / "meta" / "eventvla_episodes.jsonl").open()]
    assert sorted(i["condition"] for i in infos) == ["dynamic", "static"]
    assert {i["task"] for i in infos} == {"pick_place"} and all(i["instruction"] for i in infos)
    for info, path in zip(infos, mcaps, strict=True):
        log = read_log(path, {"/sim/perturbation", "/joint_states"})
        events = [m for m in log.messages if m.topic == "/sim/perturbation"]
        assert len(info["perturbation_frames"]) == len(events)  # static: none; dynamic: each one on a frame
        grid0 = info["summary"]["grid_start_s"]
        for frame, m in zip(info["perturbation_frames"], events, strict=True):
            t = m.log_time_ns * 1e-9
            assert grid0 + (frame - 1) / 30 < t <= grid0 + frame / 30 + 1e-9


def test_sim_mcap_and_bag_of_one_episode_give_identical_frames_matching_the_log(sim_logs, cfg_for):
    stem = sorted(sim_logs.rglob("*.mcap"))[0].with_suffix("")
    cfg = cfg_for([stem.with_suffix(".mcap")])
    a = decode_log(stem.with_suffix(".mcap"), cfg).episodes[0]
    b = decode_log(stem.with_suffix(".bag"), cfg).episodes[0]
    assert a.frames.keys() == b.frames.keys() and a.num_frames > 60
    for key in a.frames:
        np.testing.assert_array_equal(a.frames[key], b.frames[key], err_msg=key)
    # every state row is the /joint_states sample whose stamp the row records
    from eventvla.ingest.messages import header_stamp_ns

    log = read_log(stem.with_suffix(".mcap"), {"/joint_states"})
    by_stamp = {header_stamp_ns(m.msg): np.asarray(m.msg.position, np.float32) for m in log.messages}
    origin_ns = a.summary["stamp_origin_ns"]  # stamps are relative to the episode's frame 0, exact to the ns
    for row, stamp in zip(a.frames["observation.state"], a.frames["stamp.state"][:, 0], strict=True):
        np.testing.assert_array_equal(row, by_stamp[origin_ns + round(float(stamp) * 1e9)])


def test_the_state_is_sampled_at_the_reference_cameras_image_stamp(sim_logs, cfg_for):
    """state_at=camera: the state row is the latest 100 Hz sample at or before the front image's stamp
    (about one state period older at most, plus stamp jitter); state_at=grid samples it half a frame
    after the image."""
    path = sorted(sim_logs.rglob("*.mcap"))[0]
    at_camera = decode_log(path, cfg_for([path])).episodes[0].frames
    lag = at_camera["stamp.state"][:, 0] - at_camera["stamp.front"][:, 0]
    assert (lag <= 1e-9).all() and (lag > -0.02).all() and lag.mean() > -0.008
    at_grid = decode_log(path, cfg_for([path], "topic_map.state_at=grid")).episodes[0].frames
    lag_grid = at_grid["stamp.state"][:, 0] - at_grid["stamp.front"][:, 0]
    assert lag_grid.mean() > 0.008 and lag.mean() < 0.0


def test_an_unknown_state_at_is_a_usage_error(sim_logs, cfg_for):
    from eventvla.errors import UsageError

    path = sorted(sim_logs.rglob("*.mcap"))[0]
    with pytest.raises(UsageError, match="state_at"):
        import_logs(cfg_for([path], "topic_map.state_at=image"))


def test_a_normal_import_prints_one_result_line_and_no_traceback(sim_logs, tmp_path):
    """The CLI in a subprocess, as a user runs it, with the default video encoding: no torchcodec
    loading traceback (the video backend is pinned without importing it where FFmpeg is missing), no
    per-episode "Map" bars, no AV1 encoder banner or FFmpeg info notes; the result line last."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("eventvla")
    res = subprocess.run([str(exe), "import-logs", str(sim_logs), "--output", str(tmp_path / "ds"), "workers=1"],
                         capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert list((tmp_path / "ds" / "videos").rglob("*.mp4"))  # the encoder did run
    for noise in ("Traceback", "libtorchcodec", "Map:", "Svt[", "moov atom"):
        assert noise not in res.stderr and noise not in res.stdout, noise
    assert res.stderr.strip() == "", res.stderr[-2000:]  # no tty: no bar; nothing went wrong: nothing to say
    assert res.stdout.strip().splitlines() == [res.stdout.strip()]
    assert res.stdout.startswith("imported 2 episode(s)")


def test_the_scene_state_imports_as_environment_state_matching_the_log(sim_logs, cfg_for, tmp_path):
    """/sim/scene_state -> observation.environment_state, declared in info.json with its names; each row
    is the logged sample it holds. Without the topic in the map the dataset has no such feature."""
    from eventvla.ingest.messages import header_stamp_ns
    from eventvla.keys import ENV_STATE
    from eventvla.sim.world import SCENE_STATE_NAMES

    path = sorted(sim_logs.rglob("*.mcap"))[0]
    ep = decode_log(path, cfg_for([path])).episodes[0]
    log = read_log(path, {"/sim/scene_state"})
    by_stamp = {header_stamp_ns(m.msg): np.asarray(m.msg.position, np.float32) for m in log.messages}
    origin = ep.summary["stamp_origin_ns"]
    rows = ep.frames[ENV_STATE]
    assert rows.shape == (ep.num_frames, len(SCENE_STATE_NAMES))
    for row, stamp in zip(rows, ep.frames["stamp.environment_state"][:, 0], strict=True):
        np.testing.assert_array_equal(row, by_stamp[origin + round(float(stamp) * 1e9)])
    assert np.ptp(rows[:, 2]) > 0.02  # the cube is lifted: the state moves with the scene
    import_logs(cfg_for([path]))
    info = json.loads((tmp_path / "dataset" / "meta" / "info.json").read_text())
    assert info["features"][ENV_STATE]["names"] == list(SCENE_STATE_NAMES)
    without = decode_log(path, cfg_for([path], "topic_map.environment_state.topic=")).episodes[0]
    assert ENV_STATE not in without.frames and without.num_frames == ep.num_frames
