"""Building a pi05 of any size: the variant swap, lerobot's config for a dataset's features, construction.

lerobot only knows the 4 B stock sizes: the gemma table, SigLIP sizes, projector width and vocabulary are
patched *only while a policy is being constructed*, by :func:`_variant_swap`; a built policy no longer
depends on them. Part of :mod:`eventvla.policy.adapter` (import it from there).

Usage:
    policy = _construct(spec, _lerobot_config(spec, pcfg, features, "cpu"))
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from typing import Any

import lerobot.policies.pi05.modeling_pi05 as _mp
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05 import PI05Config, PI05Policy
from lerobot.utils.constants import ACTION, OBS_STATE

from eventvla.errors import InputError
from eventvla.keys import image_keys
from eventvla.policy.variants import PolicyConfig, VariantSpec


@contextlib.contextmanager
def _variant_swap(spec: VariantSpec) -> Iterator[None]:
    """Makes lerobot build ``spec``'s sizes while the block runs (stock variants: no change).

    lerobot reads its sizes from module globals at construction time, so they are patched there and
    restored afterwards; a built policy no longer depends on them.
    """
    if spec.stock:
        yield
        return
    spec.validate()
    table = {"gemma_2b": _mp.GemmaConfig(**dataclasses.asdict(spec.vlm)),
             "gemma_300m": _mp.GemmaConfig(**dataclasses.asdict(spec.expert))}
    saved = (_mp.get_gemma_config, _mp.PaliGemmaForConditionalGenerationWithPiGemma, _mp.PiGemmaForCausalLM)
    vlm_cls, expert_cls = saved[1], saved[2]

    class _SizedPaliGemma(vlm_cls):
        def __init__(self, config):
            vc, v = config.vision_config, spec.vision
            vc.hidden_size, vc.intermediate_size = v.hidden_size, v.intermediate_size
            vc.num_hidden_layers, vc.num_attention_heads, vc.patch_size = (
                v.num_hidden_layers, v.num_attention_heads, v.patch_size)
            # lerobot hard-codes the projector width 2048; it must equal the VLM width.
            vc.projection_dim = config.projection_dim = config.text_config.hidden_size
            config.text_config.vocab_size = config._vocab_size = spec.vocab_size
            config.image_token_index = spec.vocab_size - 1
            super().__init__(config)

    class _SizedExpert(expert_cls):
        def __init__(self, config, **kwargs):
            config.vocab_size = spec.vocab_size  # the expert's lm_head is unused; keep it small
            super().__init__(config, **kwargs)

    def sized_gemma_config(variant: str):
        return table[variant]

    _mp.get_gemma_config = sized_gemma_config
    _mp.PaliGemmaForConditionalGenerationWithPiGemma = _SizedPaliGemma
    _mp.PiGemmaForCausalLM = _SizedExpert
    try:
        yield
    finally:
        (_mp.get_gemma_config, _mp.PaliGemmaForConditionalGenerationWithPiGemma, _mp.PiGemmaForCausalLM) = saved


def _resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _lerobot_config(spec: VariantSpec, pcfg: PolicyConfig, features: dict[str, Any], device: str) -> PI05Config:
    """The PI05Config for a variant and the dataset's features (``{key: {"shape", "names"}}``)."""
    cams = image_keys(features)
    if not cams or OBS_STATE not in features or ACTION not in features:
        raise ValueError(f"features {sorted(features)}: need observation.images.*, {OBS_STATE} and {ACTION}")

    def chw(shape):  # datasets store (H, W, C)
        shape = tuple(int(s) for s in shape)
        return shape if shape[0] == 3 else (shape[2], shape[0], shape[1])

    inputs = {c: PolicyFeature(type=FeatureType.VISUAL, shape=chw(features[c]["shape"])) for c in sorted(cams)}
    inputs[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=tuple(features[OBS_STATE]["shape"]))
    names = features[ACTION].get("names")
    if isinstance(names, dict):  # lerobot sometimes nests names as {"motors": [...]}
        names = next(iter(names.values()))
    return PI05Config(
        device=device, dtype=torch_dtype(pcfg.dtype), chunk_size=pcfg.chunk_size, n_action_steps=pcfg.chunk_size,
        image_resolution=(pcfg.image_size, pcfg.image_size), tokenizer_max_length=pcfg.tokenizer_max_length,
        num_inference_steps=pcfg.num_inference_steps, use_relative_actions=pcfg.use_relative_actions,
        relative_exclude_joints=["gripper"], action_feature_names=list(names) if names else None,
        input_features=inputs,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=tuple(features[ACTION]["shape"]))},
    )


def torch_dtype(name: str | torch.dtype) -> torch.dtype:
    """``policy.dtype`` (``float32`` or ``bfloat16``, as written in conf/ and eventvla.json) as a torch dtype.

    lerobot 0.7's ``PI05Config.dtype`` is a ``torch.dtype`` (0.6 took the string); eventvla keeps the
    string in its own configs and artifacts (JSON) and converts here, at the lerobot boundary.

    Raises:
        InputError: any other name.
    """
    if isinstance(name, torch.dtype):
        return name
    allowed = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if name not in allowed:
        raise InputError(f"policy.dtype={name!r}: expected one of {sorted(allowed)}")
    return allowed[name]


def _construct(spec: VariantSpec, config: PI05Config, meta: bool = False, empty: bool = False) -> PI05Policy:
    """A PI05Policy of ``spec``'s sizes: randomly initialised, shapes only (``meta``), or with its weights
    allocated but not initialised (``empty``: every weight is loaded right after, see
    ``checkpoints.load_weights``). At the stock sizes on a CPU the random initialisation is most of a 4-minute
    build (``uniform_``/``normal_`` over 4 B floats, and the first touch of 18 GB); a load skips it."""
    if empty:
        from transformers.initialization import no_init_weights

        with no_init_weights():
            return _construct(spec, config, meta=meta)
    with _variant_swap(spec):
        if meta:
            # Shapes only (no memory): counts the real model's parameters on a small machine.
            device, config.device = config.device, "meta"  # PI05Policy moves itself to config.device
            try:
                with torch.device("meta"):
                    return PI05Policy(config)
            finally:
                config.device = device
        if str(config.device).startswith("cuda"):
            with torch.device(config.device):  # initialise on the GPU: 4 B random weights on a CPU take minutes
                return PI05Policy(config)
        return PI05Policy(config)

