"""Image augmentation for behaviour cloning: random shifts (pad and crop), applied in training only.

A random shift of a few pixels (DrQ's, and the random crop of image-based behaviour cloning) keeps a
small policy from memorising where things sit in the frame: the same scene shifted by a few pixels
must give the same action. Each image of a batch gets its own shift, the same one for every camera of
a sample being independent draws (the cameras are separate sensors). Inference never augments.

Usage:
    aug = ImageAugment(AugmentSettings(shift_px=4), seed=0)
    batch = aug(batch, cameras)            # camera tensors (B, 3, H, W) float, shifted copies
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class AugmentSettings:
    """Training-time image augmentation.

    Attributes:
        shift_px: Random shift of up to this many pixels in each direction (replicate-pad, then crop
            back to the size); 0 = off.
    """

    shift_px: int = 0


class ImageAugment:
    """Random shifts of the camera images of a collated batch (seeded; training only)."""

    def __init__(self, settings: AugmentSettings, seed: int = 0):
        import torch

        if settings.shift_px < 0:
            raise ValueError(f"config key 'augment.shift_px': {settings.shift_px}, expected >= 0")
        self.settings = settings
        self.generator = torch.Generator().manual_seed(int(seed) + 7_919)

    @property
    def enabled(self) -> bool:
        return self.settings.shift_px > 0

    def __call__(self, batch: dict[str, Any], cameras: tuple[str, ...]) -> dict[str, Any]:
        if not self.enabled:
            return batch
        out = dict(batch)
        for cam in cameras:
            out[cam] = random_shift(batch[cam], self.settings.shift_px, self.generator)
        return out


def random_shift(images: Any, pad: int, generator: Any) -> Any:
    """Shifts each image of (B, C, H, W) by an integer offset in [-pad, pad] per axis (edges replicated)."""
    import torch
    from torch.nn import functional as F  # noqa: N812

    b, _, h, w = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator)
    return torch.stack([padded[i, :, int(dy):int(dy) + h, int(dx):int(dx) + w]
                        for i, (dy, dx) in enumerate(offsets.tolist())]).to(images.dtype)
