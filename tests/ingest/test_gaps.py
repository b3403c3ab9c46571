"""Dropped-frame gaps: ``on_gap=split`` (default) cuts the episode so that LeRobot's ``timestamp`` stays
the time since the episode's first frame; ``reject`` refuses it; ``keep`` keeps the frames flagged in
``valid``. Stamps are stored relative to the episode's frame 0."""

import json

import numpy as np
import pytest

from eventvla.ingest import import_logs
from eventvla.ingest.synthetic import sim_messages
from eventvla.lerobot_datasets import lerobot_dataset

FPS = 30
GAP = (1.0, 1.33)  # s: no wrist image in this window (a 0.33 s gap, longer than max_age_s = 0.05)


def gap_log(make_log, name="pick_place/dynamic/gap.mcap", perturb_at_s=(1.6,)):
    msgs = [m for m in sim_messages(seed=3, duration_s=2.5, perturb_at_s=perturb_at_s)
            if not (m.topic == "/camera/wrist/compressed" and GAP[0] <= m.log_time_ns * 1e-9 < GAP[1])]
    return make_log(name, msgs)


def arrow_columns(root, *names):
    """Columns through Arrow (float64 as stored; LeRobot's formatters give float32)."""
    ds = lerobot_dataset("eventvla/dataset", root=root)
    table = ds.hf_dataset.data.table
    return ds, {n: np.asarray(table.column(n).to_pylist()) for n in names}


def test_after_a_gap_timestamp_matches_the_stamps_within_one_frame_in_every_episode(make_log, cfg_for, tmp_path):
    path = gap_log(make_log)
    report = import_logs(cfg_for(path))
    assert report.exit_code == 0 and report.episodes == 2  # split at the gap
    ds, col = arrow_columns(tmp_path / "dataset", "episode_index", "frame_index", "timestamp", "stamp.front",
                            "stamp.wrist", "stamp.state", "stamp.action", "event.perturbation")
    for e in range(ds.meta.total_episodes):
        rows = col["episode_index"] == e
        t = col["timestamp"][rows]
        np.testing.assert_allclose(t, np.arange(rows.sum()) / FPS, atol=1e-6)
        for stream in ("front", "wrist", "state", "action"):
            lag = t - col[f"stamp.{stream}"][rows]  # held samples: at or before the frame, within one period
            assert (lag >= -1e-6).all() and (lag <= 1 / FPS).all(), (e, stream, lag.min(), lag.max())
    # the same through LeRobot's own (float32) items: relative stamps keep their precision there
    item = ds[int(np.flatnonzero(col["episode_index"] == 1)[-1])]
    assert abs(float(item["timestamp"]) - float(item["stamp.wrist"])) <= 1 / FPS
    # the two pieces hold the log's time: the second starts after the gap
    infos = [json.loads(line) for line in (tmp_path / "dataset" / "meta" / "eventvla_episodes.jsonl").open()]
    start = [i["summary"]["stamp_origin_ns"] * 1e-9 for i in infos]
    assert start[1] - start[0] >= GAP[1] - GAP[0]
    assert [(i["summary"]["log_episode"], i["summary"]["piece"]) for i in infos] == [(0, 0), (0, 1)]
    # the perturbation at 1.6 s lands in the second piece, on its first frame at or after 1.6 s
    (f,) = infos[1]["perturbation_frames"]
    assert infos[0]["perturbation_frames"] == []
    assert start[1] + (f - 1) / FPS < 1.6 <= start[1] + f / FPS + 1e-9
    assert col["event.perturbation"][col["episode_index"] == 1].tolist() == [int(k == f) for k in range(infos[1]["num_frames"])]
    # lerobot's stats of a stamp column are now those of time within an episode (about 1 s spread)
    stats = json.loads((tmp_path / "dataset" / "meta" / "stats.json").read_text())
    assert 0.1 < stats["stamp.front"]["std"][0] < 1.0 and stats["stamp.front"]["max"][0] < 1.4


def test_on_gap_keep_keeps_the_frames_and_flags_them_invalid(make_log, cfg_for, tmp_path):
    path = gap_log(make_log)
    report = import_logs(cfg_for(path, "on_gap=keep"))
    assert report.episodes == 1
    ds, col = arrow_columns(tmp_path / "dataset", "timestamp", "valid", "stamp.wrist")
    assert ds.meta.features["valid"]["dtype"] == "int8"
    np.testing.assert_allclose(col["timestamp"], np.arange(len(col["timestamp"])) / FPS, atol=1e-6)
    lag = col["timestamp"] - col["stamp.wrist"]
    invalid = col["valid"] == 0
    # exactly the frames whose wrist image is older than its max age, about 0.33 s - 0.05 s of them
    assert invalid.tolist() == (lag > 0.05 + 1e-9).tolist()
    assert 7 <= invalid.sum() <= 10 and (lag[~invalid] <= 1 / FPS).all()
    assert report.episode_summaries[0]["frames_invalid"] == int(invalid.sum())


def test_on_gap_reject_names_the_file_the_gap_and_the_stream(make_log, cfg_for):
    from eventvla.errors import InputError

    path = gap_log(make_log)
    with pytest.raises(InputError) as err:
        import_logs(cfg_for(path, "on_gap=reject"))
    for needle in (str(path), "gap", "['wrist']", "on_gap=reject"):
        assert needle in str(err.value), (needle, str(err.value))


def test_without_a_gap_nothing_is_split_and_no_validity_column_is_added(make_log, cfg_for, tmp_path):
    path = make_log("pick_place/static/ok.mcap", duration_s=1.5)
    report = import_logs(cfg_for(path))
    assert report.episodes == 1 and report.episode_summaries[0]["pieces"] == 1
    assert "valid" not in lerobot_dataset("eventvla/dataset", root=tmp_path / "dataset").meta.features


def test_an_unknown_on_gap_is_a_usage_error(make_log, cfg_for):
    from eventvla.errors import UsageError

    with pytest.raises(UsageError, match="on_gap='sometimes'"):
        import_logs(cfg_for(make_log("pick_place/static/ok.mcap", duration_s=0.5), "on_gap=sometimes"))
