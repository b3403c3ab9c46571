"""Features and hooks: the vision features of a policy's own forward (a hook on the projector, no second
pass), their layout, and the standalone encoder that computes the same features for the bundle. Part of
:mod:`eventvla.policy.adapter` (import it from there).

Usage:
    with projector_outputs(policy) as captured:
        ...                                        # one forward of the policy
    features = camera_features(captured, n_cams, batch_size)
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from lerobot.policies.pi05 import PI05Policy
from torch import nn

from eventvla.images import scripted_resize_with_pad


def projector(policy: PI05Policy) -> nn.Module:
    """pi05's multi-modal projector: its outputs are the vision features eventvla reads."""
    return policy.model.paligemma_with_expert.paligemma.model.multi_modal_projector


@contextlib.contextmanager
def projector_outputs(policy: PI05Policy, keep_grad: bool = False) -> Iterator[list[torch.Tensor]]:
    """The projector's outputs (float32) of every forward run inside the block, in call order: detached,
    or with ``keep_grad`` attached to the graph (a training-time auxiliary loss back-propagates
    through them into the vision encoder)."""
    captured: list[torch.Tensor] = []

    def keep(_module, _inputs, out: torch.Tensor) -> None:
        captured.append(out.float() if keep_grad else out.detach().float())

    hook = projector(policy).register_forward_hook(keep)
    try:
        yield captured
    finally:
        hook.remove()


@dataclass
class ChunkOutput:
    """One predicted chunk per batch row.

    Attributes:
        actions: (B, H, action_dim) robot units, absolute (post-processed).
        actions_model: (B, H, max_action_dim) the model's normalised space (RTC's leftover space).
        features: (B, n_cams, tokens, width) vision features of the batch's images, from the same forward.
    """

    actions: torch.Tensor
    actions_model: torch.Tensor
    features: torch.Tensor


def camera_features(captured: Sequence[torch.Tensor], n_cams: int, batch_size: int) -> torch.Tensor:
    """The projector outputs of one forward as (B, n_cams, tokens, width).

    lerobot 0.7 embeds all cameras in one vision call in eval mode (``PI05Pytorch._embed_images``:
    the cameras concatenated camera-major, ``(n_cams * B, tokens, width)``); in training mode, or
    with one camera, the projector runs once per camera with ``(B, tokens, width)``. Both give the
    same layout here.

    Raises:
        RuntimeError: the hook saw neither layout (lerobot changed its image prefix again).
    """
    if len(captured) == 1 and captured[0].shape[0] == n_cams * batch_size:
        one = captured[0]
        return one.reshape(n_cams, batch_size, *one.shape[1:]).transpose(0, 1)
    if len(captured) >= n_cams and all(c.shape[0] == batch_size for c in captured[:n_cams]):
        return torch.stack(list(captured[:n_cams]), dim=1)
    raise RuntimeError(f"vision hook saw {[tuple(c.shape) for c in captured]}; expected one "
                       f"({n_cams}*{batch_size}, tokens, width) call or {n_cams} calls of ({batch_size}, ...)")


class VisionEncoder(nn.Module):
    """Images (B, n_cams, 3, h, w) float [0, 1] -> (B, n_cams, tokens, width) vision features.

    ``h, w`` must be the policy's camera size (``input_size``, the dataset's), as in ``predict_chunk``.

    The same computation as the policy's image prefix up to the projector: resize with padding to the
    policy's resolution, map to [-1, 1], SigLIP, projector. Holds its own copy of the weights.
    """

    def __init__(self, vision_tower: nn.Module, projector: nn.Module, resolution: tuple[int, int],
                 input_size: tuple[int, int]):
        super().__init__()
        self.vision_tower = copy.deepcopy(vision_tower).float().eval().requires_grad_(False)
        self.projector = copy.deepcopy(projector).float().eval().requires_grad_(False)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.input_size = (int(input_size[0]), int(input_size[1]))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, n, c, h, w = images.shape
        x = images.reshape(b * n, c, h, w).float()
        if self.input_size != self.resolution:  # PI05Policy._preprocess_images resizes exactly then
            # scripted, so that a trace of this module keeps the size arithmetic in double precision
            # (traced, 64 / (64 / 56) rounds down to 55 and changes the features)
            x = scripted_resize_with_pad()(x, self.resolution[0], self.resolution[1])
        x = x * 2.0 - 1.0
        feats = self.projector(self.vision_tower(x).last_hidden_state)
        return feats.reshape(b, n, feats.shape[1], feats.shape[2])
