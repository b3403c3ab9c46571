"""LoRA: the adapter's default targets, attaching it (peft), and the LoRA half of saving and loading a
checkpoint (the PEFT adapter beside a copy of, or a reference to, its base). Part of
:mod:`eventvla.policy.adapter` (import it from there).

Usage:
    peft_model, record = attach_lora(policy, r=16, alpha=32)
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from lerobot.policies.pi05 import PI05Policy

#: LoRA's default targets: every attention projection of the VLM and the expert, and the action/time
#: projections (lerobot's own default regex misses the time MLP and the VLM).
DEFAULT_LORA_TARGETS = (r"(.*\.(language_model|gemma_expert)\..*\.self_attn\.(q|k|v|o)_proj"
                        r"|.*model\.(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out))")
# Base checkpoints smaller than this are copied into a LoRA output so that it is self-contained.
_COPY_BASE_MAX_BYTES = 256 << 20
BASE_SUBDIR = "base"


def attach_lora(policy: PI05Policy, r: int = 16, alpha: int = 32, dropout: float = 0.0,
                target_modules: str = DEFAULT_LORA_TARGETS) -> tuple[Any, dict[str, Any]]:
    """Freezes ``policy`` and injects LoRA layers in place; returns the PEFT model and its record."""
    from peft import LoraConfig, get_peft_model

    lora = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=target_modules)
    record = {"r": r, "alpha": alpha, "dropout": dropout, "target_modules": target_modules}
    return get_peft_model(policy, lora), record


def save_lora(peft_model: Any, out: Path, meta: dict[str, Any]) -> None:
    """Writes the PEFT adapter into ``out`` and records its base in ``meta`` (updated in place).

    The base is an eventvla checkpoint (copied when small, else referenced) or, for pi05 on stock
    weights, empty: rebuilt from ``policy_config.pretrained_dir``.
    """
    peft_model.save_pretrained(str(out))
    base = meta.get("base_checkpoint") or ""
    if base:
        base = Path(base)
        size = sum(p.stat().st_size for p in base.rglob("*") if p.is_file())
        if size <= _COPY_BASE_MAX_BYTES:
            shutil.copytree(base, out / BASE_SUBDIR)
            meta["base_checkpoint"] = BASE_SUBDIR
        else:
            meta["base_checkpoint"] = str(base.resolve())
    meta["kind"] = "lora"


def load_lora(base_policy: PI05Policy, root: Path, merge: bool, adapters: dict[str, str] | None = None,
              merge_task: str | None = None) -> tuple[PI05Policy, Any]:
    """The adapter in ``root`` on ``base_policy``: merged into plain weights (``merge``), or kept as PEFT
    layers. Returns the policy and the PEFT model (None when merged).

    With ``adapters`` (task -> adapter name; each in ``root/<name>/``, as peft saves named adapters)
    every adapter is loaded by name and kept as PEFT layers, unless ``merge_task`` names the one task
    whose adapter is merged into plain weights (the others dropped)."""
    from peft import PeftModel

    if not adapters:
        peft_model = PeftModel.from_pretrained(base_policy, str(root))
        if merge:
            return peft_model.merge_and_unload(), None
        return peft_model.base_model.model, peft_model
    names = list(adapters.values()) if merge_task is None else [adapters[merge_task]]
    peft_model = PeftModel.from_pretrained(base_policy, str(root / names[0]), adapter_name=names[0])
    for name in names[1:]:
        load_named_adapter(peft_model, root / name, name)
    if merge_task is not None:
        return peft_model.merge_and_unload(adapter_names=names), None
    peft_model.set_adapter(names[0])
    return peft_model.base_model.model, peft_model


def load_named_adapter(peft_model: Any, path: Path | str, name: str) -> None:
    """``peft_model.load_adapter(path, adapter_name=name)``. peft 0.22 then warns that the *other* adapters'
    keys are missing from this adapter's file (it checks the whole model's LoRA keys); that warning is
    dropped, any other (this adapter's own keys missing) is passed on."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        peft_model.load_adapter(str(path), adapter_name=name)
    for w in caught:
        text = str(w.message)
        if text.startswith("Found missing adapter keys") and f".{name}." not in text:
            continue
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
