"""Camera images as the policy and the estimator take them: channels-first float in [0, 1], and
lerobot's resize-with-pad in a form TorchScript compiles (plain torch; no lerobot import).

Usage:
    x = to_chw_float(frame["observation.images.front"])          # (3, h, w) float32 in [0, 1]
    y = resize_with_pad(x[None], 56, 56)                           # (1, 3, 56, 56), zero-padded
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from torch import nn


def to_chw_float(image: Any) -> torch.Tensor:
    """One image (HWC or CHW; uint8 0..255 or float 0..1; numpy or torch) as CHW float32 in [0, 1]."""
    t = image if isinstance(image, torch.Tensor) else torch.as_tensor(np.asarray(image))
    if t.ndim == 3 and t.shape[-1] == 3 and t.shape[0] != 3:
        t = t.permute(2, 0, 1)
    return t.float() / 255.0 if t.dtype == torch.uint8 else t.float()


def resize_with_pad(images: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """lerobot's ``resize_with_pad_torch`` (openpi's) for float (N, C, h, w) images, channels first.

    Keeps the aspect ratio (bilinear, clamped to [0, 1]) and pads with zeros, centred, to
    (height, width). Scriptable: the sizes are computed in double precision like lerobot's eager code
    (traced shape arithmetic becomes float32 tensor maths: 64 / (64 / 56) = 55.99 -> 55), so the
    policy adapter and the bundle's scripted estimator resize identically (tests/test_images.py pins
    it to lerobot's function).
    """
    cur_height, cur_width = images.shape[2], images.shape[3]
    ratio = max(cur_width / width, cur_height / height)
    resized_height = int(cur_height / ratio)
    resized_width = int(cur_width / ratio)
    resized = nn.functional.interpolate(images, size=[resized_height, resized_width], mode="bilinear",
                                        align_corners=False).clamp(0.0, 1.0)
    pad_h0 = (height - resized_height) // 2
    pad_w0 = (width - resized_width) // 2
    return nn.functional.pad(resized, [pad_w0, width - resized_width - pad_w0,
                                       pad_h0, height - resized_height - pad_h0], mode="constant", value=0.0)


@functools.cache
def scripted_resize_with_pad() -> torch.jit.ScriptFunction:
    """:func:`resize_with_pad` compiled (once): callable eagerly and from inside a trace, where its size
    arithmetic stays in double precision."""
    return torch.jit.script(resize_with_pad)
