"""End-to-end imports with the sim preset: real logs in, a real LeRobotDataset out, values checked
against the log under the resampling rule."""

import json

import cv2
import numpy as np
import pytest

from eventvla.config import load_config
from eventvla.episodes import read_episode_infos
from eventvla.ingest import ImportConfig, import_logs
from eventvla.ingest.decode import decode_log
from eventvla.ingest.synthetic import JOINTS, Msg, frame_image, sim_messages, write_log


def two_episode_messages():
    return sim_messages(seed=1, duration_s=2.0) + sim_messages(
        seed=2, duration_s=2.0, start_s=3.0, condition="static", task="moving_target", perturb_at_s=())


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("eventvla/dataset", root=root)


def columns(ds) -> dict[str, np.ndarray]:
    """Every non-image column as a 2-D array, read through Arrow: LeRobot's numpy/torch formatters cast
    float64 to float32, which would round the raw stamps (shape-(1,) features are stored as scalars)."""
    table = ds.hf_dataset.data.table
    out = {}
    for k in table.column_names:
        if not k.startswith("observation.images"):
            v = np.asarray(table.column(k).to_pylist())
            out[k] = v if k == "episode_index" else v.reshape(len(v), -1)
    return out


class by_stamp:  # noqa: N801
    """The messages of a topic looked up by header stamp (to the nanosecond the header holds)."""

    def __init__(self, msgs, topic):
        self.msgs = [m for m in msgs if m.topic == topic]
        self.stamps = np.array([m.fields["stamp_s"] for m in self.msgs])

    def __getitem__(self, stamp_s):
        j = int(np.argmin(np.abs(self.stamps - stamp_s)))
        assert abs(self.stamps[j] - stamp_s) < 1e-6, stamp_s  # float64 epoch seconds: about 0.2 us apart
        return j, self.msgs[j]


def test_multi_episode_mcap_imports_and_values_follow_the_resampling_rule(make_log, cfg_for, tmp_path):
    msgs = sorted(two_episode_messages(), key=lambda m: m.log_time_ns)
    path = make_log("pick_place/dynamic/ep000001.mcap", msgs)
    cfg = cfg_for(path)
    report = import_logs(cfg)
    assert report.exit_code == 0 and report.episodes == 2

    ds = load(cfg.output_dir)
    assert ds.meta.total_episodes == 2 and len(ds) == report.frames
    assert ds.meta.fps == 30 and ds.meta.features["observation.state"]["names"] == JOINTS
    table = columns(ds)
    infos = read_episode_infos(cfg.output_dir)
    assert [(e.task, e.condition) for e in infos] == [("pick_place", "dynamic"), ("moving_target", "static")]
    assert infos[0].instruction == "do pick_place 1" and infos[0].perturbation_kinds == ("obstacle_moved",)
    assert infos[1].perturbation_frames == ()

    state_msgs, cam_msgs = by_stamp(msgs, "/joint_states"), by_stamp(msgs, "/camera/front/compressed")
    all_state_stamps = state_msgs.stamps
    for e, info in enumerate(infos):
        rows = np.flatnonzero(table["episode_index"] == e)
        assert len(rows) == info.num_frames > 50
        # nothing dropped here, except maybe the first frame: its image can predate the first joint
        # state, so it has no state at its image's time (state_at=camera)
        first = info.summary["frames_dropped"]
        assert first == info.summary["missing_per_stream"]["state"] <= 1
        # stamps are stored relative to frame 0 of the episode (its grid time, stamp_origin_ns)
        origin = info.summary["stamp_origin_ns"] * 1e-9
        assert info.summary["grid_start_s"] == pytest.approx(origin, abs=1e-6)
        grid = origin + np.arange(len(rows)) / 30
        assert abs(table["timestamp"][rows, 0] - np.arange(len(rows)) / 30).max() < 1e-6
        for k, row in enumerate(rows):
            s = origin + float(table["stamp.state"][row][0])
            _, m = state_msgs[s]
            # the value is the sample's, the sample is the latest at the front image's stamp
            # (topic_map.state_at=camera), and young enough; the image is the latest at the grid time
            image_t = origin + float(table["stamp.front"][row][0])
            np.testing.assert_array_equal(table["observation.state"][row], np.float32(m.fields["position"]))
            assert image_t <= grid[k] + 1e-9 and s <= image_t + 1e-9 and image_t - s <= cfg.topic_map.state.max_age_s
            assert not ((all_state_stamps > s + 1e-9) & (all_state_stamps <= image_t + 1e-9)).any()
        # images: the held JPEG, decoded and resized (JPEG keeps the pattern within a few levels)
        for row in rows[::15]:
            j, _ = cam_msgs[origin + float(table["stamp.front"][row][0])]
            j_in_ep = j if e == 0 else j - 60
            got = (ds[int(row)]["observation.images.front"].numpy().transpose(1, 2, 0) * 255).round()
            err = [np.abs(got - cv2.resize(frame_image(j_in_ep + d, (32, 32), 0), (64, 64),
                                           interpolation=cv2.INTER_AREA)).mean() for d in (-1, 0, 1)]
            assert err[1] < 8.0 and err[1] < min(err[0], err[2]), err
        if info.perturbation_frames:
            f = info.perturbation_frames[0]
            assert table["event.perturbation"][rows].reshape(-1).tolist() == [int(i == f) for i in range(len(rows))]
            assert grid[f] >= 1.0 > grid[f - 1]  # perturbation at t = 1.0 s marks the first frame after it

    summary = json.loads((cfg.output_dir and (tmp_path / "dataset" / "import_summary.json")).read_text())
    assert summary["episodes"] == 2 and summary["exit_code"] == 0
    assert set(summary["episode_summaries"][0]["latency"]) == {"front", "wrist", "state", "action"}
    assert (tmp_path / "dataset" / "_SUCCESS").is_file()


def test_same_episode_as_mcap_bag_and_rosbag2_gives_identical_frames(make_log, cfg_for, tmp_path):
    msgs = sim_messages(seed=4, duration_s=1.5)
    paths = {fmt: make_log(name, msgs, fmt=fmt, seed=4) for fmt, name in [
        ("mcap", "pick_place/dynamic/a.mcap"), ("bag", "pick_place/dynamic/a.bag"),
        ("rosbag2-sqlite3", "pick_place/dynamic/r2_sqlite"), ("rosbag2-mcap", "pick_place/dynamic/r2_mcap")]}
    cfg = cfg_for(list(paths.values()))
    decoded = {fmt: decode_log(p, cfg).episodes[0] for fmt, p in paths.items()}
    ref = decoded["mcap"]
    for fmt, ep in decoded.items():
        assert (ep.task, ep.instruction, ep.condition) == (ref.task, ref.instruction, ref.condition), fmt
        assert ep.frames.keys() == ref.frames.keys()
        for key in ref.frames:
            np.testing.assert_array_equal(ep.frames[key], ref.frames[key], err_msg=f"{fmt} {key}")
    # and through the LeRobot write: the two episodes of the dataset hold the same frames
    import_logs(cfg_for([paths["mcap"], paths["bag"]]))
    table = columns(load(tmp_path / "dataset"))
    a, b = table["episode_index"] == 0, table["episode_index"] == 1
    for key in ("observation.state", "action", "stamp.front", "stamp.state", "event.perturbation"):
        np.testing.assert_array_equal(table[key][a], table[key][b], err_msg=key)


def test_video_dataset_loads_with_decoded_frames(make_log, cfg_for, tmp_path):
    path = make_log("pick_place/static/ep000003.mcap", seed=3, duration_s=1.0)
    cfg = cfg_for(path, "use_videos=true")
    import_logs(cfg)
    ds = load(cfg.output_dir)
    assert ds.meta.video_keys == ["observation.images.front", "observation.images.wrist"]
    assert list((tmp_path / "dataset" / "videos").rglob("*.mp4"))
    assert not (tmp_path / "dataset" / "images").exists()
    ep = decode_log(path, cfg).episodes[0]
    frame = ds[5]["observation.images.wrist"].numpy().transpose(1, 2, 0) * 255
    assert frame.shape == (64, 64, 3)
    assert np.abs(frame - ep.frames["observation.images.wrist"][5]).mean() < 12.0  # lossy AV1


def test_a_folder_with_the_same_episode_as_mcap_and_bag_imports_it_once(make_log, cfg_for, tmp_path):
    mcap = make_log("pick_place/dynamic/ep000001.mcap")
    make_log("pick_place/dynamic/ep000001.bag")
    other = make_log("pick_place/static/ep000002.bag", seed=2)
    report = import_logs(cfg_for(tmp_path / "logs", "dry_run=true"))
    assert [s["source"] for s in report.episode_summaries] == [str(mcap), str(other)]


def test_dry_run_validates_and_writes_nothing(make_log, cfg_for, tmp_path):
    path = make_log("pick_place/dynamic/ep000001.mcap")
    report = import_logs(cfg_for(path, "dry_run=true"))
    assert report.episodes == 1 and report.frames > 50
    assert not (tmp_path / "dataset").exists()


def test_two_workers_give_the_same_episodes_as_one(make_log, cfg_for):
    paths = [make_log(f"pick_place/dynamic/ep{s:06d}.mcap", seed=s, duration_s=1.0) for s in (1, 2, 3)]
    one = import_logs(cfg_for(paths, "dry_run=true"))
    two = import_logs(cfg_for(paths, "dry_run=true", "workers=2"))
    strip = lambda r: [{k: v for k, v in s.items()} for s in r.episode_summaries]  # noqa: E731
    assert strip(one) == strip(two) and [s["source"] for s in one.episode_summaries] == [str(p) for p in paths]


def test_condition_and_task_from_file_name_and_command_line(make_log, cfg_for):
    msgs = [m for m in sim_messages(seed=5, duration_s=1.0) if m.topic != "/episode/info"]
    path = write_log(make_log("unused.mcap").parent / "moving_target" / "static" / "x.mcap", msgs)
    with pytest.raises(Exception, match="no instruction"):
        decode_log(path, cfg_for(path))
    ep = decode_log(path, cfg_for(path, "instruction=reach the plate")).episodes[0]
    assert (ep.task, ep.condition, ep.instruction) == ("moving_target", "static", "reach the plate")
    ep = decode_log(path, cfg_for(path, "instruction=x", "condition=dynamic")).episodes[0]
    assert ep.condition == "dynamic"  # the command line wins over the file name


def test_example_real_rig_preset_with_raw_image_and_float_array_command(tmp_path):
    rgb = frame_image(0, (48, 40), 1)
    joints = [f"joint{i}" for i in range(1, 8)] + ["gripper_joint"]
    msgs = []
    for k in range(45):
        t = 10.0 + k / 30
        ns = int(t * 1e9)
        msgs.append(Msg("/camera/color/image_raw", "sensor_msgs/msg/Image", ns, {
            "stamp_s": t, "height": 48, "width": 40, "encoding": "rgb8", "is_bigendian": 0, "step": 120,
            "data": rgb.tobytes()}))
        ok, png = cv2.imencode(".png", rgb[..., ::-1])
        msgs.append(Msg("/wrist_camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", ns + 1,
                        {"stamp_s": t, "format": "png", "data": png.tobytes()}))
        msgs.append(Msg("/teleop/joint_command", "std_msgs/msg/Float64MultiArray", ns + 2,
                        {"data": [float(k)] * 8}))
        msgs.append(Msg("/joint_states", "sensor_msgs/msg/JointState", ns + 3,
                        {"stamp_s": t, "name": joints[::-1], "position": list(range(8))[::-1]}))
    path = write_log(tmp_path / "pick_cup" / "static" / "run1.mcap", sorted(msgs, key=lambda m: m.log_time_ns))
    cfg = load_config("import_logs", ImportConfig, [f"inputs=[{path}]", "topic_map=example_ros2_arm",
                                                    "instruction=pick up the cup", "use_videos=false"])
    ep = decode_log(path, cfg).episodes[0]
    assert (ep.task, ep.condition) == ("pick_cup", "static")
    assert ep.frames["observation.state"][0].tolist() == list(range(8))  # reordered by the preset's names
    expected = cv2.resize(rgb, (64, 64), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(ep.frames["observation.images.front"][0], expected)
    np.testing.assert_array_equal(ep.frames["observation.images.wrist"][0], expected)
    # the command has no header: its stamp is its log time (2 ns after the frame's k / 30 s)
    absolute_ns = ep.summary["stamp_origin_ns"] + np.round(ep.frames["stamp.action"][:, 0] * 1e9).astype(np.int64)
    assert set(absolute_ns.tolist()) <= {int((10.0 + k / 30) * 1e9) + 2 for k in range(45)}
