"""The training spine shared by train-base, finetune and train-decoder: one learning-rate schedule, one
checkpoint format for the resumable state (plain torch; no lerobot). The "same run?" answer to an
output folder is every stage's: :mod:`eventvla.stage`.

A training-state checkpoint is a folder of two files and holds no pickle:

    training_state.safetensors   optimizer tensors (``optimizer.<param>.<key>``) and torch RNG states
    training_state.json          counters (step, ...), optimizer param groups, scheduler state,
                                 python/numpy RNG states

Usage:
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(200, steps, final_ratio=0.1))
    save_training_state(ckpt_dir, opt, sched, {"step": step})
    counters = load_training_state(ckpt_dir, opt, sched)          # restores the RNGs too
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eventvla.errors import InputError

STATE_TENSORS = "training_state.safetensors"
STATE_JSON = "training_state.json"


def warmup_cosine(warmup_steps: int, total_steps: int, final_ratio: float) -> Callable[[int], float]:
    """The multiplier of the peak learning rate at a step: linear warm-up over ``warmup_steps``, then
    cosine decay to ``final_ratio`` at ``total_steps`` (constant after)."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = min((step - warmup_steps) / max(total_steps - warmup_steps, 1), 1.0)
        return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def seed_everything(seed: int) -> None:
    """Seeds python's, numpy's and torch's global RNGs."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    kind, key, pos, has_gauss, gauss = np.random.get_state()
    version, internal, py_gauss = random.getstate()
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        tensors.update({f"rng.cuda.{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
    plain = {"numpy": {"kind": kind, "key": key.tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
                       "gauss": float(gauss)},
             "python": {"version": int(version), "internal": list(internal), "gauss": py_gauss}}
    return tensors, plain


def _set_rng_state(tensors: dict[str, torch.Tensor], plain: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    n = plain["numpy"]
    np.random.set_state((n["kind"], np.asarray(n["key"], dtype=np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = plain["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))


def save_training_state(directory: Path | str, optimizer: torch.optim.Optimizer, scheduler: Any,
                        counters: dict[str, Any]) -> None:
    """Writes the optimizer, scheduler, RNG states and ``counters`` (JSON values) into ``directory``
    (which the caller renames into place: see ``eventvla.io.atomic_dir``)."""
    from safetensors.torch import save_file

    directory = Path(directory)
    opt = optimizer.state_dict()
    tensors, plain = _rng_state()
    scalars: dict[str, dict[str, Any]] = {}
    for index, param_state in opt["state"].items():
        for key, value in param_state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{index}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    save_file(tensors, str(directory / STATE_TENSORS))
    doc = {"counters": counters, "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars},
           "scheduler": scheduler.state_dict() if scheduler is not None else None, "rng": plain}
    (directory / STATE_JSON).write_text(json.dumps(doc) + "\n")


def load_training_state(directory: Path | str, optimizer: torch.optim.Optimizer, scheduler: Any,
                        error: type[InputError] = InputError) -> dict[str, Any]:
    """Restores what :func:`save_training_state` wrote and returns the counters.

    Raises:
        error: a missing or unreadable file (the message names it and how to start over).
    """
    from safetensors.torch import load_file

    directory = Path(directory)
    try:
        tensors = load_file(str(directory / STATE_TENSORS))
        doc = json.loads((directory / STATE_JSON).read_text())
    except Exception as err:  # noqa: BLE001 (safetensors and json raise their own types)
        raise error(f"{directory}: not an eventvla training state ({STATE_TENSORS} + {STATE_JSON}: "
                    f"{str(err).splitlines()[0] if str(err) else type(err).__name__}); resume=false or a new "
                    "output_dir starts over") from err
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optimizer."):
            _, index, key = name.split(".", 2)
            state.setdefault(int(index), {})[key] = value
    for index, extra in doc["optimizer"]["scalars"].items():
        state.setdefault(int(index), {}).update(extra)
    optimizer.load_state_dict({"state": state, "param_groups": doc["optimizer"]["param_groups"]})
    if scheduler is not None and doc["scheduler"] is not None:
        scheduler.load_state_dict(doc["scheduler"])
    _set_rng_state(tensors, doc["rng"])
    return doc["counters"]
