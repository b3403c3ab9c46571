"""Recorded logs: real ROS 2 MCAP and ROS 1 bags that AnyReader and the mcap reader open, with the
topics, rates, stamps and metadata of data/README.md section 1; reproducible; resumable."""

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from eventvla.sim.logs import EPOCH_NS, is_complete, read_metadata
from eventvla.sim.record import EpisodeCounts, RecordConfig, jobs, record, validate

TOPICS = {
    "/camera/front/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/wrist/compressed": "sensor_msgs/msg/CompressedImage",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/teleop/command": "sensor_msgs/msg/JointState",
    "/episode/info": "std_msgs/msg/String",
    "/sim/perturbation": "std_msgs/msg/String",
    "/sim/scene_state": "sensor_msgs/msg/JointState",
}  # (+ /teleop/dart_offset in DART recordings)


def _cfg(tmp_path, **kw):
    base = dict(output_dir=str(tmp_path / "logs"), task="pick_place", condition="dynamic",
                episodes=EpisodeCounts(static=0, dynamic=1), format="both", image_size=64, workers=1)
    return RecordConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    summary = record(_cfg(tmp))
    return tmp / "logs" / "pick_place" / "dynamic" / "ep000000", summary


def _read_any(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = defaultdict(list)
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, log_ns, raw in reader.messages():
            out[conn.topic].append((log_ns, reader.deserialize(raw, conn.msgtype)))
    return types, out


@pytest.mark.parametrize("ext", [".mcap", ".bag"])
def test_anyreader_sees_the_contract_topics_rates_and_stamps(recorded, ext):
    import cv2

    stem, summary = recorded
    types, msgs = _read_any(str(stem) + ext)
    assert types == TOPICS
    duration = summary["results"][0]["duration_s"]
    frames = round(duration * 30) + 1
    assert len(msgs["/camera/front/compressed"]) == len(msgs["/camera/wrist/compressed"]) == frames
    assert len(msgs["/teleop/command"]) == frames - 1
    scene = msgs["/sim/scene_state"]  # one privileged sample per camera frame, stamped exactly on it
    assert len(scene) == frames and [t for t, _ in scene] == [t for t, _ in msgs["/camera/front/compressed"]]
    assert list(scene[0][1].name) == ["cube_x", "cube_y", "cube_z", "plate_x", "plate_y", "obstacle_x", "obstacle_y"]
    assert len(msgs["/joint_states"]) == round(duration * 100) + 1
    for topic, hz in [("/camera/front/compressed", 30), ("/joint_states", 100), ("/teleop/command", 30)]:
        log = np.array([t for t, _ in msgs[topic]])
        assert np.allclose(np.diff(log) / 1e9, 1 / hz, atol=1e-6), topic  # log time is the sim clock
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs[topic]])
        jitter_ms = (stamps - log) / 1e6
        assert 0.3 < np.std(jitter_ms) < 5 and np.abs(jitter_ms).max() < 10, topic
    assert msgs["/episode/info"][0][0] == EPOCH_NS
    info = json.loads(msgs["/episode/info"][0][1].data)
    assert info == {"instruction": "pick up the red cube and place it on the plate", "task": "pick_place",
                    "condition": "dynamic", "seed": 0, "episode": 0}
    joint = msgs["/joint_states"][-1][1]
    assert list(joint.name) == ["x", "y", "z", "gripper"] and len(joint.position) == len(joint.velocity) == 4
    image = msgs["/camera/wrist/compressed"][10][1]
    assert image.format == "jpeg"
    assert cv2.imdecode(np.asarray(image.data, np.uint8), cv2.IMREAD_COLOR).shape == (64, 64, 3)
    events = [json.loads(m.data) for _, m in msgs["/sim/perturbation"]]
    assert events and events[0]["kind"] == "obstacle_moved"
    assert [round(e["t"], 6) for e in events] == [p["t"] for p in summary["results"][0]["perturbations"]]
    assert all(abs(t - EPOCH_NS - e["t"] * 1e9) < 1e3 for (t, _), e in zip(msgs["/sim/perturbation"], events, strict=True))


def test_mcap_reader_decodes_and_finds_the_episode_metadata(recorded):
    from mcap_ros2.reader import read_ros2_messages

    stem, _ = recorded
    counts = Counter(m.channel.topic for m in read_ros2_messages(str(stem) + ".mcap"))
    assert set(counts) == set(TOPICS) and counts["/episode/info"] == 1
    meta = read_metadata(str(stem) + ".mcap")
    assert meta["episode"] == {"instruction": "pick up the red cube and place it on the plate",
                               "task": "pick_place", "condition": "dynamic", "seed": "0", "episode": "0"}
    assert json.loads(meta["eventvla"]["stages"])["full"] is True


def test_same_seed_gives_identical_files(recorded, tmp_path):
    stem, _ = recorded
    record(_cfg(tmp_path))
    again = tmp_path / "logs" / "pick_place" / "dynamic" / "ep000000"
    for ext in (".mcap", ".bag"):
        assert Path(str(again) + ext).read_bytes() == Path(str(stem) + ext).read_bytes(), ext


def test_rerun_skips_complete_files_and_redoes_truncated_ones(tmp_path):
    cfg = _cfg(tmp_path, task="moving_target", condition="static", episodes=EpisodeCounts(2, 0), format="mcap")
    first = record(cfg)
    assert first["recorded"] == 2 and first["success"]["moving_target"]["static"]["success"] == 2
    paths = [Path(j.stem + ".mcap") for j in jobs(cfg)]
    assert [p.name for p in paths] == ["ep000000.mcap", "ep000001.mcap"]
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])
    assert not is_complete(paths[1]) and is_complete(paths[0])
    second = record(cfg)
    assert (second["recorded"], second["skipped"]) == (1, 1)
    assert paths[1].read_bytes() == data
    assert second["success"]["moving_target"]["static"]["episodes"] == 2  # read back from the metadata
    assert not list(paths[0].parent.glob(".*tmp*"))
    assert (tmp_path / "logs" / "config.yaml").is_file()


def test_parallel_workers_write_the_same_logs(tmp_path):
    serial = _cfg(tmp_path / "a", task="moving_target", episodes=EpisodeCounts(0, 2), format="mcap")
    parallel = _cfg(tmp_path / "b", task="moving_target", episodes=EpisodeCounts(0, 2), format="mcap", workers=2)
    record(serial)
    record(parallel)
    for a, b in zip(jobs(serial), jobs(parallel), strict=True):
        assert Path(a.stem + ".mcap").read_bytes() == Path(b.stem + ".mcap").read_bytes()


def test_bad_values_name_the_key(tmp_path):
    with pytest.raises(ValueError, match="format"):
        validate(_cfg(tmp_path, format="zip"))
    with pytest.raises(ValueError, match="task"):
        validate(_cfg(tmp_path, task="juggle"))


def test_a_truncated_bag_is_not_complete(recorded, tmp_path):
    stem, _ = recorded
    data = Path(str(stem) + ".bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert is_complete(str(stem) + ".bag") and not is_complete(cut)


def test_dart_recording_logs_the_clean_command_and_the_offset_on_its_own_topic(tmp_path):
    """DART: the world executes command + offset, the command topic keeps the operator's clean command.
    The operator plans from its own command, so until a phase change reads the (displaced) state, the
    commands equal those of the same seed recorded without noise, while the robot's joints do not."""
    from eventvla.sim.record import DartNoise

    kw = dict(condition="static", episodes=EpisodeCounts(static=1, dynamic=0), format="mcap", time_limit_s=2.0)
    record(_cfg(tmp_path / "clean", **kw))
    record(_cfg(tmp_path / "dart", dart=DartNoise(sigma_m=0.01), **kw))
    clean = _read_any(tmp_path / "clean" / "logs" / "pick_place" / "static" / "ep000000.mcap")[1]
    types, dart = _read_any(tmp_path / "dart" / "logs" / "pick_place" / "static" / "ep000000.mcap")
    assert types["/teleop/dart_offset"] == "sensor_msgs/msg/JointState" and "/teleop/dart_offset" not in clean
    offsets = np.array([m.position for _, m in dart["/teleop/dart_offset"]])
    assert len(offsets) == len(dart["/teleop/command"]) and (offsets[:, 3] == 0).all()
    assert 0.002 < np.abs(offsets[:, :3]).mean() < 0.02
    cmd = {k: np.array([m.position for _, m in v["/teleop/command"]])[:20] for k, v in (("c", clean), ("d", dart))}
    np.testing.assert_array_equal(cmd["c"], cmd["d"])  # the labels stay the operator's
    joints = {k: np.array([m.position for _, m in v["/joint_states"]])[:60] for k, v in (("c", clean), ("d", dart))}
    assert np.abs(joints["c"][:, :3] - joints["d"][:, :3]).max() > 0.002  # the robot was pushed off the path


def test_static_scene_episodes_follow_the_static_ones(tmp_path):
    """episodes.static_clear / static_transport: more static pick_place episodes (seeds continue) whose
    info names the scene; clear = the standing-hand layout of that seed with the hand parked; transport
    starts holding the cube with the hand standing ahead on the way to the plate."""
    from eventvla.sim.scene import OBSTACLE_PARK, sample_layout

    cfg = _cfg(tmp_path, task="all", condition="static", format="mcap", time_limit_s=4.0,
               episodes=EpisodeCounts(1, 0, static_clear=1, static_transport=1))
    listed = [(j.task, j.seed, j.static_scene) for j in jobs(cfg)]
    assert listed == [("pick_place", 0, "standing"), ("pick_place", 1, "clear"), ("pick_place", 2, "transport"),
                      ("moving_target", 0, "standing")]
    summary = record(cfg)
    cells = summary["success"]["pick_place"]
    assert {k: v["episodes"] for k, v in cells.items()} == {"static": 1, "static_clear": 1, "static_transport": 1}
    assert cells["static_transport"]["success"] == 1  # held, around the hand, placed within the 4 s
    info = [json.loads(_read_any(tmp_path / "logs" / "pick_place" / "static" / f"ep00000{i}.mcap")[1]
                       ["/episode/info"][0][1].data) for i in range(3)]
    assert "static_scene" not in info[0]  # standing-hand logs stay as they were
    assert (info[1]["static_scene"], info[2]["static_scene"]) == ("clear", "transport")
    for seed in (0, 1, 7):
        def draw(scene, seed=seed):
            return sample_layout(np.random.default_rng([seed, 0, 0]), "pick_place", "static", static_scene=scene)
        standing, clear, transport = draw("standing"), draw("clear"), draw("transport")
        assert np.linalg.norm(standing.obstacle_xy - OBSTACLE_PARK[:2]) > 0.1 and not standing.holding
        np.testing.assert_array_equal(clear.obstacle_xy, OBSTACLE_PARK[:2])
        for field in ("cube_xy", "plate_xy", "hand_start"):
            np.testing.assert_array_equal(getattr(standing, field), getattr(clear, field))
        way = transport.plate_xy - transport.cube_xy
        ahead = transport.obstacle_xy - transport.cube_xy
        assert transport.holding and np.allclose(transport.hand_start[:2], transport.cube_xy)
        assert 0.1 <= transport.hand_start[2] <= 0.13 and 0.1 < np.linalg.norm(ahead) < np.linalg.norm(way)
        assert ahead @ way / np.linalg.norm(way) / np.linalg.norm(ahead) > 0.99  # on the way to the plate
    with pytest.raises(ValueError, match="episodes"):
        validate(_cfg(tmp_path, episodes=EpisodeCounts(1, 0, static_transport=-1)))
    with pytest.raises(ValueError, match="static_scene"):
        sample_layout(np.random.default_rng(0), "pick_place", "static", static_scene="moving")
