"""Synthetic teleop logs in the sim world's topic layout (data/README.md section 1), written with the
real libraries in every format the importer reads. For tests and benchmarks; the sim world's own
recorder (``eventvla sim record``) writes the real ones.

Usage:
    msgs = sim_messages(seed=1, duration_s=2.0)
    write_log(tmp / "ep000001.mcap", msgs, metadata={"episode": {...}})
    write_log(tmp / "ep000001.bag", msgs)              # ROS 1
    write_log(tmp / "ep000001_r2", msgs, fmt="rosbag2-sqlite3")
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("mcap", "bag", "rosbag2-sqlite3", "rosbag2-mcap")
JOINTS = ["x", "y", "z", "gripper"]


@dataclass(frozen=True)
class Msg:
    """One message to write: ``fields`` are the ROS fields as plain Python (header as ``stamp_s``)."""

    topic: str
    msgtype: str
    log_time_ns: int
    fields: dict[str, Any]


def frame_image(k: int, hw: tuple[int, int], cam: int) -> np.ndarray:
    """A smooth RGB test pattern that changes with the frame index (JPEG keeps it within a few levels)."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    r = (xx * 255 // max(w - 1, 1) + 7 * k) % 256
    g = (yy * 255 // max(h - 1, 1) + 50 * cam) % 256
    b = np.full_like(xx, (40 * k + 90 * cam) % 256)
    return np.stack([r, g, b], -1).astype(np.uint8)


def state_at(t: float, phase: float = 0.0) -> list[float]:
    return [0.1 * np.sin(t + phase), 0.05 * np.cos(2 * t + phase), 0.2 + 0.02 * t, 0.5 + 0.5 * np.sin(3 * t)]


def sim_messages(seed: int = 0, duration_s: float = 2.0, image_hw: tuple[int, int] = (32, 32),
                 task: str = "pick_place", condition: str = "dynamic", start_s: float = 0.0,
                 perturb_at_s: tuple[float, ...] = (1.0,), jitter_s: float = 0.003) -> list[Msg]:
    """One episode's messages: 2 jpeg cameras and the command at 30 Hz, joint states at 100 Hz,
    ``/episode/info`` first, perturbation events; header stamps = sim time + jitter < ``jitter_s``."""
    import cv2

    rng = np.random.default_rng(seed)
    info = {"instruction": f"do {task} {seed}", "task": task, "condition": condition, "seed": seed,
            "episode": seed}
    ns = lambda t: int(round(t * 1e9))  # noqa: E731
    msgs = [Msg("/episode/info", "std_msgs/msg/String", ns(start_s), {"data": json.dumps(info)})]
    for k in range(int(duration_s * 30)):
        t = start_s + k / 30
        for cam, name in enumerate(("front", "wrist")):
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame_image(k, image_hw, cam), cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, 95])
            msgs.append(Msg(f"/camera/{name}/compressed", "sensor_msgs/msg/CompressedImage", ns(t) + 1000 * cam,
                            {"stamp_s": t + rng.uniform(0, jitter_s), "format": "jpeg", "data": jpeg.tobytes()}))
        msgs.append(Msg("/teleop/command", "sensor_msgs/msg/JointState", ns(t) + 3000,
                        {"stamp_s": t + rng.uniform(0, jitter_s), "name": JOINTS,
                         "position": state_at(t + 0.1, 1.0)}))
    for k in range(int(duration_s * 100)):
        t = start_s + k / 100
        msgs.append(Msg("/joint_states", "sensor_msgs/msg/JointState", ns(t) + 2000,
                        {"stamp_s": t + rng.uniform(0, jitter_s), "name": JOINTS, "position": state_at(t)}))
    for i, tp in enumerate(perturb_at_s):
        if tp < duration_s:
            kind = ("obstacle_moved", "plate_moved")[i % 2]
            msgs.append(Msg("/sim/perturbation", "std_msgs/msg/String", ns(start_s + tp),
                            {"data": json.dumps({"kind": kind, "t": start_s + tp})}))
    return sorted(msgs, key=lambda m: m.log_time_ns)


def with_fields(msgs: list[Msg], topic: str, fn) -> list[Msg]:
    """A copy where ``fields = fn(index_on_topic, fields)`` for every message of ``topic``."""
    out, n = [], 0
    for m in msgs:
        if m.topic == topic:
            m = replace(m, fields=fn(n, dict(m.fields)))
            n += 1
        out.append(m)
    return out


def write_log(path: Path | str, msgs: list[Msg], fmt: str | None = None,
              metadata: dict[str, dict[str, str]] | None = None, chunk_bytes: int = 64 * 1024,
              compression: str | None = None) -> Path:
    """Writes ``msgs`` as ``fmt`` (default from the suffix: ``.mcap`` -> mcap, ``.bag`` -> ROS 1).

    ``chunk_bytes`` and ``compression`` apply to MCAP files (``zstd``, the default, ``lz4``, ``none``)
    and ROS 1 bags (``none``, the default, ``lz4``, ``bz2``).
    """
    path = Path(path)
    fmt = fmt or {".mcap": "mcap", ".bag": "bag"}[path.suffix]
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "mcap":
        _write_mcap(path, msgs, metadata or {}, chunk_bytes, compression or "zstd")
    elif fmt == "bag":
        _write_bag1(path, msgs, chunk_bytes, compression or "none")
    elif fmt in ("rosbag2-sqlite3", "rosbag2-mcap"):
        _write_rosbag2(path, msgs, fmt.split("-")[1])
    else:
        raise ValueError(f"format {fmt!r}, expected one of {FORMATS}")
    return path


def _stamp(stamp_s: float) -> tuple[int, int]:
    sec = int(np.floor(stamp_s))
    return sec, int(round((stamp_s - sec) * 1e9)) % 1_000_000_000


def _write_mcap(path: Path, msgs: list[Msg], metadata: dict, chunk_bytes: int, compression: str) -> None:
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_bytes, compression=CompressionType[compression.upper()])
        schemas = {}
        for m in msgs:
            if m.msgtype not in schemas:
                schemas[m.msgtype] = writer.register_msgdef(m.msgtype, ts.generate_msgdef(m.msgtype, ros_version=2)[0])
            writer.write_message(m.topic, schemas[m.msgtype], _as_dict(m), log_time=m.log_time_ns)
        for name, data in metadata.items():
            writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        writer.finish()


def _as_dict(m: Msg) -> dict:
    d = dict(m.fields)
    if "stamp_s" in d:
        sec, nsec = _stamp(d.pop("stamp_s"))
        d["header"] = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""}
    if m.msgtype == "sensor_msgs/msg/JointState":
        n = len(d["name"])
        d.setdefault("velocity", [0.0] * n)
        d.setdefault("effort", [0.0] * n)
    if m.msgtype == "std_msgs/msg/Float64MultiArray":
        d.setdefault("layout", {"dim": [], "data_offset": 0})
    return d


def _typed(ts, m: Msg):
    """A rosbags message object of the typestore ``ts`` from ``m``'s plain fields."""
    d = _as_dict(m)
    T = ts.types
    kw = {}
    if "header" in d:
        h = d.pop("header")
        header_kw = {"stamp": T["builtin_interfaces/msg/Time"](**h["stamp"]), "frame_id": ""}
        if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:
            header_kw["seq"] = 0
        kw["header"] = T["std_msgs/msg/Header"](**header_kw)
    for key, value in d.items():
        if key == "data" and isinstance(value, bytes | bytearray):
            value = np.frombuffer(value, np.uint8).copy()
        elif key in ("position", "velocity", "effort") or (key == "data" and isinstance(value, list)):
            value = np.asarray(value, np.float64)
        elif key == "layout":
            value = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        kw[key] = value
    return T[m.msgtype](**kw)


def _write_bag1(path: Path, msgs: list[Msg], chunk_bytes: int, compression: str) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    path.unlink(missing_ok=True)
    writer = Writer(path)
    if compression != "none":
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    writer.chunk_threshold = chunk_bytes
    with writer:
        conns = {}
        for m in msgs:
            if m.topic not in conns:
                conns[m.topic] = writer.add_connection(m.topic, m.msgtype, typestore=ts)
            writer.write(conns[m.topic], m.log_time_ns, ts.serialize_ros1(_typed(ts, m), m.msgtype))


def _write_rosbag2(path: Path, msgs: list[Msg], storage: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for m in msgs:
            if m.topic not in conns:
                conns[m.topic] = writer.add_connection(m.topic, m.msgtype, typestore=ts)
            writer.write(conns[m.topic], m.log_time_ns, ts.serialize_cdr(_typed(ts, m), m.msgtype))


#: A topic's offered QoS profiles as rosbag2 metadata versions 4 and 5 (Foxy, Galactic) wrote them in
#: metadata.yaml: one YAML string with the enums as numbers (rosbag2's own test resources hold these).
OLD_QOS = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n    nsec: 0\n"
           "  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n"
           "    nsec: 0\n  avoid_ros_namespace_conventions: false")


def as_rosbag2_version(folder: Path, version: int) -> Path:
    """Rewrites a rosbag2 folder written by rosbags (version 9) into the layout of metadata ``version`` 4
    (Foxy) or 5 (Galactic: per-file ``files`` added): metadata.yaml without ``custom_data``,
    ``ros_distro`` and type hashes, QoS profiles as :data:`OLD_QOS`; a sqlite3 file is rebuilt with the
    tables of that era (``topics`` without type hashes, ``messages``; no ``schema`` or
    ``message_definitions``) and no QoS profiles of its own, as the storage files rosbags then reads
    nothing from; an mcap file keeps its channels' own (empty) profiles."""
    import sqlite3

    import yaml

    if version not in (4, 5):
        raise ValueError(f"version {version}, expected 4 or 5")
    meta = folder / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
    old = {k: info[k] for k in ("storage_identifier", "relative_file_paths", "duration", "starting_time",
                                "message_count")}
    old["version"] = version
    old["topics_with_message_count"] = [
        {"topic_metadata": {"name": t["topic_metadata"]["name"], "type": t["topic_metadata"]["type"],
                            "serialization_format": "cdr", "offered_qos_profiles": OLD_QOS},
         "message_count": t["message_count"]} for t in info["topics_with_message_count"]]
    if version >= 5:
        old["files"] = info["files"]
    old.update(compression_format="", compression_mode="")
    meta.write_text(yaml.safe_dump({"rosbag2_bagfile_information": old}, sort_keys=False))
    if info["storage_identifier"] == "sqlite3":
        for name in info["relative_file_paths"]:
            db = folder / name
            rows = sqlite3.connect(db)
            topics = rows.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
            messages = rows.execute("SELECT id, topic_id, timestamp, data FROM messages").fetchall()
            rows.close()
            db.unlink()
            con = sqlite3.connect(db)
            con.executescript("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
                              "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);"
                              "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, "
                              "timestamp INTEGER NOT NULL, data BLOB NOT NULL);"
                              "CREATE INDEX timestamp_idx ON messages (timestamp ASC);")
            con.executemany("INSERT INTO topics VALUES (?, ?, ?, ?, '')", topics)
            con.executemany("INSERT INTO messages VALUES (?, ?, ?, ?)", messages)
            con.commit()
            con.close()
    return folder
