"""Frames rendered on demand (eventvla.sim.frames): the same pixels as eager rendering, rendered only
when read, and refused once the world has stepped past their tick."""

import numpy as np
import pytest

from eventvla.sim.frames import LazyFrames, StaleFrameError, mapped
from eventvla.sim.world import World, WorldConfig


def test_lazy_frames_equal_eager_ones_and_refuse_stale_reads():
    cfg = WorldConfig(task="pick_place", condition="dynamic", seed=4, image_size=64)
    with World(cfg) as eager, World(cfg, lazy_images=True) as lazy:
        a, b = eager.reset(), lazy.reset()
        action = np.asarray(a.setpoint) + np.array([0.01, 0.0, 0.01, 0.0])
        for _ in range(3):
            a, b = eager.step(action), lazy.step(action)
        assert isinstance(b.images, LazyFrames) and b.images.produced == []  # nothing rendered yet
        assert sorted(b.images) == sorted(a.images) == ["front", "wrist"]
        np.testing.assert_array_equal(b.images["front"], a.images["front"])
        assert b.images.produced == ["front"]
        np.testing.assert_array_equal(eager.cube_pos(), lazy.cube_pos())  # rendering never touches physics
        kept = b
        lazy.step(action)
        assert np.array_equal(kept.images["front"], a.images["front"])  # cached: still readable
        with pytest.raises(StaleFrameError, match="wrist"):
            kept.images["wrist"]  # never read in its tick: the scene has moved on


def test_mapped_is_lazy_for_lazy_frames_and_eager_for_dicts():
    calls = []
    frames = LazyFrames({"front": lambda: np.ones((2, 2, 3), np.uint8)}, alive=lambda: True)
    out = mapped(frames, lambda img: calls.append(1) or img * 2)
    assert calls == [] and out["front"][0, 0, 0] == 2 and calls == [1]
    out["front"]
    assert calls == [1]  # converted once
    assert mapped({"front": np.ones(1)}, lambda img: img + 1)["front"][0] == 2
