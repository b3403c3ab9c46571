"""The TorchScript deployment bundle: the event estimator (policy vision encoder + event decoder),
the per-task thresholds, the scheduler parameters and their provenance, in one folder.

Layout (``eventvla export``; written atomically, ``_SUCCESS`` last)::

    bundle/
      estimator.pt     torch.jit: forward(anchor_features, current_images) -> (B,) score;
                       encode(images (B, n_cams, 3, h, w) float [0, 1]) -> (B, n_cams, tokens, width);
                       score_images(anchor_images, current_images) -> (B,) score;
                       feature_distance(anchor_features, current_images, camera_weights) -> (B,)
                       (the training-free score; a task's weights and threshold: bundle.json "featdist")
      decoder.pt       torch.jit: decoder(z_anchor, z_now) -> (B,) score (features computed elsewhere)
      bundle.json      format, format_version, estimator shapes, thresholds, scheduler, provenance,
                       files_sha256 (the same JSON, without files_sha256, is in every .pt's _extra_files)
      thresholds.json  copy of the calibration output
      config.yaml      the resolved export config
      _SUCCESS

A process that never imports eventvla loads it with torch alone::

    extra = {"bundle.json": ""}
    est = torch.jit.load("bundle/estimator.pt", _extra_files=extra); meta = json.loads(extra["bundle.json"])
    score = est(anchor_features, current_images)

The writer (``eventvla export``) lives on the training side, in :mod:`eventvla.export`; this module,
like the rest of ``eventvla.runtime``, needs torch and nothing of lerobot or the training packages.

Usage:
    bundle = load_bundle("runs/sim/bundle")     # checks format_version and every part
    bundle.threshold("pick_place"); bundle.estimator.encode(images)
    bundle.scheduler_config(name="rtc")         # the recorded parameters with RTC's recorded preset
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from eventvla.errors import InputError
from eventvla.runtime.schedulers import SchedulerConfig, with_preset

FORMAT = "eventvla.bundle"
FORMAT_VERSION = 1
BUNDLE_JSON = "bundle.json"
THRESHOLDS_JSON = "thresholds.json"
# The vision encoder lives only inside estimator.pt (its encode()): a separate vision.pt would store
# the full-size SigLIP's 1.6 GB twice.
PARTS = {"estimator": "estimator.pt", "decoder": "decoder.pt"}


#: What declares an event: the learned decoder, or the training-free feature distance.
TRIGGERS: tuple[str, ...] = ("decoder", "featdist")


class BundleError(InputError):
    """A bundle that cannot be written or loaded; the message names the file and the field."""


def check_trigger(trigger: str) -> None:
    """Raises BundleError naming ``trigger`` and the known ones."""
    if trigger not in TRIGGERS:
        raise BundleError(f"trigger {trigger!r}: expected one of {list(TRIGGERS)}")


@dataclass
class Bundle:
    """A loaded bundle.

    Attributes:
        path: The folder. meta: ``bundle.json``. thresholds: ``{task: threshold}``.
        estimator: The TorchScript estimator (``forward``, ``encode``, ``score_images``).
    """

    path: Path
    meta: dict[str, Any]
    estimator: torch.jit.ScriptModule
    thresholds: dict[str, float]

    def threshold(self, task: str, trigger: str = "decoder") -> float:
        """The event threshold of ``task`` for the learned decoder or the feature distance.

        Raises:
            BundleError: The task was not calibrated for that trigger (the message lists those that were).
        """
        if trigger == "featdist":
            return float(self.featdist_task(task)["threshold"])
        check_trigger(trigger)
        if task not in self.thresholds:
            raise BundleError(f"{self.path / BUNDLE_JSON}: no threshold for task {task!r}; "
                              f"calibrated tasks: {sorted(self.thresholds)}")
        return self.thresholds[task]

    def featdist_task(self, task: str) -> dict[str, Any]:
        """``bundle.json["featdist"]["tasks"][task]``: threshold, cameras, weights (bundle camera order).

        Raises:
            BundleError: The bundle has no feature-distance estimator, or not for this task.
        """
        doc = self.meta.get("featdist") or {}
        if not doc or not hasattr(self.estimator, "feature_distance"):
            raise BundleError(f"{self.path / BUNDLE_JSON}: no feature-distance estimator (field 'featdist'); "
                              "calibrate with featdist.enabled=true and export again")
        if task not in doc["tasks"]:
            raise BundleError(f"{self.path / BUNDLE_JSON}: no featdist threshold for task {task!r}; "
                              f"calibrated tasks: {sorted(doc['tasks'])}")
        return doc["tasks"][task]

    def scheduler_config(self, **overrides: Any) -> SchedulerConfig:
        """The recorded scheduler parameters with ``overrides``; another ``name`` than the recorded one
        first applies that scheduler's preset as recorded at export (``bundle.json["scheduler_presets"]``,
        from ``conf/scheduler/<name>.yaml``: RTC's d and g, a fixed gap's g;
        :func:`eventvla.runtime.schedulers.with_preset`, the one place presets are applied)."""
        return with_preset(self.meta["scheduler"], self.meta.get("scheduler_presets", {}), **overrides)

    @property
    def cameras(self) -> list[str]:
        return list(self.meta["estimator"]["cameras"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return tuple(self.meta["estimator"]["image_shape"])


def load_bundle(path: Path | str, device: str | None = None, check_hashes: bool = True) -> Bundle:
    """Loads and checks a bundle written by :func:`eventvla.export.export_bundle`.

    Args:
        path: The bundle folder.
        device: ``map_location`` for the TorchScript module (default: where it was traced).
        check_hashes: Compare each file with ``bundle.json["files_sha256"]``.

    Raises:
        BundleError: Missing folder, part or field; another format or format_version; a hash mismatch.
    """
    from eventvla.io import is_done
    from eventvla.provenance import sha256_file

    root = Path(path)
    if not root.is_dir():
        raise BundleError(f"{root}: no such bundle folder (write one with `eventvla export`)")
    if not is_done(root):
        raise BundleError(f"{root}: no _SUCCESS marker; the export did not finish")
    for name in (BUNDLE_JSON, THRESHOLDS_JSON, *PARTS.values()):
        if not (root / name).is_file():
            raise BundleError(f"{root / name}: missing part of the bundle")
    meta = json.loads((root / BUNDLE_JSON).read_text())
    if meta.get("format") != FORMAT:
        raise BundleError(f"{root / BUNDLE_JSON}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{root / BUNDLE_JSON}: field 'format_version' is {meta.get('format_version')!r}; "
                          f"this eventvla reads version {FORMAT_VERSION} (re-export the bundle)")
    for key in ("estimator", "thresholds", "scheduler", "provenance"):
        if key not in meta:
            raise BundleError(f"{root / BUNDLE_JSON}: field '{key}' missing")
    if check_hashes:
        for name, digest in meta.get("files_sha256", {}).items():
            if sha256_file(root / name) != digest:
                raise BundleError(f"{root / name}: sha256 differs from bundle.json's files_sha256 (modified?)")
    extra = {BUNDLE_JSON: ""}
    estimator = torch.jit.load(str(root / PARTS["estimator"]), map_location=device, _extra_files=extra)
    embedded = json.loads(extra[BUNDLE_JSON])
    if embedded.get("format_version") != meta["format_version"]:
        raise BundleError(f"{root / PARTS['estimator']}: embedded format_version {embedded.get('format_version')} "
                          f"differs from bundle.json's {meta['format_version']}")
    estimator.eval()
    thresholds = {t: float(v) for t, v in meta["thresholds"]["tasks"].items()}
    return Bundle(path=root, meta=meta, estimator=estimator, thresholds=thresholds)
