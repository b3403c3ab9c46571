"""Which attention kernel a built pi05 runs: lerobot's eager softmax(QK^T)V or PyTorch's fused SDPA.

lerobot's pi05 hard-codes eager attention: ``sample_actions`` and ``denoise_step`` set
``config._attn_implementation = "eager"`` on the VLM's and the expert's configs before every pass, and
the joint training forward calls ``modeling_gemma.eager_attention_forward``. On a CPU, softmax and the
two matmuls are most of a tiny policy's inference time. :func:`use_attention` routes all three passes
through ``torch.nn.functional.scaled_dot_product_attention`` on one built policy, without editing
lerobot and without touching any other policy in the process:

* the joint (prefix + suffix) pass of training: ``PaliGemmaWithExpertModel.forward``'s own
  ``attention_fn`` hook, given lerobot's ``pi_gemma.sdpa_attention_forward``;
* the prefix pass (KV cache) and the flow steps' suffix passes: each Gemma attention module reads
  ``self.config._attn_implementation`` when it runs; it gets a copy of its model's config that says
  ``"sdpa"``, so lerobot's per-call reset of the shared config to ``"eager"`` no longer reaches it.

The SigLIP tower is left as transformers built it. The same masks (pi05's additive 4-D masks) go into
both kernels; in float32 the outputs agree with eager within 1e-5 (``tests/policy/test_attention.py``).
``auto`` picks SDPA in float32 and keeps lerobot's eager numerics in bfloat16 (eager takes its softmax
in float32 there, SDPA would not). Part of :mod:`eventvla.policy.adapter`.

Usage:
    use_attention(handle.policy, "sdpa")   # or "eager" to restore lerobot's own
"""

from __future__ import annotations

import copy
import types

import torch
from lerobot.policies.pi_gemma import sdpa_attention_forward

ATTENTION = ("auto", "eager", "sdpa")


def resolve_attention(name: str, dtype: str) -> str:
    """``policy.attention`` as the kernel it runs: ``auto`` is ``sdpa`` in float32, ``eager`` otherwise.

    Raises:
        ValueError: a name outside :data:`ATTENTION`.
    """
    if name not in ATTENTION:
        raise ValueError(f"policy.attention={name!r}: expected one of {ATTENTION}")
    if name == "auto":
        return "sdpa" if dtype == "float32" else "eager"
    return name


def _joint_sdpa(self_attn, query, key, value, mask, scaling, part):  # noqa: ARG001 (lerobot's hook signature)
    return sdpa_attention_forward(self_attn, query, key, value, mask, scaling)[0]


def _forward_with_sdpa(self, *args, **kwargs):
    kwargs.setdefault("attention_fn", _joint_sdpa)
    return type(self).forward(self, *args, **kwargs)


def _gemma_models(policy: torch.nn.Module):
    pwe = policy.model.paligemma_with_expert
    return pwe, (pwe.paligemma.model.language_model, pwe.gemma_expert.model)


def use_attention(policy: torch.nn.Module, kind: str) -> None:
    """Makes ``policy`` (a lerobot ``PI05Policy``) run ``kind`` (``eager`` or ``sdpa``) attention.

    Idempotent, and ``eager`` undoes ``sdpa``. Only this policy's modules change.
    """
    if kind not in ("eager", "sdpa"):
        raise ValueError(f"attention kind {kind!r}: expected 'eager' or 'sdpa'")
    pwe, models = _gemma_models(policy)
    if kind == "sdpa":
        pwe.forward = types.MethodType(_forward_with_sdpa, pwe)
    else:
        pwe.__dict__.pop("forward", None)
    for model in models:
        for layer in model.layers:
            if kind == "sdpa":
                own = copy.copy(model.config)
                own._attn_implementation = "sdpa"
                layer.self_attn.config = own
            else:
                layer.self_attn.config = model.config


def attention_of(policy: torch.nn.Module) -> str:
    """``sdpa`` or ``eager``: what :func:`use_attention` last set on ``policy`` (``eager`` when never)."""
    pwe, _ = _gemma_models(policy)
    return "sdpa" if "forward" in pwe.__dict__ else "eager"
