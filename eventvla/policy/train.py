"""The one training loop behind ``eventvla train-base`` (full training from scratch) and
``eventvla finetune`` (LoRA on a base checkpoint, static episodes only); they differ only in config.

The loop runs under ``accelerate.Accelerator`` (the same code on one CPU and on several GPUs via
``accelerate launch``), logs to ``metrics.jsonl`` with a tqdm bar, writes resumable checkpoints
atomically every ``checkpoint_every`` steps (trainable weights, optimizer, scheduler, step, RNG) and, at the
end, a policy checkpoint in ``final/`` that ``eventvla.policy.adapter.load_policy`` reads.

Usage:
    cfg = load_config("finetune", TrainConfig, ["dataset_dir=runs/x/dataset", "init_from=runs/x/base"])
    train(cfg)
"""

from __future__ import annotations

import json
import math
import shutil
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

from eventvla import stage
from eventvla.errors import InputError
from eventvla.keys import ACTION, STATE
from eventvla.policy.augment import AugmentSettings
from eventvla.policy.auxiliary import AuxSettings
from eventvla.policy.variants import ARCHITECTURE_FIELDS, PolicyConfig
from eventvla.stage import RUN_CONFIG
from eventvla.tracking import WandbSettings
from eventvla.training import (
    STATE_JSON,
    load_training_state,
    save_training_state,
    seed_everything,
    warmup_cosine,
)

NORMALIZATION = ("auto", "base", "dataset")
ADAPTERS = ("shared", "per_task")


class TrainError(InputError):
    """A dataset, base checkpoint, resume state or setting that training cannot use (the message names it)."""

#: Keys that may change between the invocations of one run (budgets, bookkeeping, where the work runs).
RESUMABLE_FIELDS = ("steps", "checkpoint_every", "keep_checkpoints", "log_every", "num_workers", "resume",
                    "max_steps_per_run", "cache_in_memory", "wandb", "overwrite")
#: Path fields identified by what they hold (a copied dataset or base is the same input).
INPUT_FIELDS = ("dataset_dir", "init_from", "policy.pretrained_dir", "rehearsal.dataset_dir")

CHECKPOINTS = "checkpoints"
LAST = "last.json"
METRICS = "metrics.jsonl"
AUX_HEAD = "aux_head.safetensors"


@dataclass(frozen=True)
class LoraSettings:
    """LoRA (peft) settings. ``target_modules`` is a regex over module names; empty = the adapter's
    default (attention projections of the VLM and the expert, action and time projections)."""

    enabled: bool = False
    r: int = 16
    alpha: int = 32
    dropout: float = 0.0
    target_modules: str = ""


@dataclass(frozen=True)
class OptimSettings:
    """AdamW with linear warm-up then cosine decay to ``lr * final_lr_ratio`` at the last step."""

    lr: float = 1e-3
    warmup_steps: int = 200
    final_lr_ratio: float = 0.1
    weight_decay: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.95
    eps: float = 1e-8
    grad_clip_norm: float = 1.0


@dataclass(frozen=True)
class RehearsalSettings:
    """Off the paper's protocol (which fine-tunes on the static demonstrations only): mix frames of the
    base's own corpus into every fine-tune batch, so that the fine-tune rehearses the base's skills.

    Attributes:
        dataset_dir: The dataset to rehearse (the base corpus); empty = off.
        share: Fraction of each batch drawn from it (``round(share * batch_size)`` frames, at least 1).
        episodes: Which of its episodes: ``static``, ``dynamic`` or ``all``.
    """

    dataset_dir: str = ""
    share: float = 0.25
    episodes: str = "all"


@dataclass(frozen=True)
class TrainConfig:
    """One training run (``conf/train_base.yaml``, ``conf/finetune.yaml``).

    Attributes:
        dataset_dir: LeRobot v3 dataset with the eventvla sidecar (the same key in every stage).
        output_dir: Run directory: checkpoints/, metrics.jsonl, config.yaml, final/, _SUCCESS.
        init_from: Base policy checkpoint (or run dir) to start from; empty = new weights.
        episodes: Which episodes to train on: ``static``, ``dynamic`` or ``all``.
        episodes_by_task: Per task, the selection that replaces ``episodes`` for that task's
            episodes, e.g. ``{moving_target: all}``; empty: ``episodes`` for every task.
        balance_tasks: Repeat each task's frames until every task has as many as the largest, so
            that batches sample the tasks equally often (a task with 20 episodes beside one with
            100 otherwise gets a sixth of the steps).
        heldout_episodes: The last N selected episodes (by index) are held out for evaluation.
        steps, batch_size: Optimizer steps and per-process batch size.
        checkpoint_every: Checkpoint period in steps; ``keep_checkpoints`` most recent are kept.
        resume: Continue from the last checkpoint in ``output_dir`` when there is one.
        mixed_precision: Accelerate's ``no`` | ``bf16`` | ``fp16``.
        cache_in_memory: Serve the training items from memory (``eventvla.policy.memory``; image
            datasets only, video datasets always stream through lerobot).
        max_steps_per_run: Stop after this many steps in this invocation, leaving a checkpoint to
            resume from (time-sliced training on a shared machine); 0 = run to ``steps``.
        normalization: Whose normalisation statistics the policy trains in. ``dataset``: this
            dataset's; ``base``: the base checkpoint's (``init_from``; an error when its state or
            action features differ from the dataset's); ``auto``: the base's when there is a base
            with matching features, else the dataset's. Replacing a trained base's stats moves every
            target under it (relative dx = 0 in base units need not be 0 in the demos'), so a
            fine-tune with the dataset's stats first spends its steps undoing that.
        augment: Training-time image augmentation (random shifts); inference never augments.
        adapters: ``shared``: one set of trained weights for every task; ``per_task`` (LoRA only): one
            LoRA adapter per task of the dataset, each trained by this loop on that task's episodes
            alone (``<output_dir>/tasks/<task>/``) and combined into one checkpoint of peft named
            adapters (:func:`finetune`), so that one task's fine-tune cannot trade another's away.
        gradient_checkpointing: Recompute the VLM's, the expert's and SigLIP's activations in the backward
            pass instead of keeping them (lerobot's ``gradient_checkpointing_enable``): less activation
            memory for about a third more compute, what fits the stock pi05 on a small machine.
        aux: Privileged auxiliary supervision (off by default): regress ``aux.feature`` (the sim's
            scene state) from the vision tokens through a head outside the policy; off, with a
            message, when the dataset has no such feature (:mod:`eventvla.policy.auxiliary`).
        overwrite: Start over in an ``output_dir`` that holds a run (finished or not, of this config or
            another); without it a finished run of this config is done (nothing rewritten) and one of
            another config is refused (exit 2).
        rehearsal: Off the paper's protocol, off by default: base-corpus frames mixed into every batch
            (:class:`RehearsalSettings`).
        wandb: Training curves (loss, learning rate, gradient norm) to Weights & Biases, off by default
            (lerobot's keys: ``wandb.enable=true wandb.project=P wandb.mode=offline``;
            :mod:`eventvla.tracking`); a resumed run continues the same wandb run.
    """

    dataset_dir: str = "runs/sim/dataset"
    output_dir: str = "runs/sim/base"
    init_from: str = ""
    episodes: str = "static"
    episodes_by_task: dict[str, str] = field(default_factory=dict)
    balance_tasks: bool = False
    heldout_episodes: int = 0
    steps: int = 3000
    batch_size: int = 32
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    num_workers: int = 0
    seed: int = 0
    resume: bool = True
    mixed_precision: str = "no"
    max_steps_per_run: int = 0
    cache_in_memory: bool = True
    normalization: str = "auto"
    augment: AugmentSettings = field(default_factory=AugmentSettings)
    gradient_checkpointing: bool = False
    aux: AuxSettings = field(default_factory=AuxSettings)
    adapters: str = "shared"
    overwrite: bool = False
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    optim: OptimSettings = field(default_factory=OptimSettings)
    lora: LoraSettings = field(default_factory=LoraSettings)
    rehearsal: RehearsalSettings = field(default_factory=RehearsalSettings)
    wandb: WandbSettings = field(default_factory=WandbSettings)


def finetune(cfg: TrainConfig) -> Path:
    """:func:`train`, or with ``adapters=per_task`` one LoRA fine-tune per task (each :func:`train` on its
    task's episodes, resumable, in ``<output_dir>/tasks/<task>/``) combined into ``<output_dir>/final``
    (``eventvla.policy.adapter.combine_task_adapters``). Returns ``final``, or the checkpoint to resume
    from when ``max_steps_per_run`` stopped a task's run early.

    Raises:
        TrainError: ``adapters`` unknown, per-task adapters without LoRA or with the dataset's
            normalisation (the adapters of one policy share one), or what :func:`train` raises.
    """
    import dataclasses

    from eventvla.config import save_resolved
    from eventvla.episodes import read_episode_infos
    from eventvla.io import is_done, mark_done
    from eventvla.policy import adapter
    if cfg.adapters not in ADAPTERS:
        raise TrainError(f"adapters={cfg.adapters!r}, expected one of {ADAPTERS}")
    if cfg.adapters == "shared":
        return train(cfg)
    if not cfg.lora.enabled or cfg.normalization == "dataset":
        raise TrainError("adapters=per_task trains LoRA adapters of one base in its normalisation: it needs "
                         f"lora.enabled=true and normalization auto|base (got lora.enabled={cfg.lora.enabled}, "
                         f"normalization={cfg.normalization})")
    out = Path(cfg.output_dir)
    finished = _answer_finished(cfg, out)
    if finished is not None:
        return finished
    stage.record(out, _fingerprint(cfg))  # the per-task runs below resume under it
    try:
        tasks = sorted({e.task for e in read_episode_infos(cfg.dataset_dir)})
    except FileNotFoundError as err:
        raise TrainError(f"dataset_dir={cfg.dataset_dir}: {err}") from err
    finals = {}
    for task in tasks:
        only = {**cfg.episodes_by_task, **{other: "none" for other in tasks if other != task}}
        sub = dataclasses.replace(cfg, adapters="shared", output_dir=str(out / "tasks" / task), episodes_by_task=only,
                                  overwrite=False)
        sub_out = Path(sub.output_dir)
        result = sub_out / "final" if is_done(sub_out) else train(sub)
        if not is_done(sub_out):
            return result  # stopped by max_steps_per_run: rerun to continue
        finals[task] = result
    try:
        final = adapter.combine_task_adapters(finals, out / "final")
    except adapter.PolicyCheckpointError as err:
        raise TrainError(str(err)) from err
    save_resolved(cfg, out)
    mark_done(out, {"final": "final", "adapters": list(finals), "steps": cfg.steps, "seed": cfg.seed})
    return final


def train(cfg: TrainConfig) -> Path:
    """Trains (or resumes) and writes ``<output_dir>/final``; returns that directory (or, when stopped
    early by ``max_steps_per_run``, the checkpoint to resume from).

    Raises:
        TrainError: bad dataset, base checkpoint or settings (message names them).
    """
    import torch
    from accelerate import Accelerator, DataLoaderConfiguration
    from tqdm import tqdm

    from eventvla.config import save_resolved, to_dict
    from eventvla.episodes import read_episode_infos
    from eventvla.io import atomic_dir, mark_done
    from eventvla.policy import adapter
    from eventvla.policy.augment import ImageAugment
    from eventvla.policy.auxiliary import build_auxiliary
    from eventvla.policy.data import (
        balanced_by_task,
        batch_for_policy,
        open_dataset,
        policy_stats,
        select_episodes,
        split_heldout,
    )
    from eventvla.tracking import Tracker, start_tracking

    out = Path(cfg.output_dir)
    finished = _answer_finished(cfg, out)
    if finished is not None:
        return finished
    if not cfg.resume:
        (out / RUN_CONFIG).unlink(missing_ok=True)  # starting over: the folder's earlier run is not this one
    _check_settings(cfg)  # before any heavy work
    # recorded after the checks above, so that a refused config leaves nothing that blocks the corrected rerun
    stage.record(out, _fingerprint(cfg))
    accelerator = Accelerator(cpu=cfg.policy.device == "cpu", mixed_precision=cfg.mixed_precision,
                              dataloader_config=DataLoaderConfiguration(use_seedable_sampler=True))
    seed_everything(cfg.seed + accelerator.process_index)

    try:
        selected = select_episodes(cfg.dataset_dir, cfg.episodes, by_task=cfg.episodes_by_task)
        tasks = {e.episode_index: e.task for e in read_episode_infos(cfg.dataset_dir)}
        train_eps, heldout = split_heldout(selected, cfg.heldout_episodes, tasks)
        dataset = open_dataset(cfg.dataset_dir, train_eps, cfg.policy.chunk_size, in_memory=cfg.cache_in_memory)
    except (FileNotFoundError, ValueError) as err:
        raise TrainError(f"dataset_dir={cfg.dataset_dir}: {err}") from err
    stats = policy_stats(dataset, cfg.policy.chunk_size, cfg.policy.use_relative_actions)
    features = dataset.meta.features
    rehearsal = _open_rehearsal(cfg, features)

    handle = _policy_handle(cfg, features, stats, str(accelerator.device))
    if cfg.lora.enabled:
        handle.attach_lora(cfg.lora.r, cfg.lora.alpha, cfg.lora.dropout,
                           cfg.lora.target_modules or adapter.DEFAULT_LORA_TARGETS)
    policy = handle.policy
    if cfg.gradient_checkpointing:
        policy.model.gradient_checkpointing_enable()
    policy.train()
    try:
        aux, aux_off = build_auxiliary(cfg.aux, dataset, handle.feature_shape, seed=cfg.seed)
    except ValueError as err:
        raise TrainError(f"dataset_dir={cfg.dataset_dir}: {err}") from err
    if aux is not None:
        aux.to(accelerator.device).train()
    elif cfg.aux.weight > 0 and accelerator.is_main_process:
        tqdm.write(aux_off)
    params = [p for p in policy.parameters() if p.requires_grad]
    names = [n for n, p in policy.named_parameters() if p.requires_grad]
    if aux is not None:
        params += list(aux.head.parameters())
    o = cfg.optim
    optimizer = torch.optim.AdamW(params, lr=o.lr, betas=(o.beta1, o.beta2), eps=o.eps, weight_decay=o.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(o.warmup_steps, cfg.steps, o.final_lr_ratio))
    items = balanced_by_task(dataset, tasks) if cfg.balance_tasks else dataset
    own_batch = cfg.batch_size - (rehearsal.count if rehearsal is not None else 0)
    loader = torch.utils.data.DataLoader(items, batch_size=own_batch, shuffle=True, drop_last=True,
                                         num_workers=cfg.num_workers,
                                         generator=torch.Generator().manual_seed(cfg.seed))
    if len(loader) == 0:
        raise TrainError(f"dataset_dir={cfg.dataset_dir}: {len(items)} frames < batch_size={cfg.batch_size}")
    model, optimizer, loader, scheduler = accelerator.prepare(policy, optimizer, loader, scheduler)
    aux_model = accelerator.prepare(aux) if aux is not None else None  # DDP syncs the head's gradients too
    augment = ImageAugment(cfg.augment, seed=cfg.seed + accelerator.process_index)

    step, seen = 0, set()
    last = _last_checkpoint(out)
    if cfg.resume and last is not None:
        step, seen = _load_checkpoint(last, policy, names, optimizer, scheduler, aux)
        _truncate_metrics(out / METRICS, step)
    run_info = _run_info(cfg, dataset, items, train_eps, heldout, params, handle, step, rehearsal, aux, aux_off)
    tracker = Tracker()
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        save_resolved(cfg, out)
        job = "finetune" if cfg.lora.enabled or cfg.init_from else "train-base"
        tracker = start_tracking(cfg.wandb, out, to_dict(cfg), job=job)

    bar = tqdm(total=cfg.steps, initial=step, desc=f"{'finetune' if cfg.lora.enabled else 'train'}",
               disable=not accelerator.is_local_main_process, dynamic_ncols=True)
    t0, window_loss, window_aux, window_grad, window_n = time.perf_counter(), 0.0, 0.0, 0.0, 0
    n_cams = len(handle.cameras)
    epoch = step // len(loader)
    stop_at = min(cfg.steps, step + cfg.max_steps_per_run) if cfg.max_steps_per_run else cfg.steps
    while step < stop_at:
        loader.set_epoch(epoch)
        skip = step - epoch * len(loader)
        batches = accelerator.skip_first_batches(loader, skip) if skip else loader
        for raw in batches:
            seen.update(int(e) for e in raw["episode_index"].tolist())
            if rehearsal is not None:
                raw = rehearsal.mix(raw, step)
            batch = handle.preprocess(augment(batch_for_policy(raw, handle.cameras), handle.cameras))
            with accelerator.accumulate(model):
                # the vision tokens are kept (with their graph) only for the auxiliary loss
                capture = adapter.projector_outputs(policy, keep_grad=True) if aux is not None else nullcontext([])
                with capture as captured:
                    loss, _ = model(batch)
                if aux is not None:
                    feats = adapter.camera_features(captured, n_cams, len(raw["episode_index"]))
                    aux_loss = aux_model(feats, raw[cfg.aux.feature])
                    window_aux += float(aux_loss.detach())
                    loss = loss + cfg.aux.weight * aux_loss
                accelerator.backward(loss)
                # the norm before clipping (curves); max_norm inf clips nothing (scale factor exactly 1)
                grad_norm = accelerator.clip_grad_norm_(params, o.grad_clip_norm if o.grad_clip_norm > 0 else math.inf)
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad(set_to_none=True)
            step += 1
            window_loss, window_n = window_loss + float(loss.detach()), window_n + 1
            window_grad += float(grad_norm) if grad_norm is not None else math.nan
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                mean = accelerator.gather(torch.tensor([window_loss / window_n], device=accelerator.device)).mean()
                record = {"step": step, "loss": float(mean), "lr": scheduler.get_last_lr()[0],
                          "grad_norm": round(window_grad / window_n, 6), "elapsed_s": round(time.perf_counter() - t0, 3)}
                if aux is not None:  # "loss" is the total; "aux_loss" the unweighted auxiliary MSE
                    record["aux_loss"] = round(window_aux / window_n, 6)
                bar.set_postfix(loss=f"{record['loss']:.4f}")
                if accelerator.is_main_process:
                    with open(out / METRICS, "a") as f:
                        f.write(json.dumps(record) + "\n")
                    tracker.log({f"train/{k}": v for k, v in record.items() if k not in ("step", "elapsed_s")}, step)
                window_loss, window_aux, window_grad, window_n = 0.0, 0.0, 0.0, 0
            if step % cfg.checkpoint_every == 0 or step == stop_at:
                accelerator.wait_for_everyone()
                if accelerator.is_main_process:
                    _save_checkpoint(out, step, policy, names, optimizer, scheduler, seen, cfg.keep_checkpoints, aux)
            if step >= stop_at:
                break
        epoch += 1
    bar.close()
    tracker.finish()
    accelerator.wait_for_everyone()
    if step < cfg.steps:
        return out / CHECKPOINTS / f"step_{step:08d}"
    final = out / "final"
    if accelerator.is_main_process:
        policy.eval()
        run_info["episodes_seen"] = sorted(seen)
        with atomic_dir(final, overwrite=True) as tmp:
            adapter.save_policy(handle, tmp, extra={"training": run_info})
            save_resolved(cfg, tmp)
        mark_done(out, {"final": "final", "steps": step, "seed": cfg.seed})
    return final


def _check_settings(cfg: TrainConfig) -> None:
    """The settings that can fail before any heavy work: normalisation, LoRA's base, and a base of the
    config's variant and architecture."""
    from eventvla.policy import adapter

    if cfg.normalization not in NORMALIZATION:
        raise TrainError(f"normalization={cfg.normalization!r}, expected one of {NORMALIZATION}")
    if cfg.normalization == "base" and not cfg.init_from:
        raise TrainError("normalization=base needs a base checkpoint: set init_from")
    if cfg.lora.enabled and not (cfg.init_from or cfg.policy.pretrained_dir):
        raise TrainError("lora.enabled needs a base: set init_from (eventvla checkpoint) or policy.pretrained_dir")
    if cfg.init_from:  # fail before any heavy work when the base is of another variant
        try:
            base_meta = adapter.read_metadata(adapter.resolve_checkpoint(cfg.init_from))
        except adapter.PolicyCheckpointError as err:
            raise TrainError(f"init_from={cfg.init_from}: {err}") from err
        if base_meta["variant"] != cfg.policy.variant:
            raise TrainError(f"init_from={cfg.init_from}: checkpoint variant is '{base_meta['variant']}', expected "
                            f"'{cfg.policy.variant}' (policy={cfg.policy.variant}); pick policy={base_meta['variant']}")
        base_pcfg = base_meta.get("policy_config", {})
        for name in ARCHITECTURE_FIELDS:
            ours, theirs = getattr(cfg.policy, name), base_pcfg.get(name, getattr(cfg.policy, name))
            if ours != theirs:
                raise TrainError(f"init_from={cfg.init_from}: the base was trained with policy.{name}={theirs}, "
                                 f"the config says policy.{name}={ours}; the fine-tune keeps the base's "
                                 f"architecture, so set policy.{name}={theirs} (or train a base with {ours})")


def _policy_handle(cfg: TrainConfig, features: dict, stats: dict, device: str):
    """The policy to train: the base of ``init_from`` (in its normalisation or the dataset's), or a new one."""
    from eventvla.policy import adapter

    try:
        if cfg.init_from:
            handle = adapter.load_policy(cfg.init_from, expect_variant=cfg.policy.variant, device=device)
            _check_base_fits(handle, features, cfg)
            mismatch = _feature_mismatch(handle, features)
            if cfg.normalization == "base" and mismatch:
                raise TrainError(f"normalization=base: init_from={cfg.init_from} {mismatch}; use normalization=dataset")
            use_base = cfg.normalization == "base" or (cfg.normalization == "auto" and not mismatch)
            if not use_base:
                handle.set_stats(stats)
            handle.metadata["normalization"] = "base" if use_base else "dataset"
            handle.metadata["base_checkpoint"] = str(adapter.resolve_checkpoint(cfg.init_from).resolve())
        else:
            handle = adapter.build_policy(cfg.policy, features, stats, seed=cfg.seed, device=device)
            handle.metadata["normalization"] = "dataset"
    except (adapter.PolicyCheckpointError, ValueError) as err:
        raise TrainError(str(err)) from err
    return handle


def _run_info(cfg: TrainConfig, dataset, items, train_eps, heldout, params, handle, step: int, rehearsal, aux,
              aux_off) -> dict:
    """The training outcome the checkpoint carries (``eventvla.json``, ``training``), less episodes_seen."""
    return {"dataset_root": str(Path(cfg.dataset_dir).resolve()), "train_episodes": train_eps,
            "heldout_episodes": heldout, "episodes": cfg.episodes,
            "episodes_by_task": dict(cfg.episodes_by_task), "balance_tasks": cfg.balance_tasks,
            "frames": len(dataset), "frames_per_epoch": len(items),
            "trainable_parameters": sum(p.numel() for p in params),
            "total_parameters": handle.num_parameters(), "resumed_from_step": step,
            "normalization": handle.metadata["normalization"], "augment": {"shift_px": cfg.augment.shift_px},
            "rehearsal": ({"dataset_root": str(Path(cfg.rehearsal.dataset_dir).resolve()),
                           "frames_per_batch": rehearsal.count, "frames": len(rehearsal.dataset)}
                          if rehearsal is not None else None),
            "aux": ({"feature": cfg.aux.feature, "weight": cfg.aux.weight, "names": aux.names,
                     "head_parameters": sum(p.numel() for p in aux.head.parameters())}
                    if aux is not None else {"off": aux_off})}


def _fingerprint(cfg: TrainConfig) -> dict:
    """This run (:func:`eventvla.stage.fingerprint`): the config less the resumable fields, the dataset,
    base and rehearsal corpus by what they hold."""
    return stage.fingerprint(cfg, resumable=RESUMABLE_FIELDS, inputs=INPUT_FIELDS)


def _answer_finished(cfg: TrainConfig, out: Path) -> Path | None:
    """What ``output_dir`` already holds means for this run (:func:`eventvla.stage.answer`): ``final`` when
    it is this run, finished (nothing is rewritten); None when training should (re)start or resume.

    Raises:
        TrainError: exit 2, a run of another config (without ``overwrite``).
    """

    from eventvla.config import to_dict

    state = stage.answer(out, _fingerprint(cfg), overwrite=cfg.overwrite, error=TrainError,
                         legacy=stage.legacy_record(to_dict(cfg), RESUMABLE_FIELDS))
    return out / "final" if state == "done" else None


def _open_rehearsal(cfg: TrainConfig, features: dict):
    """The :class:`eventvla.policy.data.Rehearsal` of ``cfg.rehearsal`` (None when off).

    Raises:
        TrainError: a share outside (0, 1), a dataset that cannot be read, or one of other features.
    """
    from eventvla.policy.data import Rehearsal, open_dataset, select_episodes

    r = cfg.rehearsal
    if not r.dataset_dir:
        return None
    if not 0 < r.share < 1:
        raise TrainError(f"rehearsal.share={r.share}: expected a fraction of the batch in (0, 1)")
    count = max(1, round(r.share * cfg.batch_size))
    if count >= cfg.batch_size:
        raise TrainError(f"rehearsal.share={r.share} of batch_size={cfg.batch_size} leaves no frame of dataset_dir")
    try:
        episodes = select_episodes(r.dataset_dir, r.episodes)
        dataset = open_dataset(r.dataset_dir, episodes, cfg.policy.chunk_size, in_memory=cfg.cache_in_memory)
    except (FileNotFoundError, ValueError) as err:
        raise TrainError(f"rehearsal.dataset_dir={r.dataset_dir}: {err}") from err
    theirs = dataset.meta.features
    differ = sorted(k for k in set(features) | set(theirs)
                    if k.startswith(("observation.", "action")) and
                    tuple(features.get(k, {}).get("shape", ())) != tuple(theirs.get(k, {}).get("shape", ())))
    if differ:
        raise TrainError(f"rehearsal.dataset_dir={r.dataset_dir}: features {differ} differ from "
                         f"dataset_dir={cfg.dataset_dir}'s; rehearse a dataset of the same robot and cameras")
    return Rehearsal(dataset, count, cfg.seed)


def _check_base_fits(handle, features: dict, cfg: TrainConfig) -> None:
    """A fine-tune keeps its base's cameras and state/action widths: a dataset of another robot (other camera
    names, other joints) needs a base of its own (train-base on it, or pi05 built for it from policy.pretrained_dir)."""
    from eventvla.keys import image_keys

    cams = sorted(image_keys(features))
    fix = (f"record with the base's camera names and joints, train a base on this dataset (eventvla train-base "
           f"dataset_dir={cfg.dataset_dir}), or start pi05 from its weights (init_from= policy.pretrained_dir=...)")
    if sorted(handle.cameras) != cams:
        raise TrainError(f"init_from={cfg.init_from}: the base sees cameras {list(handle.cameras)}, the dataset "
                         f"{cfg.dataset_dir} has {cams}; {fix}")
    widths = {key: int(features[key]["shape"][0]) for key in (STATE, ACTION)}
    if (handle.state_dim, handle.action_dim) != (widths[STATE], widths[ACTION]):
        raise TrainError(f"init_from={cfg.init_from}: the base's {STATE} / {ACTION} widths are {handle.state_dim} / "
                         f"{handle.action_dim}, the dataset's {widths[STATE]} / {widths[ACTION]}; {fix}")


def _feature_mismatch(handle, features: dict) -> str:
    """Why the base's state/action spaces differ from the dataset's ('' when they match)."""
    base = handle.metadata.get("features", {})
    for key in (STATE, ACTION):
        want, have = features.get(key, {}), base.get(key, {})
        if list(want.get("shape", ())) != list(have.get("shape", ())) or want.get("names") != have.get("names"):
            return (f"has {key} shape {have.get('shape')} names {have.get('names')}, the dataset "
                    f"{want.get('shape')} names {want.get('names')}")
    return ""


def _save_checkpoint(out: Path, step: int, policy, names, optimizer, scheduler, seen, keep: int, aux=None) -> Path:
    from safetensors.torch import save_file

    from eventvla.io import atomic_dir, atomic_write_json

    root = out / CHECKPOINTS
    target = root / f"step_{step:08d}"
    params = dict(policy.named_parameters())
    with atomic_dir(target, overwrite=True) as tmp:
        save_file({n: params[n].detach().cpu().contiguous() for n in names}, str(tmp / "trainable.safetensors"))
        if aux is not None:  # the training-only head: in the resumable checkpoint, never in final/
            save_file({n: p.detach().cpu().contiguous() for n, p in aux.head.state_dict().items()},
                      str(tmp / AUX_HEAD))
        save_training_state(tmp, optimizer, scheduler, {"step": step, "episodes_seen": sorted(seen)})
    atomic_write_json(root / LAST, {"checkpoint": target.name, "step": step})
    for old in sorted(root.glob("step_*"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return target


def _last_checkpoint(out: Path) -> Path | None:
    pointer = out / CHECKPOINTS / LAST
    if not pointer.is_file():
        return None
    path = out / CHECKPOINTS / json.loads(pointer.read_text())["checkpoint"]
    return path if (path / STATE_JSON).is_file() else None


def _load_checkpoint(path: Path, policy, names, optimizer, scheduler, aux=None) -> tuple[int, set]:
    import torch
    from safetensors.torch import load_file


    weights = load_file(str(path / "trainable.safetensors"))
    if sorted(weights) != sorted(names):
        raise TrainError(f"{path}: its trainable parameters do not match this run's (LoRA/variant changed?); "
                        "use a new output_dir or resume=false")
    params = dict(policy.named_parameters())
    with torch.no_grad():
        for n, w in weights.items():
            params[n].copy_(w.to(params[n].device))
    if aux is not None:
        if not (path / AUX_HEAD).is_file():
            raise TrainError(f"{path}: no {AUX_HEAD}, but this run trains an auxiliary head; "
                             "use a new output_dir or resume=false")
        aux.head.load_state_dict(load_file(str(path / AUX_HEAD)))
    counters = load_training_state(path, optimizer, scheduler, error=TrainError)  # safetensors + JSON, no pickle
    return int(counters["step"]), set(counters.get("episodes_seen", []))


def _truncate_metrics(path: Path, step: int) -> None:
    if path.is_file():
        lines = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
        path.write_text("".join(ln + "\n" for ln in lines))
