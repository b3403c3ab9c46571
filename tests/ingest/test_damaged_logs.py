"""Damaged logs answer like damaged MCAPs: a chunk that fails to decompress, parse or decode is skipped and
reported (exit code 3, ``losses``), an unreadable header is one error line naming the file (exit code 1),
never a traceback; a damaged log among others skipped with --skip-bad leaves the other episodes as they were."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.ingest.errors import EXIT_BAD_INPUT, EXIT_OK, EXIT_RECOVERED_WITH_LOSS, EXIT_SKIPPED
from eventvla.ingest.synthetic import sim_messages, write_log

REPO = Path(__file__).resolve().parents[2]
MSGS = sim_messages(seed=1, duration_s=1.5)


def import_logs(tmp_path, *args, out="dataset", dry_run=False):
    res = CliRunner().invoke(app, ["import-logs", *map(str, args), "--output", str(tmp_path / out),
                                   "use_videos=false", "workers=1", *(["--dry-run"] if dry_run else [])])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res.exit_code, res.output


def bag(tmp_path, compression="lz4", name="b.bag"):
    """A ROS 1 bag of 16 chunks (8 KiB), and (record byte, data byte, data bytes) of each chunk."""
    from rosbags.rosbag1 import Reader

    path = write_log(tmp_path / "logs" / "pick_place" / "dynamic" / name, MSGS, compression=compression,
                     chunk_bytes=8192)
    with Reader(path) as r:
        chunks = [(c.pos, r.chunks[c.pos].datapos, r.chunks[c.pos].datasize) for c in r.chunk_infos]
    assert len(chunks) > 10
    return path, chunks


@pytest.mark.parametrize("compression,damage,error", [
    ("lz4", "flip", "LZ4F_getFrameInfo failed"),  # the lz4 frame's magic flipped
    ("lz4", "splice", "LZ4F_decompress failed"),  # a block of another chunk copied over the middle
    ("none", "flip", "Header could not be read"),  # the first record's header length flipped
    ("none", "zero", "cannot decode a sensor_msgs/msg/JointState message"),  # a message's bytes zeroed
])
def test_a_damaged_chunk_of_a_ros1_bag_is_skipped_and_reported(tmp_path, compression, damage, error):
    path, chunks = bag(tmp_path, compression)
    data = bytearray(path.read_bytes())
    pos, at, size = chunks[5]
    if damage == "flip":
        data[at:at + 4] = bytes(x ^ 0xFF for x in data[at:at + 4])
    elif damage == "splice":
        other = chunks[9][1] + 100
        data[at + size // 3:at + size // 3 + 256] = data[other:other + 256]
    else:
        data[at + size // 2:at + size // 2 + 64] = bytes(64)
    path.write_bytes(bytes(data))
    code, out = import_logs(tmp_path, path)
    assert code == EXIT_RECOVERED_WITH_LOSS and f"recovered with loss: {path}" in out, out
    loss = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())["losses"][0]
    assert loss["kind"] == "corrupt_chunks" and loss["chunks_recovered"] == len(chunks) - 1
    assert len(loss["corrupt_chunks"]) == 1 and loss["corrupt_chunks"][0].startswith(f"chunk at byte {pos} ")
    assert error in loss["corrupt_chunks"][0] and 0 < loss["messages_recovered"] < len(MSGS) - 10
    res = CliRunner().invoke(app, ["inspect-log", str(path)])
    assert res.exit_code == EXIT_OK and "damaged: " in res.output and "corrupt_chunks" in res.output, res.output


def test_a_cut_ros1_bag_keeps_its_complete_chunks(tmp_path):
    path, chunks = bag(tmp_path)
    path.write_bytes(path.read_bytes()[: chunks[8][1] + 100])  # inside chunk 8
    code, out = import_logs(tmp_path, path)
    assert code == EXIT_RECOVERED_WITH_LOSS, out
    loss = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())["losses"][0]
    assert loss["kind"] == "truncated" and loss["chunks_recovered"] == 8 and loss["corrupt_chunks"] == []
    assert loss["bytes_unusable"] == chunks[8][1] + 100 - chunks[8][0] and 0.4 < loss["last_log_time_s"] < 0.9


def test_an_unindexed_ros1_bag_is_read_whole_as_rosbag_reindex_would(tmp_path):
    path, _ = bag(tmp_path)
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at:at + 8] = bytes(8)  # as a recording that was killed leaves its header
    path.write_bytes(bytes(data))
    code, out = import_logs(tmp_path, path, dry_run=True)
    assert code == EXIT_RECOVERED_WITH_LOSS and "bag not indexed" in out and "rosbag reindex" in out, out
    assert f'"messages_recovered": {len(MSGS)}' in out and '"bytes_unusable": 0' in out


def test_a_ros1_bag_with_a_garbled_header_is_one_error_naming_it(tmp_path):
    path, _ = bag(tmp_path)
    data = bytearray(path.read_bytes())
    data[13:40] = b"\xff" * 27  # the bag header record: magic intact, header garbled
    path.write_bytes(bytes(data))
    for args in (["import-logs", str(path), "--output", str(tmp_path / "ds"), "--dry-run"], ["inspect-log", str(path)]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == EXIT_BAD_INPUT and isinstance(res.exception, SystemExit), res.output
        errors = [line for line in res.output.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and str(path) in errors[0] and "not a readable ROS 1 bag header" in errors[0]


def test_a_damaged_page_of_a_rosbag2_sqlite3_file_is_reported(tmp_path):
    folder = write_log(tmp_path / "logs" / "pick_place" / "dynamic" / "r2", MSGS, fmt="rosbag2-sqlite3")
    db = folder / "r2.db3"
    data = bytearray(db.read_bytes())
    jpeg = [m for m in MSGS if m.topic == "/camera/front/compressed"][20].fields["data"]
    page = data.index(jpeg) // 4096 * 4096
    data[page:page + 4096] = bytes(4096)  # one page of the messages table, zeroed
    db.write_bytes(bytes(data))
    code, out = import_logs(tmp_path, folder)
    assert code == EXIT_RECOVERED_WITH_LOSS, out
    loss = json.loads((tmp_path / "dataset" / "import_summary.json").read_text())["losses"][0]
    assert loss["file"] == "r2.db3" and loss["kind"] == "corrupt_chunks" and "of table messages" in out
    assert loss["messages_expected"]["/camera/front/compressed"] == 45  # what metadata.yaml counts, said so


def test_seeded_fuzz_of_damaged_logs_gives_no_traceback_and_no_hang(tmp_path):
    """5 damaged logs per format (one of each kind) through benchmarks/fuzz_damaged_logs.py (docs: 50)."""
    res = subprocess.run([sys.executable, str(REPO / "benchmarks/fuzz_damaged_logs.py"), "--per-format", "5",
                          "--timeout-s", "60", "--json", str(tmp_path / "cases.json")],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"})
    assert res.returncode == 0, res.stdout + res.stderr
    cases = json.loads((tmp_path / "cases.json").read_text())
    assert len(cases) == 15 and {c["format"] for c in cases} == {"bag", "mcap", "rosbag2-sqlite3"}
    assert all(c["import"] in (0, 1, 3) and c["inspect"] in (0, 1) and not c["problems"] for c in cases)
    assert {c["import"] for c in cases} >= {1, 3}  # the damage reaches both answers
    assert "| **bag** | all 5 |" in res.stdout


def test_a_damaged_log_skipped_among_others_leaves_their_episodes_identical(tmp_path):
    good_a = write_log(tmp_path / "logs" / "pick_place" / "dynamic" / "a.mcap", MSGS)
    good_b = write_log(tmp_path / "logs" / "pick_place" / "static" / "c.bag", sim_messages(seed=2, duration_s=1.5))
    bad, _ = bag(tmp_path, name="b.bag")
    bad.write_bytes(bad.read_bytes()[:13] + b"\xff" * 27 + bad.read_bytes()[40:])
    code, out = import_logs(tmp_path, good_a, bad, good_b, "--skip-bad", out="with_bad")
    assert code == EXIT_SKIPPED and f"skipped: {bad}" in out, out
    code, out = import_logs(tmp_path, good_a, good_b, out="clean")
    assert code == EXIT_OK, out
    a, b = tmp_path / "with_bad", tmp_path / "clean"
    files = sorted(p.relative_to(a) for p in (a / "data").rglob("*.parquet"))
    assert files and files == sorted(p.relative_to(b) for p in (b / "data").rglob("*.parquet"))
    for rel in files:
        assert pq.read_table(a / rel).to_pylist() == pq.read_table(b / rel).to_pylist(), rel
    assert (a / "meta/eventvla_episodes.jsonl").read_text() == (b / "meta/eventvla_episodes.jsonl").read_text()
    summary = json.loads((a / "import_summary.json").read_text())
    assert summary["episodes"] == 2 and [s["source"] for s in summary["skipped"]] == [str(bad)]
