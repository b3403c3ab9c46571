"""Scale: worker processes that write sub-datasets merged by lerobot's aggregation, and ranks plus an
aggregate step, give the dataset, sidecar, summary and exit code of a one-worker import of the same logs."""

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from eventvla.errors import InputError, OutputExistsError
from eventvla.ingest import import_logs
from eventvla.ingest.errors import EXIT_SKIPPED, LogError
from eventvla.ingest.synthetic import sim_messages
from eventvla.ingest.writer import split_logs

#: lerobot's quantile estimate of a frame-index range is not shift-invariant: its merge shifts each
#: sub-dataset's per-episode ``index`` quantiles by the episode offset, which lands within 0.01 of the
#: estimate a one-process import makes over the shifted range (a bookkeeping column; nothing normalizes it).
INDEX_QUANTILE_ATOL = 0.05
#: import_summary.json keys (and config keys) that say where the work ran, not what was written.
RUNTIME = ("workers", "start_method", "rank", "world_size", "aggregate", "overwrite", "dry_run")


@pytest.fixture
def sim_inputs(sim_logs):
    """The sim world's static and dynamic episode, each as MCAP and as ROS 1 bag: 4 logs."""
    logs = sorted(sim_logs.rglob("*.mcap")) + sorted(sim_logs.rglob("*.bag"))
    assert len(logs) == 4
    return logs


def assert_same_dataset(a, b):
    """Every data row frame by frame (images and the per-frame episode columns included), LeRobot's info
    (features and totals), episodes and tasks tables, the sidecar, the summary; stats to float tolerance."""
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in [f for f in files if f.parts[0] == "data"]:
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        assert ta.column_names == tb.column_names and ta.num_rows == tb.num_rows, rel
        for column in ta.column_names:
            assert ta.column(column).to_pylist() == tb.column(column).to_pylist(), (rel, column)
    assert "episode.condition" in ta.column_names and "episode.task" in ta.column_names
    assert "event.perturbation" in ta.column_names
    assert json.loads((a / "meta/info.json").read_text()) == json.loads((b / "meta/info.json").read_text())
    assert (a / "meta/eventvla_episodes.jsonl").read_text() == (b / "meta/eventvla_episodes.jsonl").read_text()
    assert pq.read_table(a / "meta/tasks.parquet").equals(pq.read_table(b / "meta/tasks.parquet"))
    ea, eb = (pq.read_table(r / "meta/episodes/chunk-000/file-000.parquet").to_pandas() for r in (a, b))
    assert list(ea.columns) == list(eb.columns)
    for column in ea.columns:
        va, vb = ea[column].tolist(), eb[column].tolist()
        if column.endswith("timestamp") or column.startswith("stats/"):
            atol = INDEX_QUANTILE_ATOL if column.startswith("stats/index/q") else 1e-6
            np.testing.assert_allclose(np.array(va, dtype=float), np.array(vb, dtype=float), rtol=1e-6, atol=atol,
                                       err_msg=column)
        else:
            assert va == vb, column
    sa, sb = (json.loads((r / "meta/stats.json").read_text()) for r in (a, b))
    assert sa.keys() == sb.keys()
    for key in sa:
        for stat in sa[key]:
            atol = INDEX_QUANTILE_ATOL if key == "index" and stat.startswith("q") else 1e-6
            np.testing.assert_allclose(np.array(sa[key][stat], dtype=float), np.array(sb[key][stat], dtype=float),
                                       rtol=1e-6, atol=atol, err_msg=f"{key}/{stat}")
    assert summary(a) == summary(b)


def summary(root):
    s = json.loads((root / "import_summary.json").read_text())
    s.pop("output_dir")
    s.pop("ranks", None)
    s["config"] = {k: v for k, v in s["config"].items() if k not in RUNTIME and k != "output_dir"}
    return s


def test_two_workers_write_the_dataset_one_worker_writes(sim_inputs, cfg_for, tmp_path):
    one = import_logs(cfg_for(sim_inputs, "workers=1", output=tmp_path / "w1"))
    two = import_logs(cfg_for(sim_inputs, "workers=2", output=tmp_path / "w2"))
    assert one.episodes == two.episodes == 4 and one.exit_code == two.exit_code == 0
    assert one.to_dict() | {"output_dir": ""} == two.to_dict() | {"output_dir": ""}
    assert_same_dataset(tmp_path / "w1", tmp_path / "w2")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w1", "w2"]  # no sub-dataset or temporary left


def test_the_merge_reads_the_episode_table_lerobot_reads(sim_inputs, cfg_for, tmp_path):
    # The merge reads each source's episodes without their stats columns through pyarrow: the same
    # columns, types and rows as lerobot's load_episodes (HF datasets reads every stats column first).
    from lerobot.datasets.io_utils import load_episodes

    from eventvla.lerobot_datasets import _episodes_without_stats

    import_logs(cfg_for(sim_inputs[:2], "workers=1", output=tmp_path / "d"))
    ours, theirs = _episodes_without_stats(tmp_path / "d"), load_episodes(tmp_path / "d")
    assert ours.features == theirs.features and not any(k.startswith("stats/") for k in ours.features)
    assert ours.to_dict() == theirs.to_dict() and ours.num_rows == 2


@pytest.mark.slow  # the video variant of the two-worker import (AV1 encoding, 10 s)
def test_two_workers_with_videos_give_the_same_videos(sim_inputs, cfg_for, tmp_path):
    import av

    for w in (1, 2):
        import_logs(cfg_for(sim_inputs, f"workers={w}", "use_videos=true", output=tmp_path / f"w{w}"))
    assert_same_dataset(tmp_path / "w1", tmp_path / "w2")
    videos = sorted((tmp_path / "w1" / "videos").rglob("*.mp4"))
    assert len(videos) == 2
    for video in videos:
        frames = []
        for root in ("w1", "w2"):
            with av.open(str(tmp_path / root / video.relative_to(tmp_path / "w1"))) as f:
                frames.append([fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)])
        assert len(frames[0]) == len(frames[1]) > 0
        for x, y in zip(*frames, strict=True):
            np.testing.assert_array_equal(x, y)


def test_each_worker_runs_on_its_share_of_the_cpus(sim_inputs, cfg_for, tmp_path, monkeypatch):
    # Every worker's video encoder, OpenCV and torch get cpu_count // workers threads: with each
    # library's default (one thread per core in every worker) 2 workers were 1.50x of 1 worker on
    # 2 cores, with the share 1.65x (benchmarks/ingest_speed.py).
    import eventvla.lerobot_datasets as lerobot_datasets

    real, seen = lerobot_datasets.create_lerobot_dataset, tmp_path / "seen"
    seen.mkdir()

    def recording(*args, **kwargs):  # runs in the forked worker: what it was given, into a file
        import cv2
        import torch

        (seen / str(os.getpid())).write_text(json.dumps(
            [kwargs.get("encoder_threads"), cv2.getNumThreads(), torch.get_num_threads()]))
        return real(*args, **kwargs)

    monkeypatch.setattr(lerobot_datasets, "create_lerobot_dataset", recording)
    import_logs(cfg_for(sim_inputs[:2], "workers=2", output=tmp_path / "w2"))
    share = max(1, (os.cpu_count() or 1) // 2)
    workers = [json.loads(f.read_text()) for f in seen.iterdir()]
    assert len(workers) == 2 and all(w == [share, share, share] for w in workers), workers
    assert not (seen / str(os.getpid())).exists()  # the parent wrote nothing itself


def test_the_first_bad_log_in_input_order_fails_the_import_as_with_one_worker(make_log, cfg_for, tmp_path,
                                                                              leftovers):
    logs = [make_log(f"pick_place/dynamic/ep{k}.mcap", seed=k + 1, duration_s=1.5) for k in range(3)]
    bad = make_log("pick_place/dynamic/ep3.mcap", [m for m in sim_messages(seed=4, duration_s=1.5)
                                                   if m.topic != "/joint_states"])
    errors = []
    for w in (1, 2):
        with pytest.raises(LogError) as err:
            import_logs(cfg_for([*logs, bad], f"workers={w}", output=tmp_path / f"w{w}"))
        errors.append(str(err.value))
        assert leftovers(tmp_path / f"w{w}") == []
    assert errors[0] == errors[1] and str(bad) in errors[0] and "missing topic /joint_states" in errors[0]

    reports = [import_logs(cfg_for([*logs, bad], f"workers={w}", "skip_bad=true", output=tmp_path / f"s{w}"))
               for w in (1, 2)]
    assert reports[0].exit_code == reports[1].exit_code == EXIT_SKIPPED
    assert_same_dataset(tmp_path / "s1", tmp_path / "s2")


def test_logs_are_cut_into_contiguous_shares_balanced_by_size(tmp_path):
    logs = []
    for k, size in enumerate([10, 10, 10, 10, 40, 10, 10]):
        logs.append(tmp_path / f"{k}.mcap")
        logs[-1].write_bytes(b"x" * size)
    shares = split_logs(logs, 2)
    assert [p for s in shares for p in s] == logs  # input order, every log once
    assert [len(s) for s in shares] == [4, 3]
    assert [len(s) for s in split_logs(logs[:1], 3)] == [0, 1, 0]  # more shares than logs: some empty


def run_rank(cfg_for, logs, out, rank, world, monkeypatch, *overrides):
    monkeypatch.setenv("RANK", str(rank))
    monkeypatch.setenv("WORLD_SIZE", str(world))
    try:
        return import_logs(cfg_for(logs, *overrides, output=out))
    finally:
        monkeypatch.delenv("RANK")
        monkeypatch.delenv("WORLD_SIZE")


def test_two_ranks_and_aggregate_give_the_single_process_import(sim_inputs, cfg_for, tmp_path, monkeypatch):
    out = tmp_path / "ranked"
    reports = [run_rank(cfg_for, sim_inputs, out, r, 2, monkeypatch) for r in (0, 1)]
    assert [r.logs for r in reports] == [2, 2] and sum(r.episodes for r in reports) == 4
    for r in (0, 1):
        assert (out / ".ranks" / f"rank-{r:05d}" / "_SUCCESS").is_file()
    assert not (out / "_SUCCESS").exists()
    # a finished rank is skipped on rerun (its files are not rewritten)
    marker = out / ".ranks" / "rank-00001" / "_SUCCESS"
    before = marker.stat().st_mtime_ns
    assert run_rank(cfg_for, sim_inputs, out, 1, 2, monkeypatch).to_dict() == reports[1].to_dict()
    assert marker.stat().st_mtime_ns == before

    merged = import_logs(cfg_for([], "aggregate=true", output=out))
    assert merged.episodes == 4 and merged.exit_code == 0
    assert not (out / ".ranks").exists()  # merged: the rank folders are gone with the old contents
    import_logs(cfg_for(sim_inputs, "workers=1", output=tmp_path / "single"))
    assert_same_dataset(tmp_path / "single", out)
    assert json.loads((out / "import_summary.json").read_text())["ranks"] == 2


def test_aggregate_names_a_missing_rank(sim_inputs, cfg_for, tmp_path, monkeypatch):
    out = tmp_path / "ranked"
    run_rank(cfg_for, sim_inputs, out, 0, 3, monkeypatch)
    run_rank(cfg_for, sim_inputs, out, 2, 3, monkeypatch)
    with pytest.raises(InputError, match=r"rank\(s\) \[1\] of world_size 3 not finished") as err:
        import_logs(cfg_for([], "aggregate=true", output=out))
    assert str(out / ".ranks" / "rank-00001" / "_SUCCESS") in str(err.value) and "RANK=1 WORLD_SIZE=3" in str(err.value)
    with pytest.raises(InputError, match="no finished rank"):
        import_logs(cfg_for([], "aggregate=true", output=tmp_path / "nothing"))
    # the CLI: exit code 1 and the message
    from eventvla.cli import app

    res = CliRunner().invoke(app, ["import-logs", "aggregate", "--output", str(out)])
    assert res.exit_code == 1 and "rank(s) [1] of world_size 3" in res.output, res.output


def test_a_rank_rerun_with_other_options_is_refused(sim_inputs, cfg_for, tmp_path, monkeypatch):
    out = tmp_path / "ranked"
    run_rank(cfg_for, sim_inputs[:2], out, 0, 2, monkeypatch)
    with pytest.raises(OutputExistsError, match=r"rank.json.*min_frames: \(default\) -> 5"):
        run_rank(cfg_for, sim_inputs[:2], out, 0, 2, monkeypatch, "min_frames=5")


def test_the_cli_runs_a_rank_then_aggregate(sim_inputs, tmp_path):
    from eventvla.cli import app

    out = tmp_path / "ranked"
    base = ["import-logs", *map(str, sim_inputs[:2]), "--output", str(out), "use_videos=false", "workers=1"]
    for r in (0, 1):
        res = CliRunner().invoke(app, base, env={**os.environ, "RANK": str(r), "WORLD_SIZE": "2"})
        assert res.exit_code == 0 and f"(rank {r} of 2; when every rank is done" in res.output, res.output
    res = CliRunner().invoke(app, ["import-logs", "aggregate", "--output", str(out)])
    assert res.exit_code == 0 and "imported 2 episode(s)" in res.output and str(out) in res.output, res.output
