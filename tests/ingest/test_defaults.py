"""Defaults a user with their own rig meets: the task name from the instruction, one image size per
camera, no empty folders left by LeRobot's image staging."""

import numpy as np

from eventvla.ingest import import_logs
from eventvla.ingest.decode import decode_log, task_from_instruction
from eventvla.ingest.synthetic import sim_messages, write_log
from eventvla.lerobot_datasets import lerobot_dataset


def test_task_name_from_the_instruction():
    assert task_from_instruction("Pick up the cup.") == "pick_up_the_cup"
    assert task_from_instruction("  place   it -- there ") == "place_it_there"
    assert task_from_instruction("!!!") == "task"


def test_task_defaults_to_the_instruction_when_instruction_and_condition_are_given(cfg_for, tmp_path):
    """A log outside any <task>/<condition>/ folder, with no info topic or metadata."""
    msgs = [m for m in sim_messages(seed=5, duration_s=1.0) if m.topic != "/episode/info"]
    path = write_log(tmp_path / "my_logs" / "run1.mcap", msgs)
    ep = decode_log(path, cfg_for(path, "instruction=Pick up the cup", "condition=static")).episodes[0]
    assert (ep.task, ep.instruction, ep.condition) == ("pick_up_the_cup", "Pick up the cup", "static")
    ep = decode_log(path, cfg_for(path, "instruction=Pick up the cup", "condition=static", "task=cups")).episodes[0]
    assert ep.task == "cups"  # a given task wins


def test_each_camera_may_have_its_own_image_size_and_no_empty_folders_stay(make_log, cfg_for, tmp_path):
    path = make_log("pick_place/dynamic/ep000001.mcap", duration_s=1.0)
    report = import_logs(cfg_for(path, "topic_map.cameras.wrist.image_size=[24,40]"))
    assert report.exit_code == 0
    ds = lerobot_dataset("eventvla/dataset", root=tmp_path / "dataset")
    assert list(ds.meta.features["observation.images.front"]["shape"]) == [64, 64, 3]  # the map's image_size
    assert list(ds.meta.features["observation.images.wrist"]["shape"]) == [24, 40, 3]
    assert tuple(ds[3]["observation.images.wrist"].shape) == (3, 24, 40)
    assert np.asarray(ds[3]["observation.images.wrist"]).std() > 0  # a real picture, not padding
    assert not (tmp_path / "dataset" / "images").exists()  # use_videos=false: frames are in the Parquet files


def test_a_bad_camera_image_size_is_a_usage_error(make_log, cfg_for):
    import pytest

    from eventvla.errors import UsageError

    path = make_log("pick_place/dynamic/ep000001.mcap", duration_s=0.5)
    with pytest.raises(UsageError, match=r"topic_map.cameras.wrist.image_size=\[24\], expected \[height, width\]"):
        import_logs(cfg_for(path, "topic_map.cameras.wrist.image_size=[24]"))
