"""``eventvla export``: the fine-tuned policy's vision encoder, the event decoder and the calibrated
thresholds as one TorchScript deployment bundle (format: :mod:`eventvla.runtime.bundle`).

This is the training side of the bundle: it loads the policy (lerobot, through the adapter) and the
decoder, scripts the estimator, checks it against the Python modules and writes the folder
atomically. The runtime reads the result with torch alone.

The parameters that the thresholds were calibrated with (H, d, the estimator rate, the consecutive
count; recorded in ``thresholds.json``) travel into ``bundle.json``; an export config that disagrees
with them is an error naming both values. ``bundle.json["scheduler_presets"]`` records every preset
of ``conf/scheduler/`` so that a deployment picks RTC or a fixed gap without ``conf/``.

Usage:
    export_bundle(ExportConfig(policy_dir="runs/sim/finetune/final", decoder_dir="runs/sim/decoder",
                               thresholds="runs/sim/thresholds.json", output_dir="runs/sim/bundle"))
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from eventvla import stage
from eventvla.images import resize_with_pad
from eventvla.runtime.bundle import BUNDLE_JSON, FORMAT, FORMAT_VERSION, PARTS, THRESHOLDS_JSON, BundleError
from eventvla.runtime.schedulers import SchedulerConfig, scheduler_params


@dataclass(frozen=True)
class ExportConfig:
    """``eventvla export`` (``conf/export.yaml``).

    Attributes:
        run_dir: Pipeline run folder; the paths below default to its standard layout.
        policy_dir: Fine-tuned policy checkpoint (``eventvla finetune`` output).
        decoder_dir: Trained decoder (``eventvla train-decoder`` output).
        thresholds: ``thresholds.json`` from ``eventvla calibrate``.
        output_dir: The bundle folder to write.
        scheduler: Scheduler parameters recorded in the bundle (``conf/scheduler/*.yaml``).
        device: Device the modules are traced on (``cpu`` loads anywhere; ``cuda`` bakes the device).
        dtype: ``float32`` or ``bfloat16`` (vision encoder traced under autocast; decoder stays fp32).
        verify_batch: Random images scored by the bundle and by the Python modules after export.
        verify_atol: Largest allowed |bundle - python| score difference (float32 only).
        seed: Seed of the verification images.
        overwrite: Replace an existing bundle.
    """

    run_dir: str = "runs/sim"
    policy_dir: str = "${run_dir}/finetune/final"
    decoder_dir: str = "${run_dir}/decoder"
    thresholds: str = "${run_dir}/thresholds.json"
    output_dir: str = "${run_dir}/bundle"
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    device: str = "cpu"
    dtype: str = "float32"
    verify_batch: int = 2
    verify_atol: float = 1e-5
    seed: int = 0
    overwrite: bool = False


# ----------------------------------------------------------------------------- scripted modules


class VisionModule(nn.Module):
    """Camera images -> policy vision features: the scripted resize, then the traced encoder.

    Args:
        encoder: ``policy.vision_encoder()`` traced at the policy's resolution (so that its own
            resize branch is not taken).
        n_cams, image_hw: Camera count and image size the bundle accepts (checked).
        resolution: The policy's input resolution.
    """

    def __init__(self, encoder: nn.Module, n_cams: int, image_hw: tuple[int, int], resolution: tuple[int, int]):
        super().__init__()
        self.encoder = encoder
        self.n_cams = n_cams
        self.image_h, self.image_w = int(image_hw[0]), int(image_hw[1])
        self.res_h, self.res_w = int(resolution[0]), int(resolution[1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        expected = "(B, " + str(self.n_cams) + ", 3, " + str(self.image_h) + ", " + str(self.image_w) + ")"
        if images.dim() != 5 or images.shape[1] != self.n_cams or images.shape[2] != 3 \
                or images.shape[3] != self.image_h or images.shape[4] != self.image_w:
            raise ValueError("estimator images: got shape " + str(list(images.shape)) + ", expected " + expected
                             + " (batch, cameras in bundle.json order, RGB, height, width)")
        if not images.is_floating_point():
            kind = "uint8" if images.dtype == torch.uint8 else "an integer or bool dtype"
            raise ValueError("estimator images: got dtype " + kind + ", expected float in [0, 1] "
                             "(divide uint8 images by 255)")
        if images.numel() > 0:
            lo, hi = float(images.min()), float(images.max())
            if lo < -1e-3 or hi > 1.0 + 1e-3:
                raise ValueError("estimator images: values in [" + str(lo) + ", " + str(hi) + "], expected [0, 1] "
                                 "(uint8 images divided by 255)")
        b = images.shape[0]
        x = images.float().reshape(b * self.n_cams, 3, self.image_h, self.image_w)
        if self.image_h != self.res_h or self.image_w != self.res_w:
            x = resize_with_pad(x, self.res_h, self.res_w)
        x = x.reshape(b, self.n_cams, 3, self.res_h, self.res_w)
        return self.encoder(x).float()


class EstimatorModule(nn.Module):
    """The event estimator: ``forward(anchor_features, current_images) -> (B,) score`` (the learned
    decoder), and the training-free ``feature_distance(anchor_features, current_images, camera_weights)``
    on the same vision encoder (:mod:`eventvla.events.featdist`; the weights are a task's cameras,
    ``bundle.json["featdist"]``)."""

    def __init__(self, vision: nn.Module, decoder: nn.Module, featdist: nn.Module):
        super().__init__()
        self.vision = vision
        self.decoder = decoder
        self.featdist = featdist

    def forward(self, anchor_features: torch.Tensor, current_images: torch.Tensor) -> torch.Tensor:
        return self.decoder(anchor_features, self.vision(current_images))

    @torch.jit.export
    def feature_distance(self, anchor_features: torch.Tensor, current_images: torch.Tensor,
                         camera_weights: torch.Tensor) -> torch.Tensor:
        """The RMS difference of the current images' features from the anchor's over the cameras whose
        weight is 1 (``event_featdist``)."""
        return self.featdist(anchor_features, self.vision(current_images), camera_weights)

    @torch.jit.export
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Vision features of camera images (the anchor when the policy's own are not at hand)."""
        return self.vision(images)

    @torch.jit.export
    def score_images(self, anchor_images: torch.Tensor, current_images: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.vision(anchor_images), self.vision(current_images))


def script_estimator(vision_encoder: nn.Module, decoder: nn.Module, n_cams: int, image_hw: tuple[int, int],
                     resolution: tuple[int, int], device: str = "cpu",
                     dtype: str = "float32") -> tuple[torch.jit.ScriptModule, torch.jit.ScriptModule,
                                                      torch.jit.ScriptModule]:
    """Compiles (vision, decoder, estimator) TorchScript modules from the Python modules.

    The encoder is traced (SigLIP is not scriptable) under ``no_grad`` at the policy resolution, under
    bf16 autocast when ``dtype == "bfloat16"``; the decoder is scripted.
    """
    if dtype not in ("float32", "bfloat16"):
        raise BundleError(f"export.dtype = {dtype!r}: expected 'float32' or 'bfloat16'")
    vision_encoder = vision_encoder.to(device).eval()
    example = torch.rand(1, n_cams, 3, int(resolution[0]), int(resolution[1]), device=device)
    autocast = torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16,
                              enabled=dtype == "bfloat16")
    with torch.no_grad(), autocast, warnings.catch_warnings():
        # shape tests inside SigLIP/attention are constant for a fixed resolution, which the
        # VisionModule wrapper enforces; the tracer's warnings about them are expected
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(vision_encoder, example, check_trace=False)
    from eventvla.events.featdist import FeatureDistance

    vision = torch.jit.script(VisionModule(traced, n_cams, image_hw, resolution))
    decoder_s = torch.jit.script(decoder.to(device).eval())
    featdist = torch.jit.script(FeatureDistance(n_cams).to(device).eval())
    estimator = torch.jit.script(EstimatorModule(vision, decoder_s, featdist))
    return vision, decoder_s, estimator


# ----------------------------------------------------------------------------- write


def write_bundle(out_dir: Path | str, vision_encoder: nn.Module, decoder: nn.Module, meta: dict[str, Any],
                 thresholds_doc: dict[str, Any], *, device: str = "cpu", dtype: str = "float32",
                 verify_batch: int = 2, verify_atol: float = 1e-5, seed: int = 0, overwrite: bool = False,
                 config_yaml: str | None = None, run_record: dict[str, Any] | None = None) -> Path:
    """Scripts the estimator, checks it against the Python modules and writes the bundle atomically.

    Args:
        out_dir: Bundle folder.
        vision_encoder: ``policy.vision_encoder()``: images (B, n_cams, 3, res, res) -> features.
        decoder: The trained ``EventDecoder``.
        meta: ``bundle.json`` content without ``format``/``estimator``/``verification``; must hold
            ``estimator_inputs`` = {"cameras", "image_shape" [3, h, w], "resolution" [h, w]}.
        thresholds_doc: The loaded ``thresholds.json`` (copied into the bundle).
        verify_batch, verify_atol, seed: Post-export check on random images.

    Returns:
        The bundle folder.

    Raises:
        BundleError: Bad shapes, or scores that differ from the Python modules by more than verify_atol.
    """
    from eventvla.io import atomic_dir, atomic_write_json, atomic_write_text, mark_done
    from eventvla.provenance import sha256_file

    inputs = meta["estimator_inputs"]
    cams, (c, h, w), res = list(inputs["cameras"]), inputs["image_shape"], inputs["resolution"]
    if c != 3:
        raise BundleError(f"estimator_inputs.image_shape = {inputs['image_shape']}: expected [3, h, w]")
    _, decoder_s, estimator = script_estimator(vision_encoder, decoder, len(cams), (h, w), tuple(res),
                                               device, dtype)
    gen = torch.Generator().manual_seed(seed)
    anchor = torch.rand(verify_batch, len(cams), 3, h, w, generator=gen).to(device)
    current = torch.rand(verify_batch, len(cams), 3, h, w, generator=gen).to(device)
    with torch.no_grad():
        ref = decoder(vision_encoder(anchor), vision_encoder(current)).float()
        got = estimator.score_images(anchor, current)
        feats = estimator.encode(anchor)
        weights = torch.ones(len(cams), device=device)
        fd_ref = (vision_encoder(current).float() - feats).pow(2).mean(dim=(2, 3)).mean(dim=1).sqrt()
        fd_got = estimator.feature_distance(feats, current, weights)
    diff = max(float((got - ref).abs().max()), float((fd_got - fd_ref).abs().max()))
    if dtype == "float32" and not diff <= verify_atol:
        raise BundleError(f"{out_dir}: the scripted estimator differs from the Python modules by {diff:.3g} "
                          f"(> verify_atol = {verify_atol}); the export is not faithful")
    doc = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        **{k: v for k, v in meta.items() if k != "estimator_inputs"},  # recorded under "estimator"
        "estimator": {
            "inputs": "forward(anchor_features, current_images); encode(images); "
                      "score_images(anchor_images, current_images)",
            "images": f"float32 (B, {len(cams)}, 3, {h}, {w}) in [0, 1]: the one accepted input (image_shape), "
                      "cameras in the order of 'cameras'; 'resolution' is the policy's internal size after "
                      "its resize-with-pad, not an input size",
            "cameras": cams, "image_shape": [c, h, w], "resolution": list(res),
            "feature_shape": list(feats.shape[1:]), "score": "(B,) float32, event-label units (>= 0)",
            "feature_distance": "feature_distance(anchor_features, current_images, camera_weights (n_cams,) "
                                "float 0/1) -> (B,) RMS feature difference; a task's weights: featdist.tasks",
            "device": device, "dtype": dtype,
        },
        "verification": {"batch": verify_batch, "seed": seed, "max_abs_diff": diff, "atol": verify_atol},
        "created_unix": time.time(),
    }
    extra = {BUNDLE_JSON: json.dumps(doc, indent=2, sort_keys=True, default=str)}
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for part, module in (("estimator", estimator), ("decoder", decoder_s)):
            torch.jit.save(module, str(tmp / PARTS[part]), _extra_files=extra)
        atomic_write_json(tmp / THRESHOLDS_JSON, thresholds_doc)
        if config_yaml is not None:
            atomic_write_text(tmp / "config.yaml", config_yaml)
        if run_record is not None:
            stage.record(tmp, run_record)
        on_disk = {**doc, "files_sha256": {name: sha256_file(tmp / name)
                                           for name in (*PARTS.values(), THRESHOLDS_JSON)}}
        atomic_write_json(tmp / BUNDLE_JSON, on_disk)
        mark_done(tmp, {"format": FORMAT, "format_version": FORMAT_VERSION})
    return Path(out_dir)


#: thresholds.json field -> (the scheduler's value, its config key): what the thresholds were calibrated with.
_CALIBRATED_WITH = {"chunk_size": (lambda s: s.horizon, "horizon"),
                    "delay_steps": (lambda s: s.delay_steps, "delay_steps"),
                    "estimator_every_steps": (lambda s: s.estimator_every, "estimator_hz"),
                    "consecutive": (lambda s: s.consecutive, "consecutive")}


def check_calibrated_with(sched: SchedulerConfig, thresholds: dict[str, Any], path: Path | str) -> None:
    """The bundle's scheduler must run as the thresholds were calibrated (H, d, estimator rate, consecutive
    count, as ``thresholds.json`` records them; fields absent from an older file are not checked).

    Raises:
        BundleError: naming the scheduler's value and the recorded one.
    """
    for field_name, (value_of, key) in _CALIBRATED_WITH.items():
        recorded = thresholds.get(field_name)
        if recorded is not None and int(recorded) != int(value_of(sched)):
            raise BundleError(f"export.scheduler.{key}: the scheduler runs with {field_name} = {value_of(sched)} "
                              f"but {path} was calibrated with {field_name} = {recorded}; recalibrate, or "
                              f"export with the calibrated value")


def _featdist_meta(thresholds: dict[str, Any], cameras: list[str], path: Path) -> dict[str, Any] | None:
    """``bundle.json["featdist"]``: per task the feature-distance threshold, cameras and camera weights
    (in the bundle's camera order), from ``thresholds.json["featdist"]``; None when it was not calibrated.

    Raises:
        BundleError: A task's featdist cameras that the policy does not have.
    """
    doc = thresholds.get("featdist")
    if not doc:
        return None
    tasks = {}
    for task, entry in doc["tasks"].items():
        missing = [c for c in entry["cameras"] if c not in cameras]
        if missing:
            raise BundleError(f"{path}: featdist.tasks.{task}.cameras {missing} are not cameras of the policy "
                              f"({cameras}); recalibrate with this policy's events")
        tasks[task] = {"threshold": float(entry["threshold"]), "cameras": list(entry["cameras"]),
                       "weights": [1.0 if c in entry["cameras"] else 0.0 for c in cameras],
                       "auroc_event_vs_static": entry.get("auroc_event_vs_static")}
    return {"score": doc.get("score"), "tasks": tasks}


def export_bundle(cfg: ExportConfig) -> Path:
    """``eventvla export``: loads the fine-tuned policy's vision encoder, the decoder and the
    thresholds, and writes the bundle to ``cfg.output_dir``.

    Raises:
        BundleError: A missing or inconsistent input (the message names the file and the field).
    """
    from eventvla.config import scheduler_presets, to_dict, to_yaml
    from eventvla.events.decoder import load_decoder
    from eventvla.events.trigger import load_thresholds
    from eventvla.policy.adapter import PolicyCheckpointError, load_policy
    from eventvla.provenance import git_commit, sha256_file, sha256_tree, versions

    policy_dir, decoder_dir, thr_path = Path(cfg.policy_dir), Path(cfg.decoder_dir), Path(cfg.thresholds)
    out = Path(cfg.output_dir)
    fp = stage.fingerprint(cfg, resumable=("overwrite",), inputs=("policy_dir", "decoder_dir", "thresholds"))
    if stage.answer(out, fp, overwrite=cfg.overwrite, error=BundleError, atomic=True) == "done":
        return out
    try:
        thresholds = load_thresholds(thr_path)
        decoder, dcfg, dmeta = load_decoder(decoder_dir)
        policy = load_policy(policy_dir, device=cfg.device)
    except (FileNotFoundError, ValueError, PolicyCheckpointError) as err:
        raise BundleError(str(err)) from err
    sched = cfg.scheduler
    if sched.horizon != policy.chunk_size:
        raise BundleError(f"export.scheduler.horizon = {sched.horizon} but the policy {policy_dir} predicts "
                          f"chunks of {policy.chunk_size}; set scheduler.horizon={policy.chunk_size}")
    check_calibrated_with(sched, thresholds, thr_path)
    if tuple(policy.feature_shape) != (dcfg.n_cams, dcfg.tokens, dcfg.width):
        raise BundleError(f"{decoder_dir}: decoder expects features {(dcfg.n_cams, dcfg.tokens, dcfg.width)} "
                          f"but the policy {policy_dir} gives {tuple(policy.feature_shape)}")
    if policy.adapters:  # one bundle encoder for every task: no task's adapter may change the vision features
        vision = [n for n, _ in policy.policy.named_parameters()
                  if "lora_" in n and ("vision_tower" in n or "multi_modal_projector" in n)]
        if vision:
            raise BundleError(f"{policy_dir}: its per-task LoRA adapters touch the vision encoder ({vision[0]}, ...): "
                              "the bundle holds one encoder for every task; fine-tune with lora.target_modules "
                              "outside the vision tower and projector")
    shapes = {tuple(policy.config.input_features[c].shape) for c in policy.cameras}
    if len(shapes) != 1:
        raise BundleError(f"{policy_dir}: cameras {policy.cameras} have different image shapes {shapes}; "
                          "the estimator takes one (B, n_cams, 3, h, w) tensor")
    meta = {
        "estimator_inputs": {"cameras": list(policy.cameras), "image_shape": list(shapes.pop()),
                             "resolution": list(policy.config.image_resolution)},
        "thresholds": {"percentile": thresholds["percentile"], "consecutive": thresholds["consecutive"],
                       "tasks": {t: float(e["threshold"]) for t, e in thresholds["tasks"].items()}},
        "featdist": _featdist_meta(thresholds, list(policy.cameras), thr_path),
        "scheduler": scheduler_params(sched),
        "scheduler_presets": scheduler_presets(),  # read by Bundle.scheduler_config
        "policy": {"variant": policy.variant, "chunk_size": policy.chunk_size, "action_dim": policy.action_dim,
                   "max_action_dim": policy.max_action_dim, "checkpoint": str(policy_dir.resolve()),
                   "checkpoint_sha256": sha256_tree(policy_dir),
                   "adapters": sorted(policy.adapters)},  # tasks with their own LoRA adapter (empty: shared)
        "decoder": {"config": dataclasses.asdict(dcfg), "checkpoint": str(decoder_dir.resolve()),
                    "checkpoint_sha256": {n: sha256_file(decoder_dir / n) for n in ("decoder.safetensors",
                                                                                   "decoder.json")},
                    "metadata": dmeta},
        "provenance": {"versions": versions(), "git": git_commit(), "config": to_dict(cfg),
                       "thresholds_sha256": sha256_file(thr_path)},
    }
    return write_bundle(out, policy.vision_encoder(), decoder, meta, thresholds, device=cfg.device,
                        dtype=cfg.dtype, verify_batch=cfg.verify_batch, verify_atol=cfg.verify_atol,
                        seed=cfg.seed, overwrite=True, config_yaml=to_yaml(cfg), run_record=fp)


