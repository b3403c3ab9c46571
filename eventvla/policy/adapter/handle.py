"""The handle: a built pi05 policy with its processors, what the rest of eventvla calls (batches, chunks
with their vision features, RTC guidance, LoRA). Part of :mod:`eventvla.policy.adapter` (import it from
there).

Usage:
    batch = handle.make_batch(frames)
    out = handle.predict_chunk(batch, handle.flow_noise(seeds))   # out.actions, out.features
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import RTCAttentionSchedule
from lerobot.policies.pi05 import PI05Config, PI05Policy
from lerobot.policies.rtc import RTCConfig
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch.nn import functional as F  # noqa: N812

from eventvla.images import to_chw_float
from eventvla.policy.adapter.attention import resolve_attention, use_attention
from eventvla.policy.adapter.batches import ABS_ACTION_STATS, PolicyBatch, _as_tensor_stats, _make_processors
from eventvla.policy.adapter.features import (
    ChunkOutput,
    VisionEncoder,
    camera_features,
    projector,
    projector_outputs,
)
from eventvla.policy.adapter.lora import DEFAULT_LORA_TARGETS, attach_lora
from eventvla.policy.variants import PolicyConfig, VariantSpec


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
        adapters: Task -> peft adapter name of a checkpoint with one LoRA adapter per task (kept as
            PEFT layers; :meth:`use_task` activates one); empty: one set of weights for every task.
    """

    def __init__(self, policy: PI05Policy, spec: VariantSpec, pcfg: PolicyConfig, stats: dict | None,
                 tokenizer_dir: Path | None, metadata: dict | None = None, rtc_config: RTCConfig | None = None):
        self.policy, self.spec, self.pcfg = policy, spec, pcfg
        self.config: PI05Config = policy.config
        use_attention(policy, resolve_attention(pcfg.attention, pcfg.dtype))
        self.stats = stats
        self.tokenizer_dir = Path(tokenizer_dir) if tokenizer_dir else None
        self.metadata = dict(metadata or {})
        self.peft_model = None
        self.adapters: dict[str, str] = {}
        self._rtc_config = rtc_config
        self._rtc_processor = None
        self._processors = None
        self.noise_scale = 1.0

    # -- tasks
    def use_task(self, task: str | None) -> None:
        """Activates the task's LoRA adapter (a checkpoint with one adapter per task); a policy with one
        set of weights serves every task and ignores this.

        Raises:
            ValueError: a per-task policy asked for a task it has no adapter for (or for none).
        """
        if not self.adapters:
            return
        if task not in self.adapters:
            raise ValueError(f"this policy has one LoRA adapter per task ({sorted(self.adapters)}); "
                             f"no adapter for task {task!r}")
        self.peft_model.set_adapter(self.adapters[task])  # on the shared model: an RTC twin sees it too

    @property
    def active_task(self) -> str | None:
        """The task whose adapter is active (None: one set of weights for every task)."""
        if not self.adapters:
            return None
        active = self.peft_model.active_adapter
        return next((t for t, n in self.adapters.items() if n == active), None)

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
        kwargs = {}
        if self._rtc_config is not None:
            kwargs = {"inference_delay": inference_delay, "execution_horizon": execution_horizon,
                      "prev_chunk_left_over": None if prev_chunk_left_over is None else prev_chunk_left_over.to(device)}
        with projector_outputs(policy) as captured, self._rtc_active(), torch.no_grad():
            images, img_masks = policy._preprocess_images(batch.inputs)
            tokens = batch.inputs[OBS_LANGUAGE_TOKENS]
            masks = batch.inputs[OBS_LANGUAGE_ATTENTION_MASK]
            actions_model = policy.model.sample_actions(
                images, img_masks, tokens, masks, noise=None if noise is None else noise.to(device), **kwargs)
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
        return VisionEncoder(paligemma.vision_tower, projector(self.policy),
                             tuple(self.config.image_resolution), tuple(input_size)).to(self.device)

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
        self.peft_model, self.metadata["lora"] = attach_lora(self.policy, r, alpha, dropout, target_modules)
        return sum(p.numel() for p in self.policy.parameters() if p.requires_grad)

    def set_stats(self, stats: dict) -> None:
        """Replaces the normalisation statistics (e.g. a fine-tuning dataset's); processors are rebuilt."""
        self.stats = _as_tensor_stats(stats)
        self._processors = None

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.policy.parameters() if p.requires_grad or not trainable_only)
