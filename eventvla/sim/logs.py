"""Writers of one episode's messages as real ROS logs: ROS 2 MCAP and ROS 1 bag.

An episode is first collected as plain :class:`Message` records (topic, log time, content), then
written by the real libraries: ``mcap_ros2.writer.Writer`` with schema text from rosbags'
typestore (``generate_msgdef``), and ``rosbags.rosbag1.Writer`` with ``serialize_ros1``. Topics and
types follow data/README.md section 1. Each file is written under a temporary name and renamed.

Usage:
    write_mcap(path, messages, metadata={"episode": {...}})
    write_bag(path, messages)
    is_complete(path)   # a finished file (MCAP footer magic present / bag index readable)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eventvla.io import atomic_path

#: Log times are the sim clock counted from this fixed epoch (2024-01-01T00:00:00Z).
EPOCH_NS = 1_704_067_200 * 10**9
MCAP_MAGIC = b"\x89MCAP0\r\n"

IMAGE = "sensor_msgs/msg/CompressedImage"
JOINTS = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
TOPICS = {
    "/camera/front/compressed": IMAGE,
    "/camera/wrist/compressed": IMAGE,
    "/joint_states": JOINTS,
    "/teleop/command": JOINTS,
    "/episode/info": STRING,
    "/sim/perturbation": STRING,
    "/sim/distractor": STRING,  # only in distractor episodes (RecordConfig.episodes.distractor_*)
    "/teleop/dart_offset": JOINTS,  # only in DART recordings (RecordConfig.dart)
    "/sim/scene_state": JOINTS,  # privileged: cube, plate and obstacle positions (training supervision)
}


@dataclass(frozen=True)
class Message:
    """One message: ``log_ns`` (log time), ``stamp_ns`` (header stamp) and the content by type.

    Images carry ``data`` (jpeg bytes) and ``frame_id``; joint states ``names``, ``position`` and
    ``velocity``; strings ``text``.
    """

    topic: str
    log_ns: int
    stamp_ns: int = 0
    frame_id: str = ""
    data: bytes = b""
    names: tuple[str, ...] = ()
    position: tuple[float, ...] = ()
    velocity: tuple[float, ...] = ()
    text: str = ""


def _split(ns: int) -> tuple[int, int]:
    return ns // 10**9, ns % 10**9


def _ros2_dict(msg: Message) -> dict:
    kind = TOPICS[msg.topic]
    if kind == STRING:
        return {"data": msg.text}
    sec, nsec = _split(msg.stamp_ns)
    header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": msg.frame_id}
    if kind == IMAGE:
        return {"header": header, "format": "jpeg", "data": msg.data}
    return {"header": header, "name": list(msg.names), "position": list(msg.position),
            "velocity": list(msg.velocity), "effort": []}


def write_mcap(path: Path | str, messages: list[Message], metadata: dict[str, dict[str, str]]) -> Path:
    """Writes a ROS 2 MCAP file (zstd chunks) with ``metadata`` records; atomic."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    store = get_typestore(Stores.ROS2_HUMBLE)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        schemas = {t: writer.register_msgdef(t, store.generate_msgdef(t, ros_version=2)[0])
                   for t in sorted(set(TOPICS.values()))}
        for name, record in metadata.items():
            writer.add_metadata(name, {k: str(v) for k, v in record.items()})
        seq: dict[str, int] = {}
        for msg in sorted(messages, key=lambda m: m.log_ns):
            seq[msg.topic] = seq.get(msg.topic, -1) + 1
            writer.write_message(msg.topic, schemas[TOPICS[msg.topic]], _ros2_dict(msg),
                                 log_time=msg.log_ns, publish_time=msg.log_ns, sequence=seq[msg.topic])
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return path


def write_bag(path: Path | str, messages: list[Message]) -> Path:
    """Writes a ROS 1 bag (uncompressed chunks: the images are jpeg already); atomic."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    with atomic_path(path) as tmp, Writer(tmp) as writer:
        present = {m.topic for m in messages}
        conns = {topic: writer.add_connection(topic, kind, typestore=store, callerid="/eventvla_sim")
                 for topic, kind in TOPICS.items() if topic in present}
        seq: dict[str, int] = {}
        for msg in sorted(messages, key=lambda m: m.log_ns):
            kind = TOPICS[msg.topic]
            seq[msg.topic] = seq.get(msg.topic, -1) + 1
            if kind == STRING:
                obj = types[STRING](data=msg.text)
            else:
                sec, nsec = _split(msg.stamp_ns)
                header = types["std_msgs/msg/Header"](
                    seq=seq[msg.topic], stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id=msg.frame_id)
                if kind == IMAGE:
                    obj = types[IMAGE](header=header, format="jpeg", data=np.frombuffer(msg.data, np.uint8))
                else:
                    obj = types[JOINTS](header=header, name=list(msg.names),
                                        position=np.asarray(msg.position, np.float64),
                                        velocity=np.asarray(msg.velocity, np.float64),
                                        effort=np.zeros(0, np.float64))
            writer.write(conns[msg.topic], msg.log_ns, store.serialize_ros1(obj, kind))
    return path


def is_complete(path: Path | str) -> bool:
    """Whether ``path`` is a finished log (a rerun skips it): MCAP ends with its magic, a bag opens."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return False
    if path.suffix == ".mcap":
        with open(path, "rb") as f:
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read() == MCAP_MAGIC
    from rosbags.rosbag1 import Reader

    try:
        with Reader(path):
            return True
    except Exception:  # rosbags raises its own ReaderError for unindexed or damaged bags
        return False


def read_metadata(path: Path | str) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file (name -> key/value strings)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
