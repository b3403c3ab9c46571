"""``eventvla train-decoder``: fit the event decoder on the event shards (data/README.md section 3).

Pairs are streamed from :class:`~eventvla.events.shards.EventStore` as index rows and each batch's
features are looked up by (episode, frame) (never materialised per pair). Episodes are split into
train / validation per (task, condition), seeded. The loss is Huber (or MSE) on
``log1p(score / score_scale)``: Algorithm 1 scores are heavy-tailed (static pairs near zero,
post-perturbation pairs orders of magnitude larger), the log compresses the tail so a few large
pairs do not dominate, it is monotone so ranks (what the P90 threshold and AUROC use) are kept,
and Huber bounds what mislabelled outliers can pull. ``score_scale`` defaults to the median
positive training label, so typical static scores sit where log1p turns from linear to log.

Outputs (``output_dir``): ``decoder.safetensors`` + ``decoder.json`` (load with
:func:`~eventvla.events.decoder.load_decoder`), ``metrics.jsonl`` (one line per evaluation),
``metrics.json`` (final), ``split.json``, ``config.yaml``, ``checkpoints/last/`` (resume: model.safetensors + the training state of eventvla.training) and
``_SUCCESS``.

Usage:
    eventvla train-decoder events_dir=runs/sim/events output_dir=runs/sim/decoder steps=2000
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.events.decoder import DecoderConfig, DecoderError
from eventvla.events.metrics import auroc, spearman
from eventvla.tracking import WandbSettings

log = logging.getLogger(__name__)

#: Fields that may change between a run and its resume (they do not change what is learned so far).
CHECKPOINT = "checkpoints/last"
RESUMABLE_FIELDS = ("steps", "eval_every", "checkpoint_every", "threads", "resume", "overwrite", "progress",
                    "max_steps_per_run", "log_every", "wandb")
#: The validation metrics that go to wandb as ``eval/<name>`` (the rest stay in metrics.jsonl).
EVAL_CURVES = ("val_loss", "auroc_event_vs_static", "spearman", "mae_log")


@dataclass(frozen=True)
class TrainDecoderConfig:
    """``eventvla train-decoder``.

    Attributes:
        events_dir: Output of ``eventvla build-events``.
        output_dir: Where the decoder, metrics and checkpoints go.
        seed: Seeds the split, the initialisation and the pair order.
        val_fraction: Fraction of each (task, condition[, with distractors])'s episodes held out for validation
            (at least one when the group has two or more episodes).
        decoder: Architecture (shape fields and ``score_scale`` 0 = from the data).
        loss: ``huber`` or ``mse``, on ``log1p(score / score_scale)``.
        huber_delta: Huber transition point (log1p units).
        steps: Optimiser steps.
        batch_size: Pairs per step.
        lr: AdamW peak learning rate (linear warm-up, cosine decay to ``lr * final_lr_ratio``).
        weight_decay: AdamW weight decay.
        warmup_steps: Linear warm-up steps.
        final_lr_ratio: Learning rate at the last step, as a fraction of ``lr``.
        grad_clip: Gradient-norm clip (0 = off).
        shuffle_episodes: Episodes whose pairs are shuffled together (locality for the feature cache).
        eval_every: Validation every this many steps (and at the end).
        checkpoint_every: Resumable checkpoint every this many steps (and at the end).
        val_anchor_stride: Validation keeps pairs whose anchor frame is a multiple of this (speed).
        eval_batch_size: Pairs per forward pass in validation.
        reaction_delay_s: Teleoperator reaction delay; event positives are pairs with
            anchor <= p and current >= p + round(reaction_delay_s * fps) for a perturbation frame p.
        fps: Frame rate used when the events manifest records none.
        threads: torch CPU threads.
        resume: Continue from ``checkpoints/last/`` when present.
        overwrite: Start over even when ``output_dir`` holds a finished or partial run.
        progress: Show a tqdm progress bar.
        max_steps_per_run: Stop (after a checkpoint) once this invocation has taken this many steps,
            for time-limited jobs; rerun to continue. 0 = run to ``steps``.
        log_every: Training curves (loss, learning rate, gradient norm; means over the window) go to
            wandb every this many steps; validation at ``eval_every``.
        wandb: Weights & Biases, off by default (lerobot's keys: ``wandb.enable=true wandb.project=P
            wandb.mode=offline``; :mod:`eventvla.tracking`); a resumed run continues the same wandb run.
    """

    events_dir: str = "runs/sim/events"
    output_dir: str = "runs/sim/decoder"
    seed: int = 0
    val_fraction: float = 0.2
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: str = "huber"
    huber_delta: float = 1.0
    steps: int = 2000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    final_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    shuffle_episodes: int = 8
    eval_every: int = 500
    checkpoint_every: int = 500
    val_anchor_stride: int = 3
    eval_batch_size: int = 512
    reaction_delay_s: float = 0.3
    fps: float = 30.0
    threads: int = 2
    resume: bool = True
    overwrite: bool = False
    progress: bool = True
    max_steps_per_run: int = 0
    log_every: int = 10
    wandb: WandbSettings = field(default_factory=WandbSettings)


# ------------------------------------------------------------------------------------------ data
def split_episodes(episodes: list[dict], val_fraction: float, seed: int) -> dict[str, list[int]]:
    """Episode-level train/validation split, stratified by (task, condition, with distractors or not), seeded.

    Returns:
        ``{"train": [...], "val": [...]}`` sorted episode indices.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise DecoderError(f"val_fraction = {val_fraction}: expected 0 <= val_fraction < 1")
    groups: dict[tuple[str, ...], list[int]] = {}
    for e in episodes:
        # episodes with distractors are a group of their own, so that validation holds some (a split of data
        # without them is the one of before)
        key = (e["task"], e["condition"]) + (("distractor",) if e.get("distractor_frames") else ())
        groups.setdefault(key, []).append(int(e["episode_index"]))
    train, val = [], []
    for key in sorted(groups):
        eps = sorted(groups[key])
        rng = np.random.default_rng([seed, *[ord(c) for c in "/".join(key)]])
        eps = [eps[i] for i in rng.permutation(len(eps))]
        n_val = 0 if len(eps) < 2 or val_fraction == 0 else max(1, round(val_fraction * len(eps)))
        val += eps[:n_val]
        train += eps[n_val:]
    return {"train": sorted(train), "val": sorted(val)}


PAIR_COLUMNS = ("episode_index", "anchor_frame", "current_frame", "k", "score", "task", "condition")
_STRING_COLUMNS = ("task", "condition")


def load_pairs(store, episodes: list[int], anchor_stride: int = 1,
               columns: tuple[str, ...] = PAIR_COLUMNS) -> dict[str, np.ndarray]:
    """The index columns of the pairs of ``episodes`` (no features), optionally every n-th anchor.

    Args:
        store: An :class:`~eventvla.events.shards.EventStore`.
        episodes: Episode indices.
        anchor_stride: Keep the pairs whose anchor frame is a multiple of this.
        columns: Columns to return (the string columns ``task``/``condition`` are the costly ones).

    Returns:
        Column name -> numpy array (object arrays for ``task`` and ``condition``).
    """
    cols: dict[str, list] = {n: [] for n in columns}
    for batch in store.iter_pairs(episodes=episodes) if episodes else ():
        keep = None
        if anchor_stride > 1:
            keep = batch.column("anchor_frame").to_numpy() % anchor_stride == 0
        for n in columns:
            values = batch.column(n)
            arr = (np.asarray(values.to_pylist(), dtype=object) if n in _STRING_COLUMNS
                   else values.to_numpy())
            cols[n].append(arr if keep is None else arr[keep])
    return {n: np.concatenate(v) if v else np.zeros(0, dtype=object if n in _STRING_COLUMNS else np.float32)
            for n, v in cols.items()}


def gather_features(store, episodes: np.ndarray, frames: np.ndarray):
    """Looks up the features of (episode, frame) rows: a (B, n_cams, tokens, width) float32 tensor."""
    import torch

    arr = np.stack([store.feature(int(e), int(f)) for e, f in zip(episodes, frames, strict=True)])
    return torch.from_numpy(arr.astype(np.float32))


def predict_pairs(model, store, episodes: np.ndarray, anchors: np.ndarray, currents: np.ndarray,
                  batch_size: int = 512, desc: str | None = None) -> np.ndarray:
    """Decoder scores (label units) of pairs given as index columns, in batches, under no_grad.

    Args:
        desc: Show a tqdm progress bar with this label (None = no bar).
    """
    import torch
    from tqdm import tqdm

    out = np.zeros(len(anchors), dtype=np.float64)
    model.eval()
    starts = range(0, len(anchors), batch_size)
    with torch.no_grad():
        for s in tqdm(starts, desc=desc, disable=desc is None, leave=False):
            sl = slice(s, s + batch_size)
            out[sl] = model(gather_features(store, episodes[sl], anchors[sl]),
                            gather_features(store, episodes[sl], currents[sl])).double().numpy()
    return out


def event_pair_mask(pairs: dict[str, np.ndarray], episodes: list[dict], delay_frames: int,
                    frames_key: str = "perturbation_frames", conditions: tuple[str, ...] = ("dynamic",)) -> np.ndarray:
    """Pairs whose current frame lies after a perturbation plus the reaction delay.

    A pair (anchor j, current t) of a dynamic episode is positive when some perturbation frame p of
    its episode has j <= p and t >= p + delay_frames. ``frames_key="distractor_frames"`` with every
    condition marks the pairs after a distractor by the same rule (:func:`distractor_pair_mask`).
    """
    pert = {int(e["episode_index"]): list(e.get(frames_key) or []) for e in episodes if e["condition"] in conditions}
    mask = np.zeros(len(pairs["anchor_frame"]), dtype=bool)
    for ep, frames in pert.items():
        if not frames:
            continue
        sel = pairs["episode_index"] == ep
        if not sel.any():
            continue
        a, t = pairs["anchor_frame"][sel], pairs["current_frame"][sel]
        hit = np.zeros(len(a), dtype=bool)
        for p in frames:
            hit |= (a <= p) & (t >= p + delay_frames)
        mask[np.flatnonzero(sel)] = hit
    return mask


def distractor_pair_mask(pairs: dict[str, np.ndarray], episodes: list[dict], delay_frames: int,
                         positives: np.ndarray) -> np.ndarray:
    """Pairs after a distractor (a scene change that needs no reaction; static or dynamic episodes) by
    :func:`event_pair_mask`'s rule, and after no perturbation (``positives``): the negatives a learned
    estimator should tell from the events."""
    after = event_pair_mask(pairs, episodes, delay_frames, "distractor_frames", ("static", "dynamic"))
    return after & ~positives


_TRAIN_COLUMNS = ("episode_index", "anchor_frame", "current_frame", "score")


def _batches(store, episodes: list[int], cfg: TrainDecoderConfig, epoch: int) -> Iterator[dict[str, np.ndarray]]:
    """One epoch of training batches (index columns only), reproducible from (seed, epoch)."""
    rng = np.random.default_rng([cfg.seed, epoch])
    order = [episodes[i] for i in rng.permutation(len(episodes))]
    for g in range(0, len(order), cfg.shuffle_episodes):
        pairs = load_pairs(store, order[g:g + cfg.shuffle_episodes], columns=_TRAIN_COLUMNS)
        perm = rng.permutation(len(pairs["score"]))
        for s in range(0, len(perm), cfg.batch_size):
            idx = perm[s:s + cfg.batch_size]
            yield {n: pairs[n][idx] for n in _TRAIN_COLUMNS}


# ------------------------------------------------------------------------------------------ loss
def log_target(score, scale: float):
    """The regression target, ``log1p(score / scale)``."""
    import torch

    return torch.log1p(torch.as_tensor(score, dtype=torch.float32).clamp_min(0) / scale)


def loss_fn(pred_log, target_log, kind: str, delta: float):
    import torch.nn.functional as F

    if kind == "huber":
        return F.huber_loss(pred_log, target_log, delta=delta)
    if kind == "mse":
        return F.mse_loss(pred_log, target_log)
    raise DecoderError(f"loss = {kind!r}: expected 'huber' or 'mse'")


def evaluate(model, store, val: dict[str, np.ndarray], positives: np.ndarray, cfg: TrainDecoderConfig,
             scale: float, distractors: np.ndarray | None = None) -> dict[str, Any]:
    """Validation metrics: regression error, Spearman with the label, event-detection AUROC; with
    distractor pairs (:func:`distractor_pair_mask`), per task also the AUROC of event against distractor
    pairs and of distractor against the other static pairs, the decoder's and the label's."""
    import torch

    pred = predict_pairs(model, store, val["episode_index"], val["anchor_frame"], val["current_frame"],
                         cfg.eval_batch_size)
    label = val["score"].astype(np.float64)
    pred_log, label_log = np.log1p(pred / scale), np.log1p(np.clip(label, 0, None) / scale)
    static = val["condition"] == "static"
    out: dict[str, Any] = {
        "n_val_pairs": int(len(label)),
        "val_loss": float(loss_fn(torch.from_numpy(pred_log), torch.from_numpy(label_log), cfg.loss,
                                  cfg.huber_delta)) if len(label) else float("nan"),
        "mae_log": float(np.mean(np.abs(pred_log - label_log))) if len(label) else float("nan"),
        "rmse_log": float(np.sqrt(np.mean((pred_log - label_log) ** 2))) if len(label) else float("nan"),
        "mae": float(np.mean(np.abs(pred - label))) if len(label) else float("nan"),
        "spearman": spearman(pred, label),
        "n_event_pairs": int(positives.sum()), "n_static_pairs": int(static.sum()),
        "auroc_event_vs_static": auroc(pred[positives], pred[static]),
        # The same AUROC with the true label as the score: how separable the labels themselves are.
        "label_auroc_event_vs_static": auroc(label[positives], label[static]),
        "per_task": {},
    }
    for task in sorted(set(val["task"].tolist())):
        sel = val["task"] == task
        out["per_task"][task] = {"auroc_event_vs_static": auroc(pred[positives & sel], pred[static & sel]),
                                 "label_auroc_event_vs_static": auroc(label[positives & sel], label[static & sel]),
                                 "spearman": spearman(pred[sel], label[sel]),
                                 "n_event_pairs": int((positives & sel).sum()),
                                 "n_static_pairs": int((static & sel).sum())}
        if distractors is not None and distractors.any():
            out["per_task"][task].update(distractor_aurocs(pred, label, positives & sel, distractors & sel,
                                                           static & ~distractors & sel))
    return out


def distractor_aurocs(pred: np.ndarray, label: np.ndarray, events: np.ndarray, distractors: np.ndarray,
                      still: np.ndarray) -> dict[str, Any]:
    """How the decoder (``pred``) and Algorithm 1's label tell events from distractors: AUROC of event
    against distractor pairs (1 = every event scores above every distractor), and of distractor against
    static pairs without one (0.5 = a distractor looks like nothing happened, as it should)."""
    return {"auroc_event_vs_distractor": auroc(pred[events], pred[distractors]),
            "label_auroc_event_vs_distractor": auroc(label[events], label[distractors]),
            "auroc_distractor_vs_static": auroc(pred[distractors], pred[still]),
            "label_auroc_distractor_vs_static": auroc(label[distractors], label[still]),
            "n_distractor_pairs": int(distractors.sum())}


def featdist_metrics(store, pairs: dict[str, np.ndarray], positives: np.ndarray,
                     distractors: np.ndarray | None = None) -> dict[str, Any]:
    """Held-out AUROC (post-perturbation vs static pairs) of the training-free feature distance, per
    task and camera subset (``{"per_task": {task: {subset: auroc}}}``; :mod:`eventvla.events.featdist`);
    with distractor pairs also ``{"event_vs_distractor": {task: {subset: auroc}}}``."""
    from eventvla.events.featdist import camera_subsets, pair_camera_ms, subset_aurocs

    ms = pair_camera_ms(store, pairs)
    static = pairs["condition"] == "static"
    subsets = camera_subsets(store.cameras)
    tasks = sorted(set(pairs["task"].tolist()))
    out = {"score": "RMS feature difference (anchor vs current), policy vision features",
           "per_task": {task: subset_aurocs(ms, positives & (pairs["task"] == task), static & (pairs["task"] == task),
                                            subsets) for task in tasks}}
    if distractors is not None and distractors.any():
        out["event_vs_distractor"] = {task: subset_aurocs(ms, positives & (pairs["task"] == task),
                                                          distractors & (pairs["task"] == task), subsets)
                                      for task in tasks}
    return out


# ------------------------------------------------------------------------------------------ stage
def _prepare_output(out: Path, cfg: TrainDecoderConfig) -> str:
    """The answer to what ``output_dir`` holds (:func:`eventvla.stage.answer`): "done", "resume" or "new"
    (recorded); a resumable run must have been started with the same config.

    Raises:
        DecoderError: exit 2, another run's output (or a finished one of other ``steps``); a partial run
            with ``resume=false``.
    """
    from eventvla import stage
    from eventvla.config import to_dict
    from eventvla.errors import EXIT_USAGE
    from eventvla.io import is_done

    fp = stage.fingerprint(cfg, resumable=RESUMABLE_FIELDS, inputs=("events_dir",))
    state = stage.answer(out, fp, overwrite=cfg.overwrite, error=DecoderError,
                         legacy=stage.legacy_record(to_dict(cfg), RESUMABLE_FIELDS))
    done_at = json.loads((out / "metrics.json").read_text()).get("step") if state == "done" else None
    if state == "done" and done_at != cfg.steps:
        raise DecoderError(f"{out}: finished at step {done_at}, this run asks for steps={cfg.steps}; pass "
                           "overwrite=true to train again there", exit_code=EXIT_USAGE)
    if state == "new":
        stage.record(out, fp)
    if not cfg.resume and (out / CHECKPOINT).exists() and not is_done(out):
        raise DecoderError(f"{out}: holds a partial run and resume=false; pass overwrite=true")
    return state


def train_decoder(cfg: TrainDecoderConfig) -> dict[str, Any]:
    """Trains the decoder; resumable, skips a finished run with the same config.

    Returns:
        The final metrics (also written to ``metrics.json``).

    Raises:
        DecoderError: bad config, an events directory without usable pairs, a conflicting output_dir.
        eventvla.events.shards.EventStoreError: the events directory is incomplete.
    """
    import torch
    from safetensors.torch import load_file, save_file
    from tqdm import tqdm

    from eventvla.config import save_resolved, to_dict
    from eventvla.events.decoder import EventDecoder, save_decoder
    from eventvla.events.shards import EventStore
    from eventvla.io import atomic_dir, atomic_write_json, atomic_write_text, mark_done
    from eventvla.provenance import git_commit, sha256_file, versions
    from eventvla.tracking import start_tracking
    from eventvla.training import STATE_JSON, load_training_state, save_training_state, warmup_cosine

    out = Path(cfg.output_dir)
    if _prepare_output(out, cfg) == "done":
        return json.loads((out / "metrics.json").read_text())
    torch.set_num_threads(cfg.threads)
    store = EventStore(cfg.events_dir)
    fps = float(store.manifest.get("fps", cfg.fps))
    delay_frames = round(cfg.reaction_delay_s * fps)
    split = split_episodes(store.episodes, cfg.val_fraction, cfg.seed)
    if not split["train"]:
        raise DecoderError(f"{cfg.events_dir}: no episodes to train on")
    train_scores = load_pairs(store, split["train"], columns=("score",))["score"]
    if len(train_scores) == 0:
        raise DecoderError(f"{cfg.events_dir}: the training episodes have no pairs")
    n_cams, tokens, width = store.feature_shape
    positive = train_scores[train_scores > 0]  # exact zeros (a perfect prefix) would make the scale vanish
    scale = cfg.decoder.score_scale or (float(np.median(positive)) if len(positive) else 1.0)
    dcfg = dataclasses.replace(cfg.decoder, n_cams=n_cams, tokens=tokens, width=width, score_scale=scale)
    try:
        dcfg.validate()
    except ValueError as err:
        raise DecoderError(str(err)) from err

    out.mkdir(parents=True, exist_ok=True)
    save_resolved(cfg, out)
    atomic_write_json(out / "split.json", {"seed": cfg.seed, "val_fraction": cfg.val_fraction, **split})
    val = load_pairs(store, split["val"], cfg.val_anchor_stride)
    positives = event_pair_mask(val, store.episodes, delay_frames)
    distractors = distractor_pair_mask(val, store.episodes, delay_frames, positives)

    torch.manual_seed(cfg.seed)
    model = EventDecoder(dcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(cfg.warmup_steps, cfg.steps, cfg.final_lr_ratio))
    state = {"step": 0, "epoch": 0, "batch_in_epoch": 0}
    ckpt_path = out / CHECKPOINT
    history: list[dict] = []
    if cfg.resume and (ckpt_path / STATE_JSON).is_file():
        model.load_state_dict(load_file(str(ckpt_path / "model.safetensors")))
        counters = load_training_state(ckpt_path, opt, sched, error=DecoderError)  # safetensors + JSON
        state = {k: int(counters[k]) for k in state}
        log.info("resuming %s at step %d", out, state["step"])
    if (out / "metrics.jsonl").is_file():  # evaluations after the checkpoint are redone
        history = [m for m in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
                   if m["step"] <= state["step"]]

    def checkpoint() -> None:
        with atomic_dir(ckpt_path, overwrite=True) as tmp:
            save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
            save_training_state(tmp, opt, sched, dict(state))

    stop_at = min(cfg.steps, state["step"] + cfg.max_steps_per_run) if cfg.max_steps_per_run > 0 else cfg.steps
    bar = tqdm(total=cfg.steps, initial=state["step"], desc="train-decoder", disable=not cfg.progress)
    tracker = start_tracking(cfg.wandb, out, to_dict(cfg), job="train-decoder")
    running: list[float] = []
    window: list[tuple[float, float]] = []  # (loss, gradient norm) since the last logged step
    metrics: dict[str, Any] = history[-1] if history else {}
    while state["step"] < stop_at:
        for bi, batch in enumerate(_batches(store, split["train"], cfg, state["epoch"])):
            if bi < state["batch_in_epoch"]:
                continue  # resume: these batches were consumed before the checkpoint
            model.train()
            za = gather_features(store, batch["episode_index"], batch["anchor_frame"])
            zn = gather_features(store, batch["episode_index"], batch["current_frame"])
            loss = loss_fn(model.forward_log(za, zn), log_target(batch["score"], scale), cfg.loss, cfg.huber_delta)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # the norm before clipping (curves); max_norm inf clips nothing (scale factor exactly 1)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else math.inf)
            opt.step()
            sched.step()
            running.append(loss.item())
            window.append((running[-1], float(grad_norm)))
            state["step"] += 1
            state["batch_in_epoch"] = bi + 1
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(running[-50:]):.4f}")
            last = state["step"] >= cfg.steps
            if state["step"] % cfg.log_every == 0 or last or state["step"] >= stop_at:
                losses, norms = zip(*window, strict=True)
                tracker.log({"train/loss": np.mean(losses), "train/lr": sched.get_last_lr()[0],
                             "train/grad_norm": np.mean(norms)}, state["step"])
                window = []
            if state["step"] % cfg.eval_every == 0 or last:
                metrics = {"step": state["step"], "epoch": state["epoch"], "lr": sched.get_last_lr()[0],
                           "train_loss": float(np.mean(running)) if running else float("nan"),
                           **evaluate(model, store, val, positives, cfg, scale, distractors)}
                running = []
                tracker.log({f"eval/{k}": metrics[k] for k in EVAL_CURVES}, state["step"])
                history.append(metrics)
                atomic_write_text(out / "metrics.jsonl", "".join(json.dumps(m) + "\n" for m in history))
                bar.write(f"step {metrics['step']}: val_loss {metrics['val_loss']:.4f} spearman "
                          f"{metrics['spearman']:.3f} auroc {metrics['auroc_event_vs_static']:.3f}")
            if state["step"] % cfg.checkpoint_every == 0 or last or state["step"] >= stop_at:
                checkpoint()
            if last or state["step"] >= stop_at:
                break
        else:
            state["epoch"] += 1
            state["batch_in_epoch"] = 0
    bar.close()
    tracker.finish()
    if state["step"] < cfg.steps:
        log.info("%s: stopped at step %d of %d (max_steps_per_run); rerun to continue", out, state["step"], cfg.steps)
        return {**metrics, "step": state["step"], "complete": False}

    # the training-free row beside it, on the same held-out pairs (eventvla.events.featdist)
    metrics["featdist"] = featdist_metrics(store, val, positives, distractors)
    manifest_path = Path(cfg.events_dir) / "manifest.json"
    metadata = {"score_scale": scale, "loss": cfg.loss, "steps": state["step"], "seed": cfg.seed,
                "split": split, "fps": fps, "reaction_delay_frames": delay_frames,
                "events_dir": str(Path(cfg.events_dir).resolve()),
                "events_manifest_sha256": sha256_file(manifest_path), "cameras": list(store.cameras),
                "chunk_size": store.manifest.get("chunk_size"), "delay_steps": store.manifest.get("delay_steps"),
                "metrics": metrics, "versions": versions(), "git": git_commit()}
    save_decoder(model, dcfg, out, metadata)
    atomic_write_json(out / "metrics.json", metrics)
    mark_done(out, {"steps": state["step"], "auroc_event_vs_static": metrics.get("auroc_event_vs_static")})
    return metrics
