"""Privileged auxiliary supervision for training: regress the simulator's scene state from the policy's
own vision tokens, so that the encoder learns to represent what moves (the cube, the plate, the hand).

pi05's SigLIP learns such a representation from the web; the tiny base only learns what the action
loss asks of it. The head is a training-time module outside the policy: it never sees the policy's
interface, is saved only in the resumable training checkpoints (``aux_head.safetensors``), and no
policy checkpoint, export or bundle carries it. The policy's inputs stay images, proprio and the
instruction, so a rig without privileged state trains and deploys unchanged (the loss is off).

Usage:
    aux, why_off = build_auxiliary(cfg.aux, dataset, handle.feature_shape)
    with adapter.projector_outputs(handle.policy, keep_grad=True) as captured:
        loss, _ = model(batch)
    loss = loss + cfg.aux.weight * aux(adapter.camera_features(captured, n_cams, b), raw[cfg.aux.feature])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from eventvla.keys import ENV_STATE


@dataclass(frozen=True)
class AuxSettings:
    """The auxiliary loss of ``train-base`` / ``finetune`` (off unless ``weight`` > 0).

    Attributes:
        weight: Weight of the auxiliary MSE (in units of the feature's per-dimension standard
            deviation) beside the flow-matching loss; 0 = off.
        feature: The dataset feature to regress (a float vector; the sim's scene state by default).
        queries: Learned attention-pooling queries per camera.
        hidden: Width of the head's hidden layer.
    """

    weight: float = 0.0
    feature: str = ENV_STATE
    queries: int = 4
    hidden: int = 128


class SceneHead(nn.Module):
    """(B, n_cams, tokens, width) vision features -> (B, dims): per camera, learned queries attend over
    the layer-normalised tokens; the pooled vectors of all cameras go through a two-layer MLP. Its size
    does not depend on the token count (56 px or 224 px images alike)."""

    def __init__(self, n_cams: int, width: int, dims: int, queries: int = 4, hidden: int = 128):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.queries = nn.Parameter(torch.randn(n_cams, queries, width) * width**-0.5)
        self.mlp = nn.Sequential(nn.Linear(n_cams * queries * width, hidden), nn.GELU(), nn.Linear(hidden, dims))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.norm(features)
        logits = torch.einsum("nqw,bntw->bnqt", self.queries, x) * x.shape[-1] ** -0.5
        pooled = torch.einsum("bnqt,bntw->bnqw", logits.softmax(-1), x)
        return self.mlp(pooled.flatten(1))


class AuxiliaryLoss(nn.Module):
    """The head and the feature's standardisation (mean, std over the training frames)."""

    def __init__(self, head: SceneHead, mean: np.ndarray, std: np.ndarray, names: list[str]):
        super().__init__()
        self.head = head
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.names = names

    def forward(self, features: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        z = (target.to(self.mean.device).float() - self.mean) / self.std
        return nn.functional.mse_loss(self.head(features), z)


def build_auxiliary(settings: AuxSettings, dataset: Any, feature_shape: tuple[int, int, int],
                    seed: int = 0) -> tuple[AuxiliaryLoss | None, str]:
    """The auxiliary loss for a training dataset, or ``(None, why)`` when it is off.

    Off when ``settings.weight`` is 0, or when the dataset has no ``settings.feature`` (the reason
    names the dataset and the feature: a real rig's logs carry no privileged state).

    Raises:
        ValueError: the feature is not a float vector.
    """
    if settings.weight <= 0:
        return None, "aux.weight=0"
    features = dataset.meta.features
    if settings.feature not in features:
        return None, (f"aux.weight={settings.weight}: dataset {dataset.meta.root} has no feature "
                      f"'{settings.feature}' (it has {sorted(k for k in features if k.startswith('observation.'))}); "
                      "the auxiliary loss is off")
    spec = features[settings.feature]
    if spec.get("dtype") not in ("float32", "float64") or len(spec.get("shape", ())) != 1:
        raise ValueError(f"aux.feature={settings.feature}: dtype {spec.get('dtype')} shape {spec.get('shape')}, "
                         "expected a float vector")
    from eventvla.policy.memory import arrow_table, column_array

    values = column_array(arrow_table(dataset.hf_dataset), settings.feature).astype(np.float64)
    mean, std = values.mean(0), np.maximum(values.std(0), 1e-3)
    n_cams, _tokens, width = feature_shape
    torch.manual_seed(seed)
    head = SceneHead(n_cams, width, values.shape[1], settings.queries, settings.hidden)
    names = spec.get("names") or [f"d{i}" for i in range(values.shape[1])]
    return AuxiliaryLoss(head, mean, std, list(names)), ""
