"""Algorithm 1 labels: the fast path and the literal reference it is checked against.

Indices (``../shared/notes/method.md``, 0-based here): anchors j = 0 .. T - H; for k = 1 .. H - d
the pair (z_j, z_{j+k}) gets e_{j,j+k} = MSE(A_j[:k], Â_j[:k]), the mean over the first k actions
and all action dims (or the subset ``dims``, build-events' ``label_dims``), in the policy's normalised
action space, where A_j = a_j .. a_{j+H-1} are the demonstrated actions and Â_j the policy's chunk
predicted from frame j with the flow noise seeded by (base_seed, episode, j).

* Fast path (:func:`label_episode`): one batched policy call per anchor, whose forward also yields
  the anchor frame's vision features; all H - d prefix MSEs of an anchor from one cumulative sum;
  the last H - 1 frames of an episode (never anchors, but current frames of pairs) go once through
  ``policy.vision_encoder()``. Every frame is encoded exactly once.
* Literal (:func:`label_episode_literal`): Algorithm 1 as written: per anchor, one policy call
  (batch 1), z_anchor = E_vis(I_j), and per pair a fresh E_vis(I_{j+k}) and the MSE of prefix k.
  E_vis is ``policy.vision_encoder()`` (the same computation as the policy's captured features).

Usage:
    for chunk in label_episode(policy, frames, actions, episode=3, base_seed=0, delay_steps=5):
        chunk.frames, chunk.features       # every frame once, in frame order
        chunk.anchors, chunk.scores        # (n, H - d) labels of the anchors predicted in this call
"""

from __future__ import annotations

import hashlib
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


class Policy(Protocol):
    """What labelling needs of :class:`eventvla.policy.adapter.PolicyHandle`."""

    chunk_size: int
    cameras: tuple[str, ...]

    def use_task(self, task: str | None) -> None: ...
    def make_batch(self, frames: list[dict]) -> Any: ...
    def flow_noise(self, seeds: Sequence[int]) -> Any: ...
    def predict_chunk(self, batch: Any, noise: Any, inference_delay=None, prev_chunk_left_over=None) -> Any: ...
    def normalize_actions(self, actions: Any) -> Any: ...
    def vision_encoder(self) -> Any: ...


@dataclass
class Passes:
    """Work counters: policy calls, frames through the policy, frames through the vision encoder."""

    policy_calls: int = 0
    policy_frames: int = 0
    encoder_calls: int = 0
    encoder_frames: int = 0

    @property
    def vision_frames(self) -> int:
        """Frames whose images were encoded (the policy's forward encodes its frames too)."""
        return self.policy_frames + self.encoder_frames


@dataclass
class EpisodeChunk:
    """A slice of one episode's output, in frame order.

    Attributes:
        frames: Frame indices whose features are in ``features``.
        features: (len(frames), n_cams, tokens, width) float32 (pooled if asked).
        anchors: Anchor frames labelled in this chunk (empty for the tail).
        scores: (len(anchors), H - d) float64; column k - 1 is e_{j, j+k}.
    """

    frames: np.ndarray
    features: np.ndarray
    anchors: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    scores: np.ndarray | None = None


def anchor_seed(base_seed: int, episode: int, anchor: int, sample: int = 0) -> int:
    """The flow-noise seed of one (episode, anchor): a stable 63-bit hash (not Python's salted hash).
    Sample ``s > 0`` of an anchor whose Â_j averages several noise draws (``noise_samples``) hashes
    ``f"{base_seed}:{episode}:{anchor}:{s}"``; sample 0 is the single draw's seed."""
    key = f"{base_seed}:{episode}:{anchor}" + (f":{sample}" if sample else "")
    digest = hashlib.blake2b(key.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def num_anchors(num_frames: int, chunk_size: int) -> int:
    return max(0, num_frames - chunk_size + 1)


def demo_chunks(actions: np.ndarray, chunk_size: int) -> np.ndarray:
    """A_j for every anchor: (T - H + 1, H, action_dim) windows of the (T, action_dim) actions."""
    windows = np.lib.stride_tricks.sliding_window_view(np.asarray(actions), chunk_size, axis=0)
    return np.ascontiguousarray(np.moveaxis(windows, -1, 1))


def prefix_mse(demo: np.ndarray, pred: np.ndarray, num_k: int, dims: Sequence[int] | None = None) -> np.ndarray:
    """All prefix MSEs from one cumulative sum.

    Args:
        demo: (n, H, D) demonstrated chunks (normalised).
        pred: (n, H, D) predicted chunks (normalised).
        num_k: H - d; prefixes k = 1 .. num_k.
        dims: The action dims the mean runs over (None = all D, Algorithm 1 as written).

    Returns:
        (n, num_k) float64; entry [i, k-1] = mean((demo[i, :k, dims] - pred[i, :k, dims]) ** 2).
    """
    err = (np.asarray(demo, dtype=np.float64) - np.asarray(pred, dtype=np.float64)) ** 2
    if dims is not None:
        err = err[..., list(dims)]
    per_step = err.mean(axis=-1)[:, :num_k]
    return np.cumsum(per_step, axis=1) / np.arange(1, num_k + 1)


def pool_tokens(features: np.ndarray, pool: int) -> np.ndarray:
    """Average-pools the square token grid of (..., tokens, width) features by ``pool`` x ``pool``.

    Raises:
        ValueError: the tokens do not form a square grid divisible by ``pool``.
    """
    if pool == 1:
        return features
    *lead, tokens, width = features.shape
    side = int(round(tokens ** 0.5))
    if side * side != tokens or side % pool:
        raise ValueError(f"pool={pool}: {tokens} tokens are not a square grid divisible by {pool}")
    grid = features.reshape(*lead, side // pool, pool, side // pool, pool, width)
    return grid.mean(axis=(-4, -2)).reshape(*lead, (side // pool) ** 2, width)


def stack_images(frames: Sequence[dict], cameras: Sequence[str]):
    """(B, n_cams, 3, h, w) float images of some frames, the input of ``policy.vision_encoder()``."""
    import torch

    return torch.stack([torch.stack([torch.as_tensor(f[c]) for c in cameras]) for f in frames])


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


def normalized(policy: Policy, actions) -> np.ndarray:
    """``policy.normalize_actions`` of robot-unit actions, as float64 numpy."""
    import torch

    return _numpy(policy.normalize_actions(torch.as_tensor(np.asarray(actions), dtype=torch.float32))).astype(np.float64)


#: One standalone encoder per policy: ``vision_encoder()`` copies the tower (400 M parameters for pi05),
#: so it is built once, not per episode (the labelled policy is frozen; a changed policy needs a new handle).
_ENCODERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class CountingEncoder:
    """Wraps ``policy.vision_encoder()`` (built once per policy) to count frames, under ``torch.no_grad``."""

    def __init__(self, policy: Policy, passes: Passes):
        if policy not in _ENCODERS:
            _ENCODERS[policy] = policy.vision_encoder()
        self.module, self.passes = _ENCODERS[policy], passes
        self.device = next(self.module.parameters()).device

    def __call__(self, images) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.module(images.to(self.device))
        self.passes.encoder_calls += 1
        self.passes.encoder_frames += int(images.shape[0])
        return _numpy(out)


def predict(policy: Policy, frames: list[dict], seeds: list[int], passes: Passes):
    """One policy call over a batch of anchor frames; returns (normalised actions, features) numpy."""
    import torch

    with torch.no_grad():
        out = policy.predict_chunk(policy.make_batch(frames), policy.flow_noise(seeds))
    passes.policy_calls += 1
    passes.policy_frames += len(frames)
    return normalized(policy, out.actions), _numpy(out.features)


def predict_mean(policy: Policy, frames: list[dict], anchors: Sequence[int], episode: int, base_seed: int,
                 samples: int, passes: Passes):
    """Â_j as the mean of ``samples`` flow-noise draws (seeds :func:`anchor_seed` with sample 0 .. K-1; K = 1
    is the single draw of Algorithm 1 as written); the features come from the first call."""
    pred, feats = predict(policy, frames, [anchor_seed(base_seed, episode, int(j)) for j in anchors], passes)
    for sample in range(1, samples):
        more, _ = predict(policy, frames, [anchor_seed(base_seed, episode, int(j), sample) for j in anchors], passes)
        pred = pred + more
    return pred / samples, feats


def annotated_scores(anchors: np.ndarray, num_k: int, event_frames: Sequence[int]) -> np.ndarray:
    """Labels from event markers instead of Algorithm 1 (``labels=annotated``): e_{j,j+k} = 1 when a marked
    frame p has j < p <= j + k (the change is after the anchor and visible now), else 0. (n, num_k) float64."""
    ks = np.arange(1, num_k + 1)[None, :]
    js = np.asarray(anchors)[:, None]
    out = np.zeros((len(anchors), num_k))
    for p in event_frames:
        out[(js < p) & (js + ks >= p)] = 1.0
    return out


def label_episode(policy: Policy, frames: Sequence[dict], actions: np.ndarray, episode: int, base_seed: int,
                  delay_steps: int, batch_size: int = 16, pool: int = 1,
                  passes: Passes | None = None, dims: Sequence[int] | None = None, noise_samples: int = 1,
                  reference: np.ndarray | None = None,
                  event_frames: Sequence[int] | None = None) -> Iterator[EpisodeChunk]:
    """The fast path over one episode (see the module docstring).

    Args:
        policy: A loaded policy handle.
        frames: The episode's frames (``LeRobotDataset[i]`` dicts), indexable 0 .. T-1; each is read once.
        actions: (T, action_dim) demonstrated actions in robot units.
        episode: Episode index (part of the noise seed).
        base_seed: Run seed.
        delay_steps: d.
        batch_size: Anchors per policy call (and frames per encoder call for the tail).
        pool: Token-grid pooling factor applied to every frame's features.
        passes: Counters to update.
        dims: Action dims the label's MSE averages over (None = all; :func:`prefix_mse`).
        noise_samples: Â_j is the mean of this many flow-noise draws (:func:`predict_mean`).
        reference: (T - H + 1, H, action_dim) chunks in robot units that stand for Â_j instead of the
            policy's (the scripted expert's: ``labels=expert``); every frame's features then come from
            ``policy.vision_encoder()``, and the policy predicts nothing.
        event_frames: Label with :func:`annotated_scores` of these marked frames instead (``labels=annotated``;
            features as with ``reference``).

    Yields:
        Chunks covering frames 0 .. T-1 once each, in order; anchor chunks carry their labels.

    Raises:
        ValueError: the episode is shorter than H, or H - d < 1.
    """
    passes = passes if passes is not None else Passes()
    horizon, num_k = policy.chunk_size, policy.chunk_size - delay_steps
    num_frames = len(frames)
    if num_k < 1:
        raise ValueError(f"delay_steps={delay_steps} leaves no prefix of a chunk of {horizon}")
    if num_frames < horizon:
        raise ValueError(f"episode {episode}: {num_frames} frames, shorter than the chunk size {horizon}")
    demo = normalized(policy, demo_chunks(actions, horizon))
    n_anchor = num_anchors(num_frames, horizon)
    if reference is not None and len(reference) != n_anchor:
        raise ValueError(f"episode {episode}: {len(reference)} reference chunks for {n_anchor} anchors")
    encoder = CountingEncoder(policy, passes)
    for start in range(0, n_anchor, batch_size):
        js = np.arange(start, min(start + batch_size, n_anchor))
        if reference is None and event_frames is None:
            pred, feats = predict_mean(policy, [frames[j] for j in js], js, episode, base_seed, noise_samples, passes)
            scores = prefix_mse(demo[js], pred, num_k, dims)
        else:
            feats = encoder(stack_images([frames[j] for j in js], policy.cameras))
            scores = annotated_scores(js, num_k, event_frames) if event_frames is not None else \
                prefix_mse(demo[js], normalized(policy, reference[js]), num_k, dims)
        yield EpisodeChunk(js, pool_tokens(feats, pool), js, scores)
    for start in range(n_anchor, num_frames, batch_size):
        fs = np.arange(start, min(start + batch_size, num_frames))
        feats = encoder(stack_images([frames[f] for f in fs], policy.cameras))
        yield EpisodeChunk(fs, pool_tokens(feats, pool))


@dataclass
class LiteralPairs:
    """Algorithm 1's pairs as the algorithm writes them: one entry per (j, k), features per pair."""

    anchor_frame: np.ndarray
    current_frame: np.ndarray
    k: np.ndarray
    score: np.ndarray
    z_anchor: np.ndarray
    z_current: np.ndarray


def label_episode_literal(policy: Policy, frames: Sequence[dict], actions: np.ndarray, episode: int,
                          base_seed: int, delay_steps: int, pool: int = 1,
                          passes: Passes | None = None, dims: Sequence[int] | None = None,
                          noise_samples: int = 1) -> LiteralPairs:
    """Algorithm 1 as written, for checking the fast path.

    Per anchor j: Â_j from a batch-1 policy call with the same seeded noise; z_anchor =
    E_vis(I_j); then for every k a fresh z_{j+k} = E_vis(I_{j+k}) (the H - d frames of one anchor
    go through the encoder as one batch: the same encodings, fewer calls) and
    e = mean((A_j[:k] - Â_j[:k]) ** 2) computed on the slice, no cumulative sum (over the action
    dims ``dims``, None = all); Â_j averages ``noise_samples`` draws as the fast path's.
    """
    passes = passes if passes is not None else Passes()
    horizon, num_k = policy.chunk_size, policy.chunk_size - delay_steps
    if len(frames) < horizon:
        raise ValueError(f"episode {episode}: {len(frames)} frames, shorter than the chunk size {horizon}")
    encoder = CountingEncoder(policy, passes)
    cols = slice(None) if dims is None else list(dims)
    rows: dict[str, list] = {n: [] for n in ("anchor_frame", "current_frame", "k", "score", "z_anchor", "z_current")}
    for j in range(num_anchors(len(frames), horizon)):
        demo_j = normalized(policy, np.asarray(actions)[j:j + horizon])
        pred_j, _ = predict_mean(policy, [frames[j]], [j], episode, base_seed, noise_samples, passes)
        z_anchor = pool_tokens(encoder(stack_images([frames[j]], policy.cameras))[0], pool)
        z_now = pool_tokens(encoder(stack_images([frames[j + k] for k in range(1, num_k + 1)], policy.cameras)),
                            pool)
        for k in range(1, num_k + 1):
            rows["anchor_frame"].append(j)
            rows["current_frame"].append(j + k)
            rows["k"].append(k)
            rows["score"].append(float(np.mean((demo_j[:k, cols] - pred_j[0][:k, cols]) ** 2)))
            rows["z_anchor"].append(z_anchor)
            rows["z_current"].append(z_now[k - 1])
    return LiteralPairs(**{n: np.asarray(v) for n, v in rows.items()})
