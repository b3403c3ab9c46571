"""lerobot's own tools (``lerobot-rollout``, ``lerobot-eval``) loading an eventvla policy: the policy type
``eventvla_pi05`` (pi05 that builds the recorded variant sizes), the export of a checkpoint for them,
and a handle around the policy they loaded. Part of :mod:`eventvla.policy.adapter` (import it from
there); lerobot finds ``EventvlaPI05Policy`` beside ``EventvlaPI05Config`` in this one module.

Usage:
    export_lerobot_checkpoint("runs/x/finetune/final", "runs/x/lerobot_policy")
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05 import PI05Config, PI05Policy

from eventvla.policy.adapter.batches import stats_from_json
from eventvla.policy.adapter.checkpoints import (
    STATS_FILE,
    TOKENIZER_SUBDIR,
    PolicyCheckpointError,
    load_policy,
    load_weights,
    read_metadata,
    resolve_checkpoint,
    save_policy,
)
from eventvla.policy.adapter.handle import PolicyHandle
from eventvla.policy.adapter.sizes import _variant_swap
from eventvla.policy.variants import PolicyConfig, VariantSpec, get_variant

#: The policy type under which lerobot's tools (``lerobot-rollout``, ``lerobot-eval``) load an eventvla
#: policy: pi05 that applies the recorded variant sizes before it builds itself.
LEROBOT_POLICY_TYPE = "eventvla_pi05"


@PreTrainedConfig.register_subclass(LEROBOT_POLICY_TYPE)
@dataclass
class EventvlaPI05Config(PI05Config):
    """lerobot's ``PI05Config`` plus the variant sizes (``VariantSpec.to_dict()`` as JSON).

    A stock ``config.json`` names ``gemma_2b``/``gemma_300m`` whatever was trained, so lerobot would
    build the 4 B model from a tiny checkpoint; with this type it builds the recorded sizes. lerobot
    finds the policy class by its naming convention (``<Name>Config`` -> ``<Name>Policy`` in the
    config's module, this one).
    """

    eventvla_variant: str = ""

    def variant_spec(self) -> VariantSpec:
        return VariantSpec.from_dict(json.loads(self.eventvla_variant)) if self.eventvla_variant else get_variant("pi05")


class EventvlaPI05Policy(PI05Policy):
    """``PI05Policy`` built inside the variant swap of its config's sizes (for lerobot's loaders)."""

    config_class = EventvlaPI05Config
    name = LEROBOT_POLICY_TYPE
    # An export is a native lerobot state dict (PI05Policy.save_pretrained): lerobot's base loader, not
    # pi05's openpi converter, which reports a weight it could not load and goes on with random ones.
    use_native_pretrained_loader = True

    def __init__(self, config: EventvlaPI05Config, **kwargs: Any):
        with _variant_swap(config.variant_spec()):
            super().__init__(config, **kwargs)

    @classmethod
    def from_pretrained(cls, *args: Any, **kwargs: Any) -> EventvlaPI05Policy:
        """lerobot's loader, without the random initialisation of weights that are all loaded right after
        (strictly, :meth:`_load_checkpoint`): at the stock sizes on a CPU that initialisation is most of
        a 4-minute build."""
        from transformers.initialization import no_init_weights

        with no_init_weights():
            return super().from_pretrained(*args, **kwargs)

    @classmethod
    def _load_checkpoint(cls, model: Any, checkpoint: Any, map_location: str, strict: bool) -> Any:
        """Every weight from the checkpoint's file, by assignment (never resident twice: a float32 stock
        pi05 is 16.5 GB) and strictly whatever ``strict`` says, since nothing was initialised."""
        from lerobot.policies.pretrained import resolve_safetensors_device
        from safetensors.torch import load_file

        if len(checkpoint.files) != 1:  # not an eventvla export: lerobot's own streaming, strictly
            return super()._load_checkpoint(model, checkpoint, map_location, True)
        path = str(checkpoint.files[0])
        load_weights(model, load_file(path, device=resolve_safetensors_device(map_location)), path)
        return model


def export_lerobot_checkpoint(checkpoint_dir: Path | str, out_dir: Path | str, task: str | None = None) -> Path:
    """Writes a checkpoint that lerobot's own tools load with ``--policy.path=out_dir``.

    A checkpoint with one LoRA adapter per task is exported for one ``task`` (its adapter merged;
    ``eventvla.json["adapter_task"]`` names it and the event engine checks it against
    ``--inference.bundle_task``): lerobot loads one set of weights per policy folder.

    The policy (a LoRA adapter merged into its base) is saved with ``config.json`` of type
    :data:`LEROBOT_POLICY_TYPE` carrying the variant sizes, beside lerobot's processor files, the
    tokenizer and eventvla's ``eventvla.json``/``stats.json`` (read by :func:`handle_for_lerobot_policy`).
    Needs :mod:`eventvla.policy.adapter` imported in the lerobot process (eventvla's plugin does it).

    Raises:
        PolicyCheckpointError: ``checkpoint_dir`` is not an eventvla checkpoint, or it has one adapter
            per task and ``task`` names none of them.
    """
    meta = read_metadata(resolve_checkpoint(checkpoint_dir))
    if meta.get("adapters") and task is None:
        raise PolicyCheckpointError(f"{checkpoint_dir}: one LoRA adapter per task ({sorted(meta['adapters'])}); "
                                    "export it for one task (task=..., --task)")
    handle = load_policy(checkpoint_dir, device="cpu", task=task if meta.get("adapters") else None)
    base = handle.policy.config
    values = {f.name: getattr(base, f.name) for f in dataclasses.fields(base) if f.init}
    config = EventvlaPI05Config(**values, eventvla_variant=json.dumps(handle.spec.to_dict()))
    config.pretrained_path = None
    handle.policy.config = config
    try:
        out = save_policy(handle, out_dir, extra={"lerobot_policy_type": LEROBOT_POLICY_TYPE,
                                                  "exported_from": str(Path(checkpoint_dir).resolve())})
    finally:
        handle.policy.config = base
    return out


def handle_for_lerobot_policy(policy: PI05Policy, checkpoint_dir: Path | str) -> PolicyHandle:
    """A :class:`PolicyHandle` around a policy that lerobot loaded from an eventvla checkpoint.

    Uses the checkpoint's own stats and tokenizer (eventvla's processors, in lockstep), so the same
    weights serve lerobot's engines and eventvla's runtime.

    Raises:
        PolicyCheckpointError: ``checkpoint_dir`` is not an eventvla checkpoint.
    """
    root = resolve_checkpoint(checkpoint_dir)
    meta = read_metadata(root)
    if not isinstance(policy, PI05Policy):
        raise PolicyCheckpointError(f"{root}: lerobot loaded a {type(policy).__name__}, expected a pi05 policy")
    stats = stats_from_json(json.loads((root / STATS_FILE).read_text())) if (root / STATS_FILE).is_file() else None
    tokenizer = root / TOKENIZER_SUBDIR if (root / TOKENIZER_SUBDIR).is_dir() else None
    return PolicyHandle(policy, VariantSpec.from_dict(meta["sizes"]), PolicyConfig(**meta["policy_config"]),
                        stats, tokenizer, meta)
