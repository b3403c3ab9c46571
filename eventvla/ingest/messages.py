"""Decoded ROS messages -> numpy: stamps, images, float vectors, JSON strings.

Each converter checks the message type and raises ``ValueError`` naming what it expected; the
caller (decode.py) adds the file and topic.

Usage:
    t = stamp_s(msg, log_time_ns)            # header stamp, or log time when the stamp is zero
    img = decode_image(msg, msgtype, (64, 64))
    vec = vector(msg, msgtype, spec, joint_index)
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
VECTOR_TYPES = ("sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped", "std_msgs/msg/Float64MultiArray")
STRING_TYPES = ("std_msgs/msg/String",)
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")
JOINT_FIELDS = ("position", "velocity", "effort")
POSE_NAMES = {"position": ["x", "y", "z"], "pose": ["x", "y", "z", "qx", "qy", "qz", "qw"]}


def header_stamp_s(msg: Any) -> float:
    """The header stamp in seconds, 0.0 when the message has no header or the stamp is zero."""
    header = getattr(msg, "header", None)
    if header is None:
        return 0.0
    stamp = header.stamp
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def header_stamp_ns(msg: Any) -> int:
    """The header stamp in integer nanoseconds (exact), 0 when the message has no header or the stamp is zero."""
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_signature(msg: Any, msgtype: str) -> tuple:
    """What must not change within one stream: (type, encoding/format[, height, width])."""
    if msgtype == "sensor_msgs/msg/Image":
        return (msgtype, str(msg.encoding), int(msg.height), int(msg.width))
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return (msgtype, _compressed_kind(str(msg.format)))
    raise ValueError(f"unsupported message type {msgtype} for a camera (expected one of {IMAGE_TYPES})")


def _compressed_kind(fmt: str) -> str:
    low = fmt.lower()
    if "jpeg" in low or "jpg" in low:
        return "jpeg"
    if "png" in low:
        return "png"
    raise ValueError(f"unsupported CompressedImage format {fmt!r} (expected jpeg or png)")


def decode_image(msg: Any, msgtype: str, size_hw: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """An image message as RGB uint8 ``(H, W, 3)`` resized to ``size_hw``, and its original (H, W).

    Raises:
        ValueError: unsupported type or encoding, or a payload that does not decode.
    """
    import cv2

    if msgtype == "sensor_msgs/msg/CompressedImage":
        _compressed_kind(str(msg.format))
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"CompressedImage ({msg.format}) payload does not decode")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    elif msgtype == "sensor_msgs/msg/Image":
        enc, h, w, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
        if enc not in RAW_ENCODINGS:
            raise ValueError(f"unsupported Image encoding {enc!r} (expected one of {RAW_ENCODINGS})")
        channels = 1 if enc == "mono8" else 3
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        if step < w * channels or buf.size < h * step:
            raise ValueError(f"Image {w}x{h} {enc}: data has {buf.size} bytes, expected {h} rows of step {step}")
        img = buf[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
        rgb = (np.repeat(img, 3, axis=2) if channels == 1 else img[..., ::-1] if enc == "bgr8" else img)
    else:
        raise ValueError(f"unsupported message type {msgtype} for a camera (expected one of {IMAGE_TYPES})")
    h, w = size_hw
    original = (int(rgb.shape[0]), int(rgb.shape[1]))
    if original != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb, dtype=np.uint8), original


def vector_names(msg: Any, msgtype: str, field: str, names: list[str]) -> list[str]:
    """The feature names a vector stream produces (validated against its first message)."""
    if msgtype == "sensor_msgs/msg/JointState":
        if field not in JOINT_FIELDS:
            raise ValueError(f"field {field!r} of a JointState, expected one of {JOINT_FIELDS}")
        return list(names) if names else [str(n) for n in msg.name]
    if msgtype == "geometry_msgs/msg/PoseStamped":
        if field not in POSE_NAMES:
            raise ValueError(f"field {field!r} of a PoseStamped, expected one of {tuple(POSE_NAMES)}")
        return POSE_NAMES[field]
    if msgtype == "std_msgs/msg/Float64MultiArray":
        n = len(msg.data)
        if names and len(names) != n:
            raise ValueError(f"Float64MultiArray has {n} elements but the topic map names {len(names)}")
        return list(names) if names else [f"d{i}" for i in range(n)]
    raise ValueError(f"unsupported message type {msgtype} for a vector stream (expected one of {VECTOR_TYPES})")


def vector(msg: Any, msgtype: str, field: str, names: list[str]) -> np.ndarray:
    """One vector sample as float64 in the order of ``names``.

    Raises:
        ValueError: a selected joint is missing, or the field is shorter than the names.
    """
    if msgtype == "sensor_msgs/msg/JointState":
        values = np.asarray(getattr(msg, field), dtype=np.float64)
        msg_names = [str(n) for n in msg.name]
        if len(values) != len(msg_names):
            raise ValueError(f"JointState has {len(msg_names)} names but {len(values)} {field} values")
        index = {n: i for i, n in enumerate(msg_names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"JointState lacks joint(s) {missing} (has {msg_names})")
        return values[[index[n] for n in names]]
    if msgtype == "geometry_msgs/msg/PoseStamped":
        p, q = msg.pose.position, msg.pose.orientation
        full = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        return np.asarray(full[: len(names)], dtype=np.float64)
    if msgtype == "std_msgs/msg/Float64MultiArray":
        values = np.asarray(msg.data, dtype=np.float64)
        if len(values) != len(names):
            raise ValueError(f"Float64MultiArray has {len(values)} elements, expected {len(names)}")
        return values
    raise ValueError(f"unsupported message type {msgtype} for a vector stream (expected one of {VECTOR_TYPES})")


def json_string(msg: Any, msgtype: str) -> dict:
    """A ``std_msgs/String`` holding a JSON object, as a dict."""
    if msgtype not in STRING_TYPES:
        raise ValueError(f"unsupported message type {msgtype} (expected std_msgs/msg/String holding JSON)")
    try:
        value = json.loads(msg.data)
    except ValueError as err:
        raise ValueError(f"String does not hold JSON: {str(msg.data)[:80]!r}") from err
    if not isinstance(value, dict):
        raise ValueError(f"String holds JSON {type(value).__name__}, expected an object")
    return value
