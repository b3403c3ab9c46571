"""The one module that talks to lerobot's pi05 and to peft: build, save, load and run a policy.

Everything else in eventvla imports ``eventvla.policy.adapter`` (never its parts) and goes through
:class:`PolicyHandle`. The package is cut along its seams:

* :mod:`.sizes`: building, the variant swap (lerobot only knows the 4 B stock sizes: the gemma table,
  SigLIP sizes, projector width and vocabulary are patched *only while a policy is being constructed*);
* :mod:`.batches`: batches and tokens, the stats and the pre/post processors (called in lockstep, batch
  by batch, because relative actions add back the state the pre-processor saw), the offline tokenizer;
* :mod:`.features`: features and hooks, the vision-feature hook on the projector and the standalone
  encoder of the bundle;
* :mod:`.lora`: LoRA, attaching it and the adapter's half of saving and loading;
* :mod:`.handle`: :class:`PolicyHandle`, what the rest of eventvla calls (with the RTC twin);
* :mod:`.checkpoints`: building and loading, and the self-describing checkpoint directory;
* :mod:`.lerobot_type`: the ``eventvla_pi05`` policy type for lerobot's own tools.

A checkpoint directory written by :func:`save_policy` holds lerobot's files (``config.json`` +
``model.safetensors``, or a PEFT adapter) plus ``eventvla.json`` (variant and sizes, cameras, dims,
kind, provenance), ``stats.json`` (normalisation statistics) and ``tokenizer/``.

Usage:
    policy = load_policy("runs/x/finetune/final")
    batch = policy.make_batch([dataset[i] for i in idx])
    out = policy.predict_chunk(batch, policy.flow_noise(seeds))   # out.actions, out.features
"""

from __future__ import annotations

import logging

from lerobot.policies.pi05 import PI05Config, PI05Policy

from eventvla.policy.adapter.batches import (
    ABS_ACTION_STATS,
    PolicyBatch,
    _as_tensor_stats,
    _make_processors,
    stats_from_json,
    stats_to_json,
)
from eventvla.policy.adapter.checkpoints import (
    FORMAT,
    METADATA_FILE,
    STATS_FILE,
    TOKENIZER_SUBDIR,
    PolicyCheckpointError,
    build_policy,
    combine_task_adapters,
    load_policy,
    read_metadata,
    resolve_checkpoint,
    save_policy,
)
from eventvla.policy.adapter.features import (
    ChunkOutput,
    VisionEncoder,
    camera_features,
    projector,
    projector_outputs,
)
from eventvla.policy.adapter.handle import PolicyHandle
from eventvla.policy.adapter.lerobot_type import (
    LEROBOT_POLICY_TYPE,
    EventvlaPI05Config,
    EventvlaPI05Policy,
    export_lerobot_checkpoint,
    handle_for_lerobot_policy,
)
from eventvla.policy.adapter.lora import BASE_SUBDIR, DEFAULT_LORA_TARGETS
from eventvla.policy.adapter.sizes import _construct, _lerobot_config, _variant_swap, torch_dtype

__all__ = [
    "ABS_ACTION_STATS", "BASE_SUBDIR", "DEFAULT_LORA_TARGETS", "FORMAT", "LEROBOT_POLICY_TYPE", "METADATA_FILE",
    "STATS_FILE", "TOKENIZER_SUBDIR", "ChunkOutput", "EventvlaPI05Config", "EventvlaPI05Policy", "PI05Config",
    "PI05Policy", "PolicyBatch", "PolicyCheckpointError", "PolicyHandle", "VisionEncoder", "build_policy",
    "camera_features", "combine_task_adapters", "export_lerobot_checkpoint", "handle_for_lerobot_policy", "load_policy", "projector",
    "projector_outputs",
    "read_metadata", "resolve_checkpoint", "save_policy", "stats_from_json", "stats_to_json", "torch_dtype",
    # the parts that benchmarks/runtime_bundle_latency.py builds a meta-device pi05 from
    "_as_tensor_stats", "_construct", "_lerobot_config", "_make_processors", "_variant_swap",
]


# transformers' note that pi05's PaliGemma config carries loss_type=None says nothing about the
# user's run (pi05 computes its own flow-matching loss); PEFT's version notice is filtered in
# eventvla/__init__.py, before lerobot imports peft.
class _DropUnusedLossTypeNote(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "was set in the config but it is unrecognized" not in record.getMessage()


logging.getLogger("transformers.modeling_utils").addFilter(_DropUnusedLossTypeNote())
