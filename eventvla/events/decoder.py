"""The event decoder D(z_anchor, z_now) -> event score, and its on-disk format.

A lightweight Transformer compares the anchor's vision tokens (all cameras, cached from the policy's
own inference) with the current frame's tokens and predicts the Algorithm 1 event score (prefix MSE
between the anchor's chunk and what the demonstrator did), in label units and >= 0.

Tokens: each camera's token grid is average-pooled to ``pool_grid x pool_grid`` (when configured),
projected to ``d_model`` and tagged with a segment (anchor / now / now - anchor), a camera and a
grid position embedding; a CLS token (or a mean over tokens) feeds a small head. The head predicts
``u = softplus(h) = log1p(score / score_scale)``, the space the loss is computed in
(:mod:`eventvla.events.train`); ``forward`` returns ``score_scale * expm1(u)``.

The module is ``torch.jit.script``-able (the deployment bundle scripts it).

Usage:
    model = EventDecoder(DecoderConfig(n_cams=2, tokens=16, width=64))
    score = model(z_anchor, z_now)                 # (B, n_cams, tokens, width) x2 -> (B,)
    save_decoder(model, out_dir, metadata={...});  model, cfg, meta = load_decoder(out_dir)
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from eventvla.errors import InputError, MissingInputError

WEIGHTS_FILE = "decoder.safetensors"
CONFIG_FILE = "decoder.json"
FORMAT_VERSION = 1


class DecoderError(InputError):
    """Bad input to the decoder stages (config, events, outputs); the message names file and field."""


@dataclass(frozen=True)
class DecoderConfig:
    """Architecture of the event decoder.

    Attributes:
        n_cams: Cameras per frame; 0 = taken from the event store (``store.feature_shape``).
        tokens: Tokens per camera in the stored features; 0 = from the event store.
        width: Feature width of the stored features; 0 = from the event store.
        pool_grid: Average-pool each camera's (square) token grid to ``pool_grid x pool_grid`` tokens
            before the Transformer; 0, or a grid already this small, keeps every token.
        d_model: Transformer width.
        n_heads: Attention heads (must divide ``d_model``).
        n_layers: ``nn.TransformerEncoder`` layers.
        ff_mult: Feed-forward width as a multiple of ``d_model``.
        dropout: Dropout inside the Transformer layers.
        pooling: ``cls`` (a learned CLS token) or ``mean`` (mean over all tokens) for the head.
        with_difference: Also feed ``now - anchor`` tokens as a third segment (an explicit change
            signal; cheap, and it makes small training sets learn much faster).
        score_scale: Label units per unit of ``expm1(u)``; the loss is on ``log1p(score / scale)``.
            0 = set by training from the training labels (the median positive label).
        cameras: Which cameras (indices in the features' camera order, the events manifest's
            ``cameras``) the decoder reads; empty = all. The inputs keep every camera, so the bundle,
            the runtime and calibration are unchanged.
    """

    n_cams: int = 0
    tokens: int = 0
    width: int = 0
    pool_grid: int = 4
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 2
    ff_mult: int = 2
    dropout: float = 0.0
    pooling: str = "cls"
    with_difference: bool = True
    score_scale: float = 0.0
    cameras: list[int] = field(default_factory=list)

    def validate(self) -> None:
        """Raises ValueError naming the field when the config cannot build a decoder."""
        for name in ("n_cams", "tokens", "width", "d_model", "n_heads", "n_layers", "ff_mult"):
            if getattr(self, name) <= 0:
                raise ValueError(f"decoder.{name} = {getattr(self, name)}: expected a positive integer "
                                 "(shape fields are filled from the event store)")
        if self.d_model % self.n_heads:
            raise ValueError(f"decoder.d_model = {self.d_model} is not divisible by decoder.n_heads = {self.n_heads}")
        if self.pooling not in ("cls", "mean"):
            raise ValueError(f"decoder.pooling = {self.pooling!r}: expected 'cls' or 'mean'")
        if self.pool_grid < 0:
            raise ValueError(f"decoder.pool_grid = {self.pool_grid}: expected >= 0 (0 = no pooling)")
        if self.pool_grid:
            side = math.isqrt(self.tokens)
            if side * side != self.tokens:
                raise ValueError(f"decoder.pool_grid = {self.pool_grid} needs a square token grid, but the "
                                 f"features have {self.tokens} tokens per camera; set decoder.pool_grid=0")
        if len(set(self.cameras)) != len(self.cameras) or any(not 0 <= c < self.n_cams for c in self.cameras):
            raise ValueError(f"decoder.cameras = {list(self.cameras)}: expected distinct indices in 0..{self.n_cams - 1} "
                             "(the events manifest's camera order; empty = all)")
        if not self.score_scale > 0:
            raise ValueError(f"decoder.score_scale = {self.score_scale}: expected > 0 (set it from the labels)")

    @property
    def used_cameras(self) -> list[int]:
        """The camera indices the decoder reads (``cameras``, or all)."""
        return list(self.cameras) or list(range(self.n_cams))

    @property
    def tokens_per_camera(self) -> int:
        """Tokens per camera after pooling."""
        return self.effective_pool_grid ** 2 if self.effective_pool_grid else self.tokens

    @property
    def effective_pool_grid(self) -> int:
        """``pool_grid``, or 0 when pooling would not shrink the grid."""
        return self.pool_grid if 0 < self.pool_grid < math.isqrt(self.tokens) else 0


class EventDecoder(nn.Module):
    """D(z_anchor, z_now) -> predicted event score (label units, >= 0).

    Args:
        cfg: A complete :class:`DecoderConfig` (shape fields and ``score_scale`` set).
    """

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        cfg.validate()
        self.n_cams = cfg.n_cams
        self.n_used = len(cfg.used_cameras)
        self.select = self.n_used != cfg.n_cams
        self.register_buffer("camera_index", torch.tensor(cfg.used_cameras, dtype=torch.long), persistent=False)
        self.tokens = cfg.tokens
        self.width = cfg.width
        self.pool_grid = cfg.effective_pool_grid
        self.side = math.isqrt(cfg.tokens)
        self.n_segments = 3 if cfg.with_difference else 2
        self.use_cls = cfg.pooling == "cls"
        self.log_scale = math.log(cfg.score_scale)
        per_cam = cfg.tokens_per_camera
        self.in_norm = nn.LayerNorm(cfg.width)
        self.in_proj = nn.Linear(cfg.width, cfg.d_model)
        # One learned vector per segment, camera and grid position, added to the projected tokens.
        self.segment_emb = nn.Parameter(torch.randn(self.n_segments, 1, 1, cfg.d_model) * 0.02)
        self.camera_emb = nn.Parameter(torch.randn(1, self.n_used, 1, cfg.d_model) * 0.02)
        self.position_emb = nn.Parameter(torch.randn(1, 1, per_cam, cfg.d_model) * 0.02)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.d_model))
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_mult * cfg.d_model, cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, 1)

    def _pool(self, z: torch.Tensor) -> torch.Tensor:
        """(B, n_cams, tokens, width) -> (B, n_used, per_cam, width): the used cameras, token grid averaged."""
        if self.select:
            z = z.index_select(1, self.camera_index)
        if self.pool_grid == 0:
            return z
        b = z.shape[0]
        grid = z.reshape(b * self.n_used, self.side, self.side, self.width).permute(0, 3, 1, 2)
        pooled = nn.functional.adaptive_avg_pool2d(grid, [self.pool_grid, self.pool_grid])
        return pooled.permute(0, 2, 3, 1).reshape(b, self.n_used, self.pool_grid * self.pool_grid, self.width)

    def _embed(self, z: torch.Tensor, segment: int) -> torch.Tensor:
        x = self.in_proj(self.in_norm(z))
        return x + self.segment_emb[segment] + self.camera_emb + self.position_emb

    def forward_log(self, z_anchor: torch.Tensor, z_now: torch.Tensor) -> torch.Tensor:
        """The prediction in loss space, ``log1p(score / score_scale)`` (>= 0), shape (B,)."""
        if z_anchor.dim() != 4 or z_anchor.shape[1] != self.n_cams or z_anchor.shape[2] != self.tokens \
                or z_anchor.shape[3] != self.width or z_now.shape != z_anchor.shape:
            raise ValueError("EventDecoder: expected z_anchor and z_now of shape (B, n_cams, tokens, width)")
        a = self._pool(z_anchor.float())
        n = self._pool(z_now.float())
        parts = [self._embed(a, 0), self._embed(n, 1)]
        if self.n_segments == 3:
            parts.append(self._embed(n - a, 2))
        b = a.shape[0]
        x = torch.cat(parts, dim=1).reshape(b, -1, self.cls.shape[-1])
        if self.use_cls:
            x = torch.cat([self.cls.expand(b, 1, self.cls.shape[-1]), x], dim=1)
        x = self.encoder(x)
        pooled = x[:, 0] if self.use_cls else x.mean(dim=1)
        return nn.functional.softplus(self.head(self.out_norm(pooled)).squeeze(-1))

    def forward(self, z_anchor: torch.Tensor, z_now: torch.Tensor) -> torch.Tensor:
        """Predicted event score in label units, >= 0.

        Args:
            z_anchor: (B, n_cams, tokens, width) vision features of the anchor frame (any float dtype).
            z_now: Same shape, features of the current frame.

        Returns:
            (B,) float32 scores.
        """
        return torch.expm1(self.forward_log(z_anchor, z_now)) * math.exp(self.log_scale)


def save_decoder(model: EventDecoder, cfg: DecoderConfig, out_dir: Path | str,
                 metadata: dict[str, Any] | None = None) -> Path:
    """Writes ``decoder.safetensors`` (the state_dict) and ``decoder.json`` (config + metadata) atomically.

    No pickles: weights are safetensors, everything else is JSON.

    Returns:
        ``out_dir``.
    """
    from safetensors.torch import save

    from eventvla.io import atomic_write_bytes, atomic_write_json

    out_dir = Path(out_dir)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(out_dir / WEIGHTS_FILE, save(state))
    atomic_write_json(out_dir / CONFIG_FILE, {"format_version": FORMAT_VERSION,
                                               "config": dataclasses.asdict(cfg),
                                               "metadata": metadata or {}})
    return out_dir


def load_decoder(path: Path | str) -> tuple[EventDecoder, DecoderConfig, dict[str, Any]]:
    """Loads a decoder written by :func:`save_decoder` (a ``train-decoder`` output directory).

    Args:
        path: The directory holding ``decoder.safetensors`` and ``decoder.json``.

    Returns:
        ``(model in eval mode on the CPU, its config, its metadata)``.

    Raises:
        MissingInputError: a file is missing (the message names it).
        ValueError: the config does not match the schema or the weights do not match the config.
    """
    from safetensors.torch import load_file

    path = Path(path)
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not (path / name).is_file():
            raise MissingInputError(f"{path / name}: missing; expected a `eventvla train-decoder` output")
    doc = json.loads((path / CONFIG_FILE).read_text())
    fields = {f.name for f in dataclasses.fields(DecoderConfig)}
    raw = doc.get("config", {})
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ValueError(f"{path / CONFIG_FILE}: unknown config field(s) {unknown}")
    cfg = DecoderConfig(**raw)
    model = EventDecoder(cfg)
    try:
        model.load_state_dict(load_file(str(path / WEIGHTS_FILE)))
    except RuntimeError as err:
        raise ValueError(f"{path / WEIGHTS_FILE}: weights do not match {path / CONFIG_FILE}: {err}") from err
    model.eval()
    return model, cfg, doc.get("metadata", {})
