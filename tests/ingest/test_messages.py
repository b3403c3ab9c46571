"""Message conversions on real rosbags message objects."""

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from eventvla.ingest import messages as M

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def header(t=1.5):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int((t % 1) * 1e9)),
                                    frame_id="")


def raw_image(img, encoding):
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else 3
    return T["sensor_msgs/msg/Image"](header=header(), height=h, width=w, encoding=encoding, is_bigendian=0,
                                      step=w * ch, data=np.ascontiguousarray(img).reshape(-1).copy())


RGB = np.random.default_rng(0).integers(0, 255, (8, 6, 3), dtype=np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_raw_images_decode_to_rgb(encoding):
    src = {"rgb8": RGB, "bgr8": RGB[..., ::-1], "mono8": RGB[..., 0]}[encoding]
    out, hw = M.decode_image(raw_image(src, encoding), "sensor_msgs/msg/Image", (8, 6))
    expected = np.repeat(RGB[..., :1], 3, axis=2) if encoding == "mono8" else RGB
    assert hw == (8, 6) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, expected)


def test_png_compressed_image_is_lossless_and_resized():
    ok, png = cv2.imencode(".png", RGB[..., ::-1])
    msg = T["sensor_msgs/msg/CompressedImage"](header=header(), format="png", data=png.reshape(-1))
    out, hw = M.decode_image(msg, "sensor_msgs/msg/CompressedImage", (8, 6))
    np.testing.assert_array_equal(out, RGB)
    small, _ = M.decode_image(msg, "sensor_msgs/msg/CompressedImage", (4, 3))
    assert small.shape == (4, 3, 3) and hw == (8, 6)


def test_unsupported_encoding_is_named():
    with pytest.raises(ValueError, match="16UC1"):
        M.decode_image(raw_image(RGB[..., 0], "16UC1"), "sensor_msgs/msg/Image", (8, 6))


def test_joint_state_selects_named_joints_in_order_and_names_missing_ones():
    js = T["sensor_msgs/msg/JointState"](header=header(), name=["a", "b", "c"], position=np.array([1.0, 2.0, 3.0]),
                                         velocity=np.array([4.0, 5.0, 6.0]), effort=np.zeros(3))
    assert M.vector(js, "sensor_msgs/msg/JointState", "position", ["c", "a"]).tolist() == [3.0, 1.0]
    assert M.vector(js, "sensor_msgs/msg/JointState", "velocity", ["b"]).tolist() == [5.0]
    with pytest.raises(ValueError, match="lacks joint"):
        M.vector(js, "sensor_msgs/msg/JointState", "position", ["zz"])
    assert M.header_stamp_s(js) == 1.5


def test_pose_and_float_array():
    pose = T["geometry_msgs/msg/PoseStamped"](header=header(), pose=T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
    names = M.vector_names(pose, "geometry_msgs/msg/PoseStamped", "pose", [])
    assert names[-1] == "qw"
    assert M.vector(pose, "geometry_msgs/msg/PoseStamped", "pose", names).tolist() == [1, 2, 3, 0, 0, 0, 1]
    arr = T["std_msgs/msg/Float64MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                              data=np.array([0.5, 0.25]))
    assert M.vector_names(arr, "std_msgs/msg/Float64MultiArray", "data", []) == ["d0", "d1"]
    assert M.vector(arr, "std_msgs/msg/Float64MultiArray", "data", ["a", "b"]).tolist() == [0.5, 0.25]
    assert M.header_stamp_s(arr) == 0.0  # no header: the caller falls back to log time
