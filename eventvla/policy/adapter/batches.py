"""Batches and tokens: normalisation statistics, pi05's processor pair (tokenizer included) and the
pre-processed batch. Part of :mod:`eventvla.policy.adapter` (import it from there).

The pre- and post-processor run in lockstep, batch by batch: relative actions add back the state the
pre-processor saw (:class:`PolicyBatch` keeps it).

Usage:
    pre, post, relative = _make_processors(config, stats, tokenizer_dir)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pi05 import PI05Config
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

#: Stats key of the absolute (robot-unit) action statistics: the label space of normalize_actions.
ABS_ACTION_STATS = "action_absolute"


def stats_to_json(stats: dict[str, dict[str, Any]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v, dtype=np.float64).tolist() for s, v in d.items()} for k, d in stats.items()}


def stats_from_json(raw: dict[str, dict[str, list]]) -> dict[str, dict[str, torch.Tensor]]:
    return {k: {s: torch.tensor(v, dtype=torch.float32) for s, v in d.items()} for k, d in raw.items()}


def _as_tensor_stats(stats: dict | None) -> dict | None:
    if stats is None:
        return None
    return {k: {s: torch.as_tensor(np.asarray(v), dtype=torch.float32) for s, v in d.items()} for k, d in stats.items()}


def _make_processors(config: PI05Config, stats: dict, tokenizer_dir: Path):
    """pi05's processor pair (lerobot's order) pointed at a local tokenizer directory.

    Returns (pre, post, relative_step): the relative step caches the state that the post-processor
    adds back, which is why the two must run in lockstep.
    """
    relative = RelativeActionsProcessorStep(enabled=config.use_relative_actions,
                                            exclude_joints=list(config.relative_exclude_joints),
                                            action_names=config.action_feature_names)
    steps = make_default_policy_processor_steps(config, stats)
    pre, post = make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, relative, steps.normalize,
                     Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
                     TokenizerProcessorStep(tokenizer_name=str(tokenizer_dir), max_length=config.tokenizer_max_length,
                                            padding_side="right", padding="max_length"),
                     steps.to_device],
        output_steps=[steps.unnormalize,
                      AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative),
                      steps.to_cpu])
    return pre, post, relative


@dataclass
class PolicyBatch:
    """A pre-processed batch: the model's inputs plus the raw state the post-processor adds back."""

    inputs: dict[str, Any]
    raw_state: torch.Tensor
    size: int
