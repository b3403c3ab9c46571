"""rosbag2 folders as rosbag2 writes them: metadata versions 4, 5 and the current one in each storage read
with the counts their metadata.yaml states, a count that cannot be met refused by name, and split folders
without metadata.yaml read in order (or refused with how to reindex them)."""

import shutil
from collections import Counter

import pytest
import yaml
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.ingest.errors import EXIT_BAD_INPUT, EXIT_OK, EXIT_RECOVERED_WITH_LOSS, LogError
from eventvla.ingest.readers import find_logs, read_log
from eventvla.ingest.synthetic import as_rosbag2_version, sim_messages, write_log


def tiny_msgs(seed=1, **kw):
    return sim_messages(seed=seed, duration_s=kw.pop("duration_s", 0.8), image_hw=(16, 16), **kw)


def metadata_counts(folder):
    info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}


def rosbags_count(folder):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([folder], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        return sum(1 for _ in reader.messages())


@pytest.fixture
def rosbag2(tmp_path):
    """rosbag2(storage, version) -> a folder under tmp_path/logs/pick_place/dynamic in that layout."""

    def make(storage, version=9, name="r2", msgs=None):
        folder = write_log(tmp_path / "logs" / "pick_place" / "dynamic" / name, msgs or tiny_msgs(),
                           fmt=f"rosbag2-{storage}")
        return as_rosbag2_version(folder, version) if version != 9 else folder

    return make


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("version", [4, 5, 9])
def test_every_metadata_version_reads_the_counts_its_metadata_states(rosbag2, storage, version):
    folder = rosbag2(storage, version)
    expected = metadata_counts(folder)
    assert sum(expected.values()) == len(tiny_msgs())
    if version < 9:  # the layout rosbags 0.11.9 reads nothing from (the case this reader exists for)
        assert rosbags_count(folder) == 0
    log = read_log(folder, None)
    assert Counter(m.topic for m in log.messages) == expected and log.loss is None
    js = sorted((m for m in log.messages if m.topic == "/joint_states"), key=lambda m: m.log_time_ns)
    original = [m for m in tiny_msgs() if m.topic == "/joint_states"]
    assert list(js[5].msg.position) == pytest.approx(original[5].fields["position"])
    res = CliRunner().invoke(app, ["inspect-log", str(folder)])
    assert res.exit_code == EXIT_OK, res.output
    line = next(x for x in res.output.splitlines() if x.startswith("/joint_states "))
    assert f" {expected['/joint_states']} " in line and "0.000 s of log time" not in res.output


def test_an_old_folder_imports(rosbag2, tmp_path):
    folder = rosbag2("sqlite3", 4)
    res = CliRunner().invoke(app, ["import-logs", str(folder), "--output", str(tmp_path / "ds"), "--dry-run",
                                   "use_videos=false", "workers=1"])
    assert res.exit_code == EXIT_OK and "would import 1 episode(s), 2" in res.output, res.output


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_fewer_messages_than_the_metadata_counts_is_an_error_naming_folder_topic_and_counts(rosbag2, storage):
    folder = rosbag2(storage)
    meta = folder / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    topic = next(t for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]
                 if t["topic_metadata"]["name"] == "/joint_states")
    read = topic["message_count"]
    topic["message_count"] = read + 3
    meta.write_text(yaml.safe_dump(info))
    with pytest.raises(LogError) as err:
        read_log(folder, None)
    assert str(folder) in str(err.value) and "/joint_states" in str(err.value)
    assert f"counts {read + 3} message(s), read {read}" in str(err.value)
    assert str(read_log(folder, {"/camera/front/compressed"}).path) == str(folder)  # other topics still read
    res = CliRunner().invoke(app, ["inspect-log", str(folder)])
    assert res.exit_code == EXIT_BAD_INPUT and res.output.count("error:") == 1 and "Traceback" not in res.output


def split_folder(tmp_path, storage, numbers=(9, 10), chunked=False):
    """A folder ``rec`` without metadata.yaml holding ``rec_<N>.<ext>`` files: the halves of one episode,
    as a split recording that was killed leaves them (numbers 9, 10: name order is not file order).
    rosbags writes an mcap file as one chunk; ``chunked``: 4 KiB chunks (mcap-ros2-support's writer)."""
    msgs = tiny_msgs(duration_s=1.2)
    half = len(msgs) // 2
    folder = tmp_path / "logs" / "pick_place" / "dynamic" / "rec"
    folder.mkdir(parents=True)
    ext = {"sqlite3": ".db3", "mcap": ".mcap"}[storage]
    for n, part in zip(numbers, (msgs[:half], msgs[half:]), strict=True):
        if chunked:
            write_log(folder / f"rec_{n}{ext}", part, chunk_bytes=4096)
            continue
        piece = write_log(tmp_path / f"piece{n}", part, fmt=f"rosbag2-{storage}")
        shutil.move(piece / f"piece{n}{ext}", folder / f"rec_{n}{ext}")
    return folder, msgs


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_split_folder_without_metadata_is_read_in_reindex_order(tmp_path, storage):
    folder, msgs = split_folder(tmp_path, storage)
    assert find_logs([tmp_path / "logs"]) == [folder]
    log = read_log(folder, None)
    assert Counter(m.topic for m in log.messages) == Counter(m.topic for m in msgs) and log.loss is None
    times = [m.log_time_ns for m in log.messages]
    assert max(times[: len(msgs) // 2]) < min(times[len(msgs) // 2:])  # rec_9 before rec_10
    draft = tmp_path / "rig.yaml"
    res = CliRunner().invoke(app, ["inspect-log", str(folder), "--draft-topic-map", str(draft)])
    assert res.exit_code == EXIT_OK and "/joint_states" in res.output and draft.is_file(), res.output


def test_a_killed_split_recording_keeps_its_complete_chunks(tmp_path):
    folder, msgs = split_folder(tmp_path, "mcap", chunked=True)
    last = folder / "rec_10.mcap"
    last.write_bytes(last.read_bytes()[: int(last.stat().st_size * 0.6)])
    res = CliRunner().invoke(app, ["import-logs", str(folder), "--output", str(tmp_path / "ds"), "--dry-run",
                                   "use_videos=false", "workers=1"])
    assert res.exit_code == EXIT_RECOVERED_WITH_LOSS, res.output
    assert f"recovered with loss: {folder}" in res.output and '"file": "rec_10.mcap"' in res.output


@pytest.mark.parametrize("case", ["no_storage", "compressed", "unnumbered"])
def test_a_folder_without_metadata_that_cannot_be_ordered_says_how_to_reindex(tmp_path, case):
    folder, _ = split_folder(tmp_path, "sqlite3", numbers=(0, 1))
    if case == "no_storage":
        for f in folder.iterdir():
            f.unlink()
    elif case == "compressed":
        (folder / "rec_1.db3").rename(folder / "rec_1.db3.zstd")
    else:
        (folder / "rec_1.db3").rename(folder / "other.db3")
    for args in (["inspect-log", str(folder)], ["inspect-log", str(folder), "--draft-topic-map", str(tmp_path / "d.yaml")]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == EXIT_BAD_INPUT and (res.exception is None or isinstance(res.exception, SystemExit))
        assert f"ros2 bag reindex {folder}" in res.output and str(folder) in res.output, res.output
        assert res.output.count("error:") == 1 and not (tmp_path / "d.yaml").exists()
