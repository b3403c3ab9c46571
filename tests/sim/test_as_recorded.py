"""The closed-loop camera model: the policy sees images as the recorder writes and the importer reads them."""

import numpy as np
from mcap_ros2.reader import read_ros2_messages

from eventvla.ingest.messages import decode_image
from eventvla.sim.closed_loop import AsRecorded
from eventvla.sim.logs import Message, write_mcap
from eventvla.sim.record import jpeg_bytes
from eventvla.sim.world import World, WorldConfig


def test_images_go_through_the_recorder_jpeg_and_the_importer_resize(tmp_path):
    with World(WorldConfig(task="pick_place", condition="static", image_size=128, seed=3)) as world:
        env = AsRecorded(world, image_size=64)
        raw = world.reset()
        seen = env._convert(raw)
        assert {k: v.shape for k, v in seen.images.items()} == {"front": (64, 64, 3), "wrist": (64, 64, 3)}
        assert env.step(np.asarray(raw.state)).images["front"].shape == (64, 64, 3)
        assert env.done is False
    # The same rendered frame written into a real MCAP and read back the importer's way: the same pixels.
    msg = Message("/camera/front/compressed", 0, 0, frame_id="front_camera", data=jpeg_bytes(raw.images["front"]))
    write_mcap(tmp_path / "one.mcap", [msg], {})
    decoded = next(iter(read_ros2_messages(str(tmp_path / "one.mcap")))).ros_msg
    pixels, original = decode_image(decoded, "sensor_msgs/msg/CompressedImage", (64, 64))
    assert original == (128, 128)
    np.testing.assert_array_equal(pixels, seen.images["front"])
    # Rendering at 64 px directly gives other pixels (aliasing, no JPEG): what the replay used to show.
    with World(WorldConfig(task="pick_place", condition="static", image_size=64, seed=3)) as direct:
        assert np.abs(direct.reset().images["front"].astype(int) - seen.images["front"]).mean() > 1.0
