"""eventvla.images: the one resize-with-pad (pinned to lerobot's) and the one image-to-tensor conversion."""

import numpy as np
import pytest
import torch

from eventvla.images import resize_with_pad, scripted_resize_with_pad, to_chw_float


@pytest.mark.parametrize("shape", [(64, 64), (128, 96), (56, 56), (30, 70)])
def test_resize_with_pad_equals_lerobots_eager_and_scripted(shape):
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    x = torch.rand(3, 3, *shape)
    ref = resize_with_pad_torch(x.permute(0, 2, 3, 1), 56, 56).permute(0, 3, 1, 2)
    for fn in (resize_with_pad, scripted_resize_with_pad()):
        got = fn(x, 56, 56)
        assert got.shape == ref.shape and torch.equal(got, ref)


def test_the_scripted_resize_keeps_its_size_inside_a_trace():
    # traced shape arithmetic would compute 64 / (64 / 56) = 55.99 -> 55 rows
    traced = torch.jit.trace(lambda x: scripted_resize_with_pad()(x, 56, 56), torch.rand(1, 3, 64, 64))
    assert traced(torch.rand(2, 3, 64, 64)).shape == (2, 3, 56, 56)


def test_to_chw_float_takes_hwc_uint8_and_chw_float():
    hwc = np.full((4, 5, 3), 255, np.uint8)
    got = to_chw_float(hwc)
    assert got.shape == (3, 4, 5) and got.dtype == torch.float32 and float(got.max()) == 1.0
    chw = torch.rand(3, 4, 5)
    assert torch.equal(to_chw_float(chw), chw)
