"""Building and loading, and saving: a policy of a named variant for a dataset's features, and the
self-describing checkpoint directory. Part of :mod:`eventvla.policy.adapter` (import it from there).

A checkpoint directory written by :func:`save_policy` holds lerobot's files (``config.json`` +
``model.safetensors``, or a PEFT adapter) plus ``eventvla.json`` (variant and sizes, cameras, dims,
kind, provenance), ``stats.json`` (normalisation statistics) and ``tokenizer/``.

Usage:
    save_policy(build_policy(PolicyConfig(variant="tiny"), features, stats), "runs/x/policy")
    handle = load_policy("runs/x/policy", expect_variant="tiny")
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import torch
from lerobot.policies.pi05 import PI05Config, PI05Policy
from lerobot.utils.constants import ACTION, OBS_STATE

from eventvla.errors import InputError
from eventvla.io import atomic_write_json
from eventvla.keys import image_keys
from eventvla.policy.adapter.batches import _as_tensor_stats, stats_from_json, stats_to_json
from eventvla.policy.adapter.handle import PolicyHandle
from eventvla.policy.adapter.lora import BASE_SUBDIR, load_lora, load_named_adapter, save_lora
from eventvla.policy.adapter.sizes import _construct, _lerobot_config, _resolve_device
from eventvla.policy.tokenizer import shipped_tokenizer_dir
from eventvla.policy.variants import PolicyConfig, VariantSpec, get_variant

METADATA_FILE = "eventvla.json"
STATS_FILE = "stats.json"
TOKENIZER_SUBDIR = "tokenizer"
FORMAT = "eventvla.policy/1"


class PolicyCheckpointError(InputError):
    """A checkpoint directory that is missing, not eventvla's, or of another variant."""


def build_policy(pcfg: PolicyConfig, features: dict[str, Any], stats: dict | None = None, seed: int = 0,
                 device: str | None = None) -> PolicyHandle:
    """Builds a policy of ``pcfg.variant`` for a dataset's features.

    ``tiny`` (and ``pi05`` without ``pretrained_dir``) get random weights seeded by ``seed``; ``pi05``
    with ``pretrained_dir`` loads lerobot pi05 weights from that local directory. ``device="meta"``
    builds shapes only (parameter counting).

    Args:
        features: Dataset features ``{key: {"shape": ..., "names": ...}}`` (``LeRobotDataset.meta.features``).
        stats: Normalisation statistics ``{key: {"q01": ..., ...}}`` incl. :data:`ABS_ACTION_STATS`.
    """
    spec = get_variant(pcfg.variant)
    meta_device = device == "meta"
    config = _lerobot_config(spec, pcfg, features, "cpu" if meta_device else device or _resolve_device(pcfg.device))
    torch.manual_seed(seed)
    pretrained = bool(pcfg.pretrained_dir) and not meta_device
    policy = _construct(spec, config, meta=meta_device, empty=pretrained)  # loaded weights need no init
    if pretrained:
        _load_pretrained_pi05(policy, Path(pcfg.pretrained_dir))
    tokenizer = Path(pcfg.tokenizer_dir) if pcfg.tokenizer_dir else None
    if tokenizer is None and not spec.stock:  # the CPU-sized variants share the shipped tokenizer
        tokenizer = shipped_tokenizer_dir()
    if tokenizer is not None and not (tokenizer / "tokenizer_config.json").is_file():
        raise PolicyCheckpointError(f"policy.tokenizer_dir={tokenizer}: no tokenizer_config.json there "
                                    "(expected a local tokenizer directory, e.g. PaliGemma's for pi05)")
    meta = {"kind": "full", "seed": seed, "features": _json_features(features)}
    return PolicyHandle(policy, spec, pcfg, _as_tensor_stats(stats), tokenizer, meta)


def _json_features(features: dict[str, Any]) -> dict[str, Any]:
    keep = [*image_keys(features), *(k for k in features if k in (OBS_STATE, ACTION))]
    return {k: {"shape": [int(x) for x in features[k]["shape"]], "names": features[k].get("names")} for k in keep}


def resolve_checkpoint(path: Path | str) -> Path:
    """A policy checkpoint directory, or a training run directory holding one in ``final/``."""
    path = Path(path)
    if not (path / METADATA_FILE).is_file() and (path / "final" / METADATA_FILE).is_file():
        return path / "final"
    return path


def _load_pretrained_pi05(policy: PI05Policy, directory: Path) -> None:
    from safetensors.torch import load_file

    path = directory / "model.safetensors"
    if not path.is_file():
        raise PolicyCheckpointError(f"policy.pretrained_dir={directory}: no model.safetensors (a local lerobot "
                                    "pi05 checkpoint, e.g. lerobot/pi05_base downloaded beforehand)")
    fixed = policy._fix_pytorch_state_dict_keys(load_file(str(path)), policy.config)
    state = {k if k.startswith("model.") else f"model.{k}": v for k, v in fixed.items()}
    del fixed
    # unexpected keys (e.g. the unused lm_head of stock checkpoints) are ignored, as lerobot does
    load_weights(policy, state, str(path), allow_unexpected=True)


def load_weights(policy: torch.nn.Module, state: dict[str, torch.Tensor], source: str,
                 allow_unexpected: bool = False) -> None:
    """Puts ``state`` into ``policy`` by assignment, so that a loaded checkpoint is never resident twice (a
    4 B float32 pi05, 16.5 GB, loads on a 24 GB machine); every weight keeps the dtype and device the
    policy gave it. The policy's own load hooks run (they rename older lerobot keys). Strict: the policy
    was built without initialising its weights (``_construct(empty=True)``).

    Raises:
        PolicyCheckpointError: a weight of the policy missing from ``state``, one of another shape, or
            (unless ``allow_unexpected``) one the policy does not have; the message starts with ``source``.
    """
    placed = {n: (t.dtype, t.device) for n, t in [*policy.named_parameters(), *policy.named_buffers()]}
    try:
        result = policy.load_state_dict(state, strict=False, assign=True)
    except RuntimeError as err:  # shape mismatches raise even when not strict
        raise PolicyCheckpointError(f"{source}: {str(err)[:600]}") from err
    if result.missing_keys:
        raise PolicyCheckpointError(f"{source}: {len(result.missing_keys)} weights missing for this policy, e.g. "
                                    f"{result.missing_keys[:3]}")
    if result.unexpected_keys and not allow_unexpected:
        raise PolicyCheckpointError(f"{source}: {len(result.unexpected_keys)} weights the policy does not have, "
                                    f"e.g. {result.unexpected_keys[:3]}")
    with torch.no_grad():
        for name, tensor in [*policy.named_parameters(), *policy.named_buffers()]:
            dtype, device = placed.get(name, (tensor.dtype, tensor.device))
            if (tensor.dtype, tensor.device) != (dtype, device):
                tensor.data = tensor.data.to(dtype=dtype, device=device)


def save_policy(handle: PolicyHandle, out_dir: Path | str, extra: dict | None = None) -> Path:
    """Writes a self-describing checkpoint into ``out_dir`` (created; use ``atomic_dir`` around it).

    A LoRA handle writes the PEFT adapter and a copy of (or a reference to) its base checkpoint.
    """
    from eventvla.provenance import git_commit, versions

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {**handle.metadata, **(extra or {})}
    if handle.peft_model is not None:
        save_lora(handle.peft_model, out, meta)
    else:
        handle.policy.save_pretrained(str(out))
        meta["kind"] = "full"
    if handle.stats is not None:
        atomic_write_json(out / STATS_FILE, stats_to_json(handle.stats))
        pre, post, _ = handle.processors()
        # lerobot's own processor files, for lerobot tools. Since 0.7 its tokenizer step saves the
        # tokenizer it loaded into <out>/tokenizer/ (re-serialised, with its own additions to
        # tokenizer_config.json) and names it relatively; the copy below then puts the adapter's
        # files back, byte for byte, under the same name, so both readers share one directory.
        pre.save_pretrained(str(out))
        post.save_pretrained(str(out))
    if handle.tokenizer_dir is not None:
        target = out / TOKENIZER_SUBDIR
        if target.resolve() != handle.tokenizer_dir.resolve():
            shutil.copytree(handle.tokenizer_dir, target, dirs_exist_ok=True)
    meta.update({
        "format": FORMAT, "variant": handle.variant, "sizes": handle.spec.to_dict(),
        "policy_config": dataclasses.asdict(handle.pcfg), "cameras": list(handle.cameras),
        "state_dim": handle.state_dim, "action_dim": handle.action_dim, "chunk_size": handle.chunk_size,
        "max_action_dim": handle.max_action_dim, "feature_shape": list(handle.feature_shape),
        "image_resolution": list(handle.config.image_resolution),
        "num_parameters": handle.num_parameters(), "versions": versions(), "git": git_commit(),
    })
    atomic_write_json(out / METADATA_FILE, meta)
    return out


def read_metadata(checkpoint_dir: Path | str) -> dict:
    """The ``eventvla.json`` of a checkpoint.

    Raises:
        PolicyCheckpointError: no such directory, or not written by eventvla.
    """
    path = Path(checkpoint_dir) / METADATA_FILE
    if not path.is_file():
        raise PolicyCheckpointError(
            f"{path}: missing. {checkpoint_dir} is not an eventvla policy checkpoint (lerobot's config.json "
            "names the stock 4 B sizes whatever was trained; use `eventvla train-base` / `finetune` outputs, "
            "or policy.pretrained_dir for a stock pi05 checkpoint)")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT:
        raise PolicyCheckpointError(f"{path}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_policy(checkpoint_dir: Path | str, expect_variant: str | None = None, device: str | None = None,
                merge_lora: bool = True, task: str | None = None) -> PolicyHandle:
    """Loads a checkpoint written by :func:`save_policy`, applying its variant's sizes before building.

    ``checkpoint_dir`` may also be a training run directory (its ``final/`` is used).

    Args:
        expect_variant: Fail unless the checkpoint is of this variant.
        device: Overrides the recorded ``policy.device`` (``auto``/``cpu``/``cuda``).
        merge_lora: Merge a LoRA adapter into the base weights (a plain PI05Policy); else keep PEFT layers.
            A checkpoint with one adapter per task (``eventvla.json["adapters"]``) keeps them all as
            PEFT layers (``PolicyHandle.use_task`` picks one), unless ``task`` is given.
        task: With a per-task checkpoint, load only this task's adapter (merged when ``merge_lora``):
            one set of weights, as a single-adapter checkpoint loads.

    Raises:
        PolicyCheckpointError: not an eventvla checkpoint, another variant, or weights that do not fit.
    """
    from safetensors.torch import load_file

    root = resolve_checkpoint(checkpoint_dir)
    meta = read_metadata(root)
    if expect_variant is not None and meta["variant"] != expect_variant:
        raise PolicyCheckpointError(f"{root}: checkpoint variant is '{meta['variant']}', expected '{expect_variant}' "
                                    f"(sizes {meta['sizes']['vlm']}); load it with policy={meta['variant']}")
    if meta["variant"] != meta["sizes"]["name"]:
        raise PolicyCheckpointError(f"{root}/{METADATA_FILE}: variant {meta['variant']!r} but sizes of {meta['sizes']['name']!r}")
    stats = stats_from_json(json.loads((root / STATS_FILE).read_text())) if (root / STATS_FILE).is_file() else None
    tokenizer = root / TOKENIZER_SUBDIR if (root / TOKENIZER_SUBDIR).is_dir() else None
    pcfg = PolicyConfig(**meta["policy_config"])
    if meta["kind"] == "lora":
        if meta.get("base_checkpoint"):
            base_dir = Path(meta["base_checkpoint"])
            base = load_policy(base_dir if base_dir.is_absolute() else root / base_dir, meta["variant"], device)
        else:
            base = build_policy(pcfg, meta["features"], None, device=device)
        adapters = dict(meta.get("adapters") or {})
        if task is not None and adapters and task not in adapters:
            raise PolicyCheckpointError(f"{root}: no LoRA adapter for task {task!r} (this checkpoint has one per "
                                        f"task: {sorted(adapters)})")
        one = task if adapters and task is not None else None
        policy, peft_model = load_lora(base.policy, root, merge_lora, adapters,
                                       merge_task=one if merge_lora else None)
        if one is not None:  # one task's weights: what a single-adapter checkpoint of that task would be
            meta = {k: v for k, v in meta.items() if k != "adapters"}
            meta["adapter_task"] = one
            adapters = {one: adapters[one]} if not merge_lora else {}
        handle = PolicyHandle(policy, base.spec, pcfg, stats or base.stats, tokenizer or base.tokenizer_dir, meta)
        handle.peft_model = peft_model
        handle.adapters = adapters if peft_model is not None else {}
        handle.policy.eval()
        return handle
    spec = VariantSpec.from_dict(meta["sizes"])
    config = PI05Config.from_pretrained(str(root))
    config.device = _resolve_device(device or pcfg.device)
    policy = _construct(spec, config, empty=True)
    weights = root / "model.safetensors"
    load_weights(policy, load_file(str(weights), device=str(config.device)),
                 f"{weights} does not fit variant {spec.name!r} (sizes {spec.vlm})")
    policy.eval()
    return PolicyHandle(policy, spec, pcfg, stats, tokenizer, meta)


def combine_task_adapters(checkpoints: dict[str, Path | str], out_dir: Path | str) -> Path:
    """One checkpoint holding each task's LoRA adapter under the task's name (peft's named adapters), from
    single-adapter fine-tunes of one base: ``eventvla.json["adapters"]`` maps task -> adapter,
    ``training["per_task"]`` keeps each fine-tune's record. ``load_policy`` of it serves every task
    (``PolicyHandle.use_task``).

    Raises:
        PolicyCheckpointError: a checkpoint that is not a LoRA fine-tune, task names peft cannot use,
            or fine-tunes of other bases, variants or normalisation statistics (one policy has one).
    """
    import hashlib
    import re

    from eventvla.io import atomic_dir

    roots = {task: resolve_checkpoint(path) for task, path in checkpoints.items()}
    if not roots:
        raise PolicyCheckpointError("combine_task_adapters: no checkpoints")
    metas = {task: read_metadata(root) for task, root in roots.items()}

    def digest(root: Path, name: str) -> str:
        path = root / name
        return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""

    first = next(iter(roots))
    for task, meta in metas.items():
        root = roots[task]
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", task):
            raise PolicyCheckpointError(f"task {task!r}: an adapter name must be an identifier (letters, digits, _)")
        if meta["kind"] != "lora" or meta.get("adapters") or meta.get("base_checkpoint") != BASE_SUBDIR:
            raise PolicyCheckpointError(f"{root}: expected a single-adapter LoRA fine-tune with its base copied "
                                        f"(kind {meta['kind']!r}, base {meta.get('base_checkpoint')!r})")
        for name in (f"{BASE_SUBDIR}/model.safetensors", STATS_FILE):
            if digest(root, name) != digest(roots[first], name):
                raise PolicyCheckpointError(f"{root}/{name} differs from {roots[first]}/{name}: the task adapters of "
                                            "one policy need one base and one normalisation (normalization=base)")
    from peft import PeftModel

    base = load_policy(roots[first] / BASE_SUBDIR, metas[first]["variant"], device="cpu")
    peft_model = PeftModel.from_pretrained(base.policy, str(roots[first]), adapter_name=first)
    for task, root in list(roots.items())[1:]:
        load_named_adapter(peft_model, root, task)
    meta = {k: v for k, v in metas[first].items() if k not in ("training", "base_checkpoint")}
    meta["adapters"] = {task: task for task in roots}
    meta["training"] = {"per_task": {task: m.get("training", {}) for task, m in metas.items()}}
    meta["base_checkpoint"] = str((roots[first] / BASE_SUBDIR).resolve())
    stats = stats_from_json(json.loads((roots[first] / STATS_FILE).read_text()))
    handle = PolicyHandle(peft_model.base_model.model, base.spec, PolicyConfig(**metas[first]["policy_config"]),
                          stats, roots[first] / TOKENIZER_SUBDIR, meta)
    handle.peft_model = peft_model
    with atomic_dir(Path(out_dir), overwrite=True) as tmp:
        save_policy(handle, tmp)
    return Path(out_dir)
