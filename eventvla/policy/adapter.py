"""The one module that talks to lerobot's pi05 and to peft: build, save, load and run a policy.

Everything else in eventvla goes through :class:`PolicyHandle`. The adapter owns the variant swap
(lerobot only knows the 4 B stock sizes: the gemma table, SigLIP sizes, projector width and vocabulary
are patched *only while a policy is being constructed*, by :func:`_variant_swap`), the offline
tokenizer, the pre/post processors (called in lockstep, batch by batch, because relative actions add
back the state the pre-processor saw), the vision-feature hook and the RTC twin.

A checkpoint directory written by :func:`save_policy` holds lerobot's files (``config.json`` +
``model.safetensors``, or a PEFT adapter) plus ``eventvla.json`` (variant and sizes, cameras, dims,
kind, provenance), ``stats.json`` (normalisation statistics) and ``tokenizer/``.

Usage:
    policy = load_policy("runs/x/finetune/final")
    batch = policy.make_batch([dataset[i] for i in idx])
    out = policy.predict_chunk(batch, policy.flow_noise(seeds))   # out.actions, out.features
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lerobot.policies.pi05.modeling_pi05 as _mp
import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig, RTCAttentionSchedule
from lerobot.policies.pi05 import PI05Config, PI05Policy
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.policies.rtc import RTCConfig
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import nn
from torch.nn import functional as F  # noqa: N812

from eventvla.errors import InputError
from eventvla.images import scripted_resize_with_pad, to_chw_float
from eventvla.io import atomic_write_json
from eventvla.keys import image_keys
from eventvla.policy.tokenizer import shipped_tokenizer_dir
from eventvla.policy.variants import PolicyConfig, VariantSpec, get_variant


# transformers' note that pi05's PaliGemma config carries loss_type=None says nothing about the
# user's run (pi05 computes its own flow-matching loss); PEFT's version notice is filtered in
# eventvla/__init__.py, before lerobot imports peft.
class _DropUnusedLossTypeNote(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "was set in the config but it is unrecognized" not in record.getMessage()


logging.getLogger("transformers.modeling_utils").addFilter(_DropUnusedLossTypeNote())

METADATA_FILE = "eventvla.json"
STATS_FILE = "stats.json"
TOKENIZER_SUBDIR = "tokenizer"
BASE_SUBDIR = "base"
FORMAT = "eventvla.policy/1"
#: Stats key of the absolute (robot-unit) action statistics: the label space of normalize_actions.
ABS_ACTION_STATS = "action_absolute"
#: LoRA's default targets: every attention projection of the VLM and the expert, and the action/time
#: projections (lerobot's own default regex misses the time MLP and the VLM).
DEFAULT_LORA_TARGETS = (r"(.*\.(language_model|gemma_expert)\..*\.self_attn\.(q|k|v|o)_proj"
                        r"|.*model\.(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out))")
# Base checkpoints smaller than this are copied into a LoRA output so that it is self-contained.
_COPY_BASE_MAX_BYTES = 256 << 20


class PolicyCheckpointError(InputError):
    """A checkpoint directory that is missing, not eventvla's, or of another variant."""


# ----------------------------------------------------------------------------- the variant swap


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


def _construct(spec: VariantSpec, config: PI05Config, meta: bool = False) -> PI05Policy:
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


# ----------------------------------------------------------------------------- stats and processors


def stats_to_json(stats: dict[str, dict[str, Any]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v, dtype=np.float64).tolist() for s, v in d.items()} for k, d in stats.items()}


def stats_from_json(raw: dict[str, dict[str, list]]) -> dict[str, dict[str, torch.Tensor]]:
    return {k: {s: torch.tensor(v, dtype=torch.float32) for s, v in d.items()} for k, d in raw.items()}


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


# ----------------------------------------------------------------------------- the handle


@dataclass
class PolicyBatch:
    """A pre-processed batch: the model's inputs plus the raw state the post-processor adds back."""

    inputs: dict[str, Any]
    raw_state: torch.Tensor
    size: int


@dataclass
class ChunkOutput:
    """One predicted chunk per batch row.

    Attributes:
        actions: (B, H, action_dim) robot units, absolute (post-processed).
        actions_model: (B, H, max_action_dim) the model's normalised space (RTC's leftover space).
        features: (B, n_cams, tokens, width) vision features of the batch's images, from the same forward.
    """

    actions: torch.Tensor
    actions_model: torch.Tensor
    features: torch.Tensor


def camera_features(captured: Sequence[torch.Tensor], n_cams: int, batch_size: int) -> torch.Tensor:
    """The projector outputs of one forward as (B, n_cams, tokens, width).

    lerobot 0.7 embeds all cameras in one vision call in eval mode (``PI05Pytorch._embed_images``:
    the cameras concatenated camera-major, ``(n_cams * B, tokens, width)``); in training mode, or
    with one camera, the projector runs once per camera with ``(B, tokens, width)``. Both give the
    same layout here.

    Raises:
        RuntimeError: the hook saw neither layout (lerobot changed its image prefix again).
    """
    if len(captured) == 1 and captured[0].shape[0] == n_cams * batch_size:
        one = captured[0]
        return one.reshape(n_cams, batch_size, *one.shape[1:]).transpose(0, 1)
    if len(captured) >= n_cams and all(c.shape[0] == batch_size for c in captured[:n_cams]):
        return torch.stack(list(captured[:n_cams]), dim=1)
    raise RuntimeError(f"vision hook saw {[tuple(c.shape) for c in captured]}; expected one "
                       f"({n_cams}*{batch_size}, tokens, width) call or {n_cams} calls of ({batch_size}, ...)")


class VisionEncoder(nn.Module):
    """Images (B, n_cams, 3, h, w) float [0, 1] -> (B, n_cams, tokens, width) vision features.

    ``h, w`` must be the policy's camera size (``input_size``, the dataset's), as in ``predict_chunk``.

    The same computation as the policy's image prefix up to the projector: resize with padding to the
    policy's resolution, map to [-1, 1], SigLIP, projector. Holds its own copy of the weights.
    """

    def __init__(self, vision_tower: nn.Module, projector: nn.Module, resolution: tuple[int, int],
                 input_size: tuple[int, int]):
        super().__init__()
        self.vision_tower = copy.deepcopy(vision_tower).float().eval().requires_grad_(False)
        self.projector = copy.deepcopy(projector).float().eval().requires_grad_(False)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.input_size = (int(input_size[0]), int(input_size[1]))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, n, c, h, w = images.shape
        x = images.reshape(b * n, c, h, w).float()
        if self.input_size != self.resolution:  # PI05Policy._preprocess_images resizes exactly then
            # scripted, so that a trace of this module keeps the size arithmetic in double precision
            # (traced, 64 / (64 / 56) rounds down to 55 and changes the features)
            x = scripted_resize_with_pad()(x, self.resolution[0], self.resolution[1])
        x = x * 2.0 - 1.0
        feats = self.projector(self.vision_tower(x).last_hidden_state)
        return feats.reshape(b, n, feats.shape[1], feats.shape[2])


class PolicyHandle:
    """A built pi05 policy with its processors: what the rest of eventvla calls.

    Attributes:
        policy: The lerobot ``PI05Policy`` (LoRA layers injected in place when attached).
        spec: The variant's sizes. ``variant``: its name.
        config: The lerobot ``PI05Config``. ``stats``: normalisation statistics (tensors).
        metadata: What ``eventvla.json`` records (kind, base checkpoint, ...).
        noise_scale: Scale of the flow noise that :meth:`flow_noise` draws (an inference setting, not
            saved): 1 = pi05's standard normal (training's and lerobot's sampling); below 1 samples
            nearer the flow's mode, 0 = the deterministic flow from zero noise (every seed gives the
            same chunk).
    """

    def __init__(self, policy: PI05Policy, spec: VariantSpec, pcfg: PolicyConfig, stats: dict | None,
                 tokenizer_dir: Path | None, metadata: dict | None = None, rtc_config: RTCConfig | None = None):
        self.policy, self.spec, self.pcfg = policy, spec, pcfg
        self.config: PI05Config = policy.config
        self.stats = stats
        self.tokenizer_dir = Path(tokenizer_dir) if tokenizer_dir else None
        self.metadata = dict(metadata or {})
        self.peft_model = None
        self._rtc_config = rtc_config
        self._rtc_processor = None
        self._processors = None
        self.noise_scale = 1.0

    # -- description
    @property
    def variant(self) -> str:
        return self.spec.name

    @property
    def chunk_size(self) -> int:
        return int(self.config.chunk_size)

    @property
    def action_dim(self) -> int:
        return int(self.config.output_features[ACTION].shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.config.input_features[OBS_STATE].shape[0])

    @property
    def max_action_dim(self) -> int:
        return int(self.config.max_action_dim)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.config.image_features)

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """(n_cams, tokens, width) of the vision features."""
        tokens = (self.config.image_resolution[0] // self.spec.vision.patch_size) ** 2
        return len(self.cameras), tokens, self.spec.vlm.width

    # -- processors
    def processors(self):
        """(pre, post, relative_step), built on first use from the stats and the tokenizer."""
        if self._processors is None:
            if self.stats is None or self.tokenizer_dir is None:
                raise ValueError("this policy was built without stats or tokenizer: it cannot pre-process")
            self._processors = _make_processors(self.config, self.stats, self.tokenizer_dir)
        return self._processors

    def preprocess(self, batch: dict[str, Any]) -> dict[str, Any]:
        """lerobot's pre-processor on a collated batch (training: includes the action chunk)."""
        return self.processors()[0](batch)

    def make_batch(self, frames: Sequence[dict[str, Any]]) -> PolicyBatch:
        """Collates and pre-processes frames (``LeRobotDataset[i]`` dicts or live observations).

        Each frame needs every camera key (float CHW in [0, 1]; uint8 HWC is converted),
        ``observation.state`` and ``task`` (the instruction string).
        """
        missing = [k for k in (*self.cameras, OBS_STATE, "task") if k not in frames[0]]
        if missing:
            raise KeyError(f"frame lacks {missing} (policy cameras {self.cameras})")
        batch: dict[str, Any] = {c: torch.stack([to_chw_float(f[c]) for f in frames]) for c in self.cameras}
        state = torch.stack([torch.as_tensor(np.asarray(f[OBS_STATE]), dtype=torch.float32) for f in frames])
        batch[OBS_STATE] = state
        batch["task"] = [str(f["task"]) for f in frames]
        return PolicyBatch(inputs=self.preprocess(batch), raw_state=state.clone(), size=len(frames))

    def flow_noise(self, seeds: Sequence[int]) -> torch.Tensor:
        """(B, H, max_action_dim) flow noise, one CPU generator per seed: ``noise_scale`` x standard normal."""
        shape = (self.chunk_size, self.max_action_dim)
        return self.noise_scale * torch.stack([torch.randn(shape, generator=torch.Generator().manual_seed(int(s))) for s in seeds])

    # -- inference
    def predict_chunk(self, batch: PolicyBatch, noise: torch.Tensor | None = None, inference_delay: int | None = None,
                      prev_chunk_left_over: torch.Tensor | None = None,
                      execution_horizon: int | None = None) -> ChunkOutput:
        """One chunk per row, and the vision features of the batch's images from the same forward.

        Args:
            batch: From :meth:`make_batch`.
            noise: (B, H, max_action_dim) from :meth:`flow_noise`; None samples fresh noise.
            inference_delay, prev_chunk_left_over, execution_horizon: RTC guidance (only on the twin
                from :meth:`rtc`); the leftover is in model space *of this batch's state*
                (:meth:`actions_to_model` of the buffered robot-unit actions).
        """
        if self._rtc_config is None and (inference_delay is not None or prev_chunk_left_over is not None):
            raise ValueError("RTC arguments given to a policy without RTC: use policy.rtc(...)")
        policy, device = self.policy, self.device
        policy.eval()
        captured: list[torch.Tensor] = []
        hook = self._projector().register_forward_hook(lambda _m, _i, out: captured.append(out.detach().float()))
        kwargs = {}
        if self._rtc_config is not None:
            kwargs = {"inference_delay": inference_delay, "execution_horizon": execution_horizon,
                      "prev_chunk_left_over": None if prev_chunk_left_over is None else prev_chunk_left_over.to(device)}
        try:
            with self._rtc_active(), torch.no_grad():
                images, img_masks = policy._preprocess_images(batch.inputs)
                tokens = batch.inputs[OBS_LANGUAGE_TOKENS]
                masks = batch.inputs[OBS_LANGUAGE_ATTENTION_MASK]
                actions_model = policy.model.sample_actions(
                    images, img_masks, tokens, masks, noise=None if noise is None else noise.to(device), **kwargs)
        finally:
            hook.remove()
        features = camera_features(captured, len(self.cameras), batch.size)
        actions = self._postprocess(actions_model[:, :, : self.action_dim].float(), batch.raw_state)
        return ChunkOutput(actions=actions, actions_model=actions_model.float().cpu(), features=features.cpu())

    def _postprocess(self, actions_model: torch.Tensor, raw_state: torch.Tensor) -> torch.Tensor:
        _, post, relative = self.processors()
        relative._last_state = raw_state  # lockstep: the state of *this* batch, whatever ran since
        return post(actions_model).float()

    def actions_to_model(self, actions: torch.Tensor, raw_state: torch.Tensor) -> torch.Tensor:
        """Robot-unit absolute actions (B, n, action_dim) -> the model space of a request at ``raw_state``.

        The inverse of the post-processing of :meth:`predict_chunk` for a batch whose raw state is
        ``raw_state`` (B, state_dim): lerobot's relative step (action - state, gripper excluded) and
        normaliser, then zero padding to ``max_action_dim`` as pi05 pads its training targets. RTC's
        leftover must be built with this from the *new* request's state: the old chunk's own
        ``actions_model`` is relative to the state it was predicted at.
        """
        from lerobot.processor import NormalizerProcessorStep, TransitionKey

        pre, _, relative = self.processors()
        normalize = next(step for step in pre.steps if isinstance(step, NormalizerProcessorStep))
        actions = torch.as_tensor(actions, dtype=torch.float32)
        state = torch.as_tensor(raw_state, dtype=torch.float32)
        transition = {TransitionKey.OBSERVATION: {OBS_STATE: state}, TransitionKey.ACTION: actions}
        saved = relative._last_state
        try:
            model = normalize(relative(transition))[TransitionKey.ACTION]
        finally:
            relative._last_state = saved
        return F.pad(model, (0, self.max_action_dim - model.shape[-1]))

    def normalize_actions(self, actions):
        """Robot-unit actions (..., action_dim) -> the dataset-quantile space ([-1, 1] between q01 and q99).

        Uses the absolute action statistics (not the relative ones the model trains on), so the map is
        one fixed affine map per dimension: the space of the event labels. Accepts numpy or torch.
        """
        s = self.stats[ABS_ACTION_STATS]
        q01, q99 = s["q01"], s["q99"]
        if isinstance(actions, np.ndarray):
            q01, q99 = q01.numpy(), q99.numpy()
            return 2.0 * (actions - q01) / np.maximum(q99 - q01, 1e-8) - 1.0
        q01, q99 = q01.to(actions.device), q99.to(actions.device)
        return 2.0 * (actions - q01) / torch.clamp(q99 - q01, min=1e-8) - 1.0

    def vision_encoder(self) -> VisionEncoder:
        """A standalone module computing exactly ``predict_chunk(...).features`` from raw images."""
        paligemma = self.policy.model.paligemma_with_expert.paligemma.model
        input_size = self.config.input_features[self.cameras[0]].shape[1:]
        return VisionEncoder(paligemma.vision_tower, paligemma.multi_modal_projector,
                             tuple(self.config.image_resolution), tuple(input_size)).to(self.device)

    def _projector(self) -> nn.Module:
        return self.policy.model.paligemma_with_expert.paligemma.model.multi_modal_projector

    # -- RTC
    def rtc(self, enabled: bool = True, execution_horizon: int = 10, max_guidance_weight: float = 10.0,
            schedule: str = "LINEAR") -> PolicyHandle:
        """A twin sharing this policy's weights whose predict_chunk runs lerobot's RTC guidance."""
        twin = copy.copy(self)
        twin._rtc_config = RTCConfig(enabled=enabled, execution_horizon=execution_horizon,
                                     max_guidance_weight=max_guidance_weight,
                                     prefix_attention_schedule=RTCAttentionSchedule[schedule.upper()])
        twin._rtc_processor = None
        return twin

    @contextlib.contextmanager
    def _rtc_active(self) -> Iterator[None]:
        if self._rtc_config is None:
            yield
            return
        from lerobot.policies.rtc.modeling_rtc import RTCProcessor

        cfg, model = self.policy.config, self.policy.model
        saved = (cfg.rtc_config, model.rtc_processor, self.policy.rtc_processor)
        if self._rtc_processor is None:
            self._rtc_processor = RTCProcessor(self._rtc_config)
        cfg.rtc_config = self._rtc_config
        model.rtc_processor = self.policy.rtc_processor = self._rtc_processor
        # Guidance needs autograd through the denoiser output, not through the weights.
        grads = [p.requires_grad for p in self.policy.parameters()]
        self.policy.requires_grad_(False)
        try:
            yield
        finally:
            cfg.rtc_config, model.rtc_processor, self.policy.rtc_processor = saved
            for p, g in zip(self.policy.parameters(), grads, strict=True):
                p.requires_grad_(g)

    # -- LoRA
    def attach_lora(self, r: int = 16, alpha: int = 32, dropout: float = 0.0,
                    target_modules: str = DEFAULT_LORA_TARGETS) -> int:
        """Freezes the base and injects LoRA layers (peft); returns the trainable parameter count."""
        from peft import LoraConfig, get_peft_model

        lora = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=target_modules)
        self.peft_model = get_peft_model(self.policy, lora)
        self.metadata["lora"] = {"r": r, "alpha": alpha, "dropout": dropout, "target_modules": target_modules}
        return sum(p.numel() for p in self.policy.parameters() if p.requires_grad)

    def set_stats(self, stats: dict) -> None:
        """Replaces the normalisation statistics (e.g. a fine-tuning dataset's); processors are rebuilt."""
        self.stats = _as_tensor_stats(stats)
        self._processors = None

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.policy.parameters() if p.requires_grad or not trainable_only)


# ----------------------------------------------------------------------------- build, save, load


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
    policy = _construct(spec, config, meta=meta_device)
    if pcfg.pretrained_dir and not meta_device:
        _load_pretrained_pi05(policy, Path(pcfg.pretrained_dir))
    tokenizer = Path(pcfg.tokenizer_dir) if pcfg.tokenizer_dir else None
    if tokenizer is None and not spec.stock:  # the CPU-sized variants share the shipped tokenizer
        tokenizer = shipped_tokenizer_dir()
    if tokenizer is not None and not (tokenizer / "tokenizer_config.json").is_file():
        raise PolicyCheckpointError(f"policy.tokenizer_dir={tokenizer}: no tokenizer_config.json there "
                                    "(expected a local tokenizer directory, e.g. PaliGemma's for pi05)")
    meta = {"kind": "full", "seed": seed, "features": _json_features(features)}
    return PolicyHandle(policy, spec, pcfg, _as_tensor_stats(stats), tokenizer, meta)


def _as_tensor_stats(stats: dict | None) -> dict | None:
    if stats is None:
        return None
    return {k: {s: torch.as_tensor(np.asarray(v), dtype=torch.float32) for s, v in d.items()} for k, d in stats.items()}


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
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing:
        raise PolicyCheckpointError(f"{path}: {len(missing)} weights missing for the pi05 variant, e.g. {missing[:3]}")
    del unexpected  # stock checkpoints carry e.g. the unused lm_head; ignored as lerobot does


def save_policy(handle: PolicyHandle, out_dir: Path | str, extra: dict | None = None) -> Path:
    """Writes a self-describing checkpoint into ``out_dir`` (created; use ``atomic_dir`` around it).

    A LoRA handle writes the PEFT adapter and a copy of (or a reference to) its base checkpoint.
    """
    from eventvla.provenance import git_commit, versions

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {**handle.metadata, **(extra or {})}
    if handle.peft_model is not None:
        handle.peft_model.save_pretrained(str(out))
        # The base is an eventvla checkpoint (copied when small, else referenced) or, for pi05 on
        # stock weights, empty: rebuilt from policy_config.pretrained_dir.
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
                merge_lora: bool = True) -> PolicyHandle:
    """Loads a checkpoint written by :func:`save_policy`, applying its variant's sizes before building.

    ``checkpoint_dir`` may also be a training run directory (its ``final/`` is used).

    Args:
        expect_variant: Fail unless the checkpoint is of this variant.
        device: Overrides the recorded ``policy.device`` (``auto``/``cpu``/``cuda``).
        merge_lora: Merge a LoRA adapter into the base weights (a plain PI05Policy); else keep PEFT layers.

    Raises:
        PolicyCheckpointError: not an eventvla checkpoint, another variant, or weights that do not fit.
    """
    from safetensors.torch import load_model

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
        from peft import PeftModel

        if meta.get("base_checkpoint"):
            base_dir = Path(meta["base_checkpoint"])
            base = load_policy(base_dir if base_dir.is_absolute() else root / base_dir, meta["variant"], device)
        else:
            base = build_policy(pcfg, meta["features"], None, device=device)
        peft_model = PeftModel.from_pretrained(base.policy, str(root))
        policy = peft_model.merge_and_unload() if merge_lora else peft_model.base_model.model
        handle = PolicyHandle(policy, base.spec, pcfg, stats or base.stats, tokenizer or base.tokenizer_dir, meta)
        handle.peft_model = None if merge_lora else peft_model
        handle.policy.eval()
        return handle
    spec = VariantSpec.from_dict(meta["sizes"])
    config = PI05Config.from_pretrained(str(root))
    config.device = _resolve_device(device or pcfg.device)
    policy = _construct(spec, config)
    try:
        load_model(policy, str(root / "model.safetensors"), strict=True, device=config.device)
    except RuntimeError as err:
        raise PolicyCheckpointError(f"{root}/model.safetensors does not fit variant {spec.name!r} "
                                    f"(sizes {spec.vlm}): {str(err)[:400]}") from err
    policy.eval()
    return PolicyHandle(policy, spec, pcfg, stats, tokenizer, meta)


# ----------------------------------------------------------------------------- lerobot's own tools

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

    def __init__(self, config: EventvlaPI05Config, **kwargs: Any):
        with _variant_swap(config.variant_spec()):
            super().__init__(config, **kwargs)


def export_lerobot_checkpoint(checkpoint_dir: Path | str, out_dir: Path | str) -> Path:
    """Writes a checkpoint that lerobot's own tools load with ``--policy.path=out_dir``.

    The policy (a LoRA adapter merged into its base) is saved with ``config.json`` of type
    :data:`LEROBOT_POLICY_TYPE` carrying the variant sizes, beside lerobot's processor files, the
    tokenizer and eventvla's ``eventvla.json``/``stats.json`` (read by :func:`handle_for_lerobot_policy`).
    Needs :mod:`eventvla.policy.adapter` imported in the lerobot process (eventvla's plugin does it).

    Raises:
        PolicyCheckpointError: ``checkpoint_dir`` is not an eventvla checkpoint.
    """
    handle = load_policy(checkpoint_dir, device="cpu")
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
