"""The training-free event score: how far the current frame's policy vision features are from the
anchor's (``event_featdist``, the row the learned decoder is compared against).

The score of a pair is the root-mean-square difference of the two frames' features over the chosen
cameras' tokens and channels,

    s(a, t) = sqrt( sum_c w_c mean((z_t[c] - z_a[c])^2) / sum_c w_c ),    w_c in {0, 1},

i.e. the L2 distance of the selected features divided by the square root of their size (the same
ranking as the plain L2 norm, so the same AUROC; the P90 threshold is in these units). It needs no
training: only a choice of cameras (the wrist camera moves with the robot and drowns a monitor that
uses it) and a threshold, both made by ``eventvla calibrate`` (:func:`calibrate_featdist`) on the
demonstrations: cameras by AUROC on the decoder's *training* episodes, the threshold as the P90 of
static held-out scores, and the held-out AUROC reported on the decoder's validation episodes, so
that the two estimators are compared on the same pairs. Trial seeds are never used.

The bundle carries it as a method of its one estimator module
(``estimator.feature_distance(anchor_features, current_images, camera_weights)``, :mod:`eventvla.export`),
so the vision encoder is stored once.

Usage:
    fd = FeatureDistance(n_cams=2, cameras=[0])         # front camera only
    scores = fd(z_anchor, z_now)                        # (B,)
    ms = pair_camera_ms(store, pairs)                   # (N, n_cams) mean squares, for many pairs at once
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import torch
from torch import nn

from eventvla.events.metrics import auroc


class FeatureDistance(nn.Module):
    """``forward(z_anchor, z_now, camera_weights=None) -> (B,)``: the RMS feature difference over the
    cameras whose weight is 1 (default: the ``cameras`` given at construction, else all).

    Args:
        n_cams: Cameras of the features (B, n_cams, tokens, width).
        cameras: Indices of the cameras to use by default (None: all).
    """

    def __init__(self, n_cams: int, cameras: list[int] | None = None):
        super().__init__()
        self.register_buffer("weights", camera_weights(n_cams, cameras))

    def forward(self, z_anchor: torch.Tensor, z_now: torch.Tensor,
                camera_weights: torch.Tensor | None = None) -> torch.Tensor:
        w = self.weights if camera_weights is None else camera_weights.to(self.weights.device).float()
        ms = (z_now.float() - z_anchor.float()).pow(2).mean(dim=(2, 3))  # (B, n_cams)
        return ((ms * w).sum(dim=1) / w.sum()).sqrt()


def camera_weights(n_cams: int, cameras: list[int] | None = None) -> torch.Tensor:
    """(n_cams,) float32 with 1 at the chosen cameras (all when None).

    Raises:
        ValueError: no camera chosen, or an index out of range.
    """
    w = torch.zeros(int(n_cams), dtype=torch.float32)
    idx = list(range(int(n_cams))) if cameras is None else [int(c) for c in cameras]
    if not idx or any(not 0 <= c < n_cams for c in idx):
        raise ValueError(f"feature distance cameras {cameras}: expected a non-empty subset of 0..{n_cams - 1}")
    w[idx] = 1.0
    return w


def camera_subsets(names: list[str] | tuple[str, ...]) -> dict[str, list[int]]:
    """The candidate camera sets, by label: every non-empty subset for up to three cameras (each
    camera alone first, ``all`` last), else each camera alone and ``all``."""
    n = len(names)
    short = [str(c).rsplit(".", 1)[-1] for c in names]
    sizes = range(1, n) if n <= 3 else range(1, 2)
    out = {"+".join(short[i] for i in combo): list(combo) for k in sizes for combo in itertools.combinations(range(n), k)}
    out["all"] = list(range(n))
    return out


def pair_camera_ms(store: Any, pairs: dict[str, np.ndarray]) -> np.ndarray:
    """Per pair and camera, ``mean((z_t[c] - z_a[c])^2)``: (N, n_cams) float64, computed per episode from
    the Gram matrix of its frames' features (every frame's feature read once, not once per pair)."""
    n = len(pairs["anchor_frame"])
    out = np.zeros((n, len(store.cameras)), dtype=np.float64)
    for ep in np.unique(pairs["episode_index"]) if n else []:
        sel = np.flatnonzero(pairs["episode_index"] == ep)
        feats = store.episode_features(int(ep)).astype(np.float64)  # (T, n_cams, tokens, width)
        flat = feats.reshape(feats.shape[0], feats.shape[1], -1).transpose(1, 0, 2)  # (n_cams, T, D)
        gram = flat @ flat.transpose(0, 2, 1)  # (n_cams, T, T)
        sq = np.einsum("ctt->ct", gram)
        a, t = pairs["anchor_frame"][sel].astype(int), pairs["current_frame"][sel].astype(int)
        ms = (sq[:, t] + sq[:, a] - 2.0 * gram[:, a, t]) / flat.shape[2]
        out[sel] = np.clip(ms, 0.0, None).T
    return out


def scores_from_ms(ms: np.ndarray, cameras: list[int]) -> np.ndarray:
    """The score of :class:`FeatureDistance` from :func:`pair_camera_ms`'s per-camera mean squares."""
    return np.sqrt(ms[:, list(cameras)].mean(axis=1)) if len(ms) else np.zeros(0)


def subset_aurocs(ms: np.ndarray, positives: np.ndarray, static: np.ndarray,
                  subsets: dict[str, list[int]]) -> dict[str, float]:
    """AUROC of post-perturbation against static pairs, per camera subset."""
    return {label: auroc(scores_from_ms(ms, cams)[positives], scores_from_ms(ms, cams)[static])
            for label, cams in subsets.items()}


def choose_cameras(aurocs: dict[str, float], fixed: list[str] | None, subsets: dict[str, list[int]]) -> str:
    """The chosen subset's label: ``fixed`` when given (camera names, matched by their short names or
    ``all``), else the best AUROC (NaN counts as 0.5; ties go to the earlier subset).

    Raises:
        ValueError: ``fixed`` names a camera the features do not have.
    """
    if fixed:
        label = "all" if list(fixed) == ["all"] else "+".join(str(c).rsplit(".", 1)[-1] for c in fixed)
        if label not in subsets:
            raise ValueError(f"config key 'featdist.cameras': {list(fixed)} is not a camera subset of the "
                             f"features; expected one of {sorted(subsets)}")
        return label
    return max(subsets, key=lambda k: (0.5 if np.isnan(aurocs[k]) else aurocs[k], -list(subsets).index(k)))
