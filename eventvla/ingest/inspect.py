"""``eventvla inspect-log PATH``: what a log holds, and a draft topic map built from it.

For every topic: message type, count, rate and stamp jitter (header stamps, log time where zero),
gaps (intervals over twice the median), joint names, image encodings and sizes, the keys of JSON
strings. The draft map names the cameras, the state and the action topics it can identify, with
``max_age_s`` from the measured intervals; every guess is marked ``# CHECK`` for the user.

Usage:
    info = inspect_log(Path("run1.mcap"))
    print(format_inspection(info))
    Path("rig.yaml").write_text(draft_topic_map(info))
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.ingest import messages as M
from eventvla.ingest.readers import RawMessage, read_log

#: Topic-name tokens that say nothing about which camera it is.
_CAMERA_WORDS = {"", "camera", "cameras", "cam", "compressed", "image", "image_raw", "image_color", "image_rect",
                 "image_rect_color", "color", "rgb", "raw"}
#: (regex, score) of topic names: the highest-scoring vector topic becomes the action / the state.
_ACTION_HINTS = ((r"command|cmd|action", 2), (r"teleop|target|goal|leader", 1))
_STATE_HINTS = ((r"joint_states?$", 2), (r"state|feedback|measured|follower|pose", 1))
_EPISODE_KEYS = ("task", "instruction", "condition")


@dataclass
class TopicInfo:
    """What one topic holds (stamps: header stamps, log time where a stamp is zero)."""

    topic: str
    msgtype: str
    count: int
    rate_hz: float = 0.0
    jitter_ms: float = 0.0  # std of the stamp intervals
    median_interval_ms: float = 0.0
    p99_interval_ms: float = 0.0  # over the intervals that are not gaps
    gaps: int = 0  # intervals over twice the median
    longest_gap_s: float = 0.0
    zero_stamps: int = 0
    names: list[str] = field(default_factory=list)  # JointState joint names
    image: str = ""  # "jpeg 64x64", "rgb8 640x480"
    json_keys: list[str] = field(default_factory=list)  # keys of the first String's JSON


@dataclass
class LogInspection:
    path: str
    duration_s: float
    topics: list[TopicInfo]
    metadata: dict[str, dict[str, str]]
    loss: dict[str, Any] | None = None

    def of_types(self, types: tuple[str, ...]) -> list[TopicInfo]:
        return [t for t in self.topics if t.msgtype in types and t.count]


def inspect_log(path: Path | str) -> LogInspection:
    """Reads every topic of one log (MCAP, ROS 1 bag or rosbag2 folder).

    Raises:
        LogError: the log cannot be read (the message names the file).
    """
    log = read_log(Path(path), None)
    by_topic: dict[str, list[RawMessage]] = {t: [] for t in log.topic_types}
    for m in log.messages:
        by_topic.setdefault(m.topic, []).append(m)
    topics = [_topic_info(topic, log.topic_types.get(topic, ""), msgs) for topic, msgs in sorted(by_topic.items())]
    times = [m.log_time_ns for m in log.messages]
    duration = (max(times) - min(times)) * 1e-9 if times else 0.0
    return LogInspection(str(path), round(duration, 3), topics, log.metadata, log.loss)


def _topic_info(topic: str, msgtype: str, msgs: list[RawMessage]) -> TopicInfo:
    info = TopicInfo(topic, msgs[0].msgtype if msgs else msgtype, len(msgs))
    if not msgs:
        return info
    header = np.array([M.header_stamp_ns(m.msg) for m in msgs], np.int64)
    if getattr(msgs[0].msg, "header", None) is not None:  # messages without a header always use log time
        info.zero_stamps = int((header == 0).sum())
    stamps = np.sort(np.where(header == 0, [m.log_time_ns for m in msgs], header)) * 1e-9
    if len(stamps) > 1:
        dt = np.diff(stamps)
        median = float(np.median(dt))
        gap = dt > 2 * median
        regular = dt[~gap] if (~gap).any() else dt
        info.rate_hz = round((len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-9), 3)
        info.jitter_ms = round(float(regular.std()) * 1e3, 3)
        info.median_interval_ms = round(median * 1e3, 3)
        info.p99_interval_ms = round(float(np.percentile(regular, 99)) * 1e3, 3)
        info.gaps, info.longest_gap_s = int(gap.sum()), round(float(dt[gap].max()) if gap.any() else 0.0, 3)
    first = msgs[0]
    if first.msgtype == "sensor_msgs/msg/JointState":
        info.names = [str(n) for n in first.msg.name]
    elif first.msgtype == "std_msgs/msg/Float64MultiArray":
        info.names = [f"d{i}" for i in range(len(first.msg.data))]
    elif first.msgtype in M.IMAGE_TYPES:
        info.image = _image_kind(first)
    elif first.msgtype in M.STRING_TYPES:
        try:
            info.json_keys = sorted(M.json_string(first.msg, first.msgtype))
        except ValueError:
            info.json_keys = []
    return info


def _image_kind(m: RawMessage) -> str:
    try:
        _, (h, w) = M.decode_image(m.msg, m.msgtype, (8, 8))
    except ValueError as err:
        return f"undecodable ({err})"
    kind = M.image_signature(m.msg, m.msgtype)[1]
    return f"{kind} {w}x{h}"


def format_inspection(info: LogInspection) -> str:
    """A table of the topics, then metadata records and loss, as printed by ``eventvla inspect-log``."""
    lines = [f"{info.path}: {len(info.topics)} topic(s), {info.duration_s:.3f} s of log time"]
    width = max([len(t.topic) for t in info.topics] + [5])
    lines.append(f"{'topic':<{width}}  {'type':<34} {'count':>6} {'rate_hz':>8} {'jitter_ms':>9} {'gaps':>5}  details")
    for t in info.topics:
        details = []
        if t.names:
            details.append("names " + " ".join(t.names))
        if t.image:
            details.append(t.image)
        if t.json_keys:
            details.append("JSON keys " + ",".join(t.json_keys))
        if t.gaps:
            details.append(f"longest gap {t.longest_gap_s:.3f} s")
        if t.zero_stamps:
            details.append(f"{t.zero_stamps} zero stamps (log time used)")
        lines.append(f"{t.topic:<{width}}  {t.msgtype:<34} {t.count:>6} {t.rate_hz:>8.2f} {t.jitter_ms:>9.3f} "
                     f"{t.gaps:>5}  {'; '.join(details)}")
    for name, record in info.metadata.items():
        lines.append(f"metadata {name}: {json.dumps(record, sort_keys=True)[:200]}")
    if info.loss:
        lines.append(f"damaged: {json.dumps(info.loss)[:300]}")
    return "\n".join(lines)


def _score(topic: str, hints) -> int:
    return sum(score for pattern, score in hints if re.search(pattern, topic))


def _camera_names(topics: list[str]) -> list[str]:
    names = []
    for topic in topics:
        words = [w for w in topic.split("/") if w not in _CAMERA_WORDS]
        name = re.sub(r"(_camera|_cam)$", "", words[0] if words else "camera") or "camera"
        name = re.sub(r"\W", "_", name)
        names.append(name if name not in names else f"{name}{len(names)}")
    return names


def _max_age_s(t: TopicInfo) -> float:
    """1.5 times the longest regular interval (p99), rounded up to the ms: a stream recorded at its
    rate with this much jitter never goes missing outside real gaps."""
    return float(np.ceil(1.5 * max(t.p99_interval_ms, t.median_interval_ms, 1.0))) / 1e3


def draft_topic_map(info: LogInspection, name: str = "draft") -> str:
    """A topic map (YAML text) for logs like this one; guesses are marked ``# CHECK``."""
    cams = info.of_types(M.IMAGE_TYPES)
    vectors = info.of_types(M.VECTOR_TYPES)
    strings = info.of_types(M.STRING_TYPES)
    action = max(vectors, key=lambda t: (_score(t.topic, _ACTION_HINTS), t.count), default=None)
    if action is not None and _score(action.topic, _ACTION_HINTS) == 0:
        action = None
    rest = [t for t in vectors if t is not action]
    state = max(rest, key=lambda t: (_score(t.topic, _STATE_HINTS), t.rate_hz), default=None)
    episode_info = next((t for t in strings if set(t.json_keys) & set(_EPISODE_KEYS)), None)
    events = [t for t in strings if t is not episode_info]
    metadata = next((k for k, v in info.metadata.items() if set(v) & set(_EPISODE_KEYS)), "")
    fps = int(round(cams[0].rate_hz)) if cams else int(round(state.rate_hz)) if state else 30

    def vector(t: TopicInfo | None, role: str) -> list[str]:
        if t is None:
            return [f"{role}:  # CHECK: no {role} topic identified; give one of {[v.topic for v in vectors]}",
                    "  topic: ''"]
        fld = {"sensor_msgs/msg/JointState": "position", "geometry_msgs/msg/PoseStamped": "pose",
               "std_msgs/msg/Float64MultiArray": "data"}[t.msgtype]
        names = t.names if t.msgtype == "sensor_msgs/msg/JointState" else []
        return [f"{role}:  # {t.msgtype}, {t.rate_hz:.1f} Hz. CHECK: the topic, and the joints taken, in this order",
                f"  topic: {t.topic}", f"  field: {fld}", f"  names: {json.dumps(names)}",
                f"  max_age_s: {_max_age_s(t)}"]

    lines = [f"# Draft topic map from {info.path} (eventvla inspect-log --draft-topic-map).",
             "# Check every line marked CHECK, then: eventvla import-logs LOGS --output DIR topic_map=THIS_FILE.yaml",
             f"name: {name}", "robot_type: unknown  # CHECK", f"fps: {fps}  # the frame grid (Hz): the first camera's rate",
             "image_size: [64, 64]  # [height, width] every camera is resized to (originals: "
             + (", ".join(f"{n} {c.image}" for n, c in zip(_camera_names([c.topic for c in cams]), cams, strict=True))
                or "no cameras") + ")",
             "cameras:" + ("  # CHECK: which cameras, in which order (the first is the state's reference)" if cams
                           else " {}  # CHECK: no image topic found")]
    for cam_name, c in zip(_camera_names([c.topic for c in cams]), cams, strict=True):
        lines.append(f"  {cam_name}: {{topic: {c.topic}, max_age_s: {_max_age_s(c)}}}  # {c.image}, {c.rate_hz:.1f} Hz")
    lines += vector(state, "state") + vector(action, "action")
    lines.append("events:" + ("" if events else " {}"))
    for e in events:
        kind = "kind" if "kind" in e.json_keys else (e.json_keys[0] if e.json_keys else "kind")
        ename = re.sub(r"\W", "_", e.topic.strip("/").split("/")[-1]) or "event"
        lines.append(f"  {ename}: {{topic: {e.topic}, kind_field: {kind}}}  # CHECK: an event stream? "
                     f"({e.count} message(s))")
    marker = episode_info.topic if episode_info and episode_info.count > 1 else ""
    pattern = r"(?P<task>[A-Za-z0-9_]+)/(?P<condition>static|dynamic)/[^/]+$"
    lines += ["episode:",
              f"  marker_topic: '{marker}'  # each message starts an episode ('' = one episode per log)",
              f"  info_topic: '{episode_info.topic if episode_info else ''}'  # String JSON with task, instruction, condition",
              f"  metadata_name: '{metadata}'",
              f"  filename_pattern: '{pattern if re.search(pattern, info.path) else ''}'",
              "  defaults: {}  # CHECK: e.g. {condition: static} when no source gives it"]
    mapped = {id(t) for t in [*cams, *events, state, action, episode_info] if t is not None}
    unused = [t.topic for t in info.topics if id(t) not in mapped]
    if unused:
        lines.append(f"# not mapped: {', '.join(unused)}")
    return "\n".join(lines) + "\n"
