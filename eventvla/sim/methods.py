"""The names of the simulated comparison: methods, settings, stages, chunk sources.

A *method* is one of the paper's schedulers with its preset: the parameters come from
``conf/scheduler/<name>.yaml`` (the one source of each preset, e.g. RTC's d = 8, g = 20; in a trial
as the bundle recorded it at export), and a method adds only what tells it apart (the fixed gaps'
``gap_steps``; the event methods' trigger). Presets are applied in one place,
:func:`eventvla.runtime.schedulers.with_preset`. A *setting* is a task and
a perturbation condition of the world, with or without distractors (``DISTRACTOR_SETTINGS``). Replay, benchmark, figures and the report read these names
from here.

Usage:
    check_names(["event", "gap5"], ["dynamic_obstacle"])
    sched = scheduler_for(bundle, "rtc")          # the bundle's H, d, rates with RTC's preset
    method_label("rtc", chunk_source="expert")   # "RTC (schedule only, no guidance)"
"""

from __future__ import annotations

import functools
from typing import Any

from eventvla.errors import UsageError

#: method -> (scheduler preset in ``conf/scheduler/``, the method's own fields over the preset).
_METHOD_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "sync": ("sync", {}),
    "dynamicvla": ("dynamicvla", {}),
    "rtc": ("rtc", {}),
    "gap0": ("fixed_gap", {"gap_steps": 0}),
    "gap5": ("fixed_gap", {"gap_steps": 5}),
    "gap25": ("fixed_gap", {"gap_steps": 25}),
    "gap45": ("fixed_gap", {"gap_steps": 45}),
    "event": ("event", {}),
    # the event scheduler on the training-free trigger: the distance of the policy's own vision
    # features from the anchor's, with its own per-task P90 and cameras (eventvla.events.featdist)
    "event_featdist": ("event", {}),
    # the event scheduler planning its gap with the measured delays' P95 instead of d (issue 29's
    # adaptive margin; the robustness table compares it under jittered and spiking latency)
    "event_adaptive": ("event", {"adaptive_margin": True}),
    # the event scheduler triggered by the world's own perturbation messages (an upper bound of the
    # learned estimator; eventvla.sim.expert.PerturbationOracle)
    "event_oracle": ("event", {}),
}
#: Methods whose estimator is the world's perturbation oracle instead of the bundle's decoder.
ORACLE_METHODS: tuple[str, ...] = ("event_oracle",)
#: The bundle trigger of each event method but the oracle (``Controller(trigger=...)``).
METHOD_TRIGGERS: dict[str, str] = {"event": "decoder", "event_featdist": "featdist", "event_adaptive": "decoder"}
METHOD_LABELS = {"sync": "Synchronous", "dynamicvla": "DynamicVLA", "rtc": "RTC", "gap0": "Fixed g=0",
                 "gap5": "Fixed g=5", "gap25": "Fixed g=25", "gap45": "Fixed g=45", "event": "Ours (event)",
                 "event_featdist": "Event, feature distance", "event_adaptive": "Event, adaptive margin",
                 "event_oracle": "Event oracle"}
#: Where a chunk comes from: the fine-tuned policy, or the scripted teleoperator (eventvla.sim.expert).
CHUNK_SOURCES: tuple[str, ...] = ("policy", "expert")
#: The paper's three evaluation settings, Task 2 without the plate moving, and the two static settings
#: with distractors (scene changes that need no reaction, :mod:`eventvla.sim.distractors`): (task, condition).
SETTINGS: dict[str, tuple[str, str]] = {
    "static_obstacle": ("pick_place", "static"),
    "dynamic_obstacle": ("pick_place", "dynamic"),
    "moving_target": ("moving_target", "dynamic"),
    "moving_target_static": ("moving_target", "static"),
    "distractor_static_obstacle": ("pick_place", "static"),
    "distractor_static_target": ("moving_target", "static"),
}
#: The settings whose world runs the distractors, and the distractor-free setting each one varies.
DISTRACTOR_SETTINGS: dict[str, str] = {"distractor_static_obstacle": "static_obstacle",
                                       "distractor_static_target": "moving_target_static"}
STAGES = ("pick", "avoid", "place", "full")


@functools.cache
def _preset(name: str) -> dict[str, Any]:
    """``conf/scheduler/<name>.yaml`` as a dict (:func:`eventvla.config.scheduler_presets`)."""
    from eventvla.config import CONF_DIR, scheduler_presets

    presets = scheduler_presets()
    if name not in presets:
        raise UsageError(f"{CONF_DIR / 'scheduler' / (name + '.yaml')}: missing; the scheduler preset of "
                         f"method(s) using '{name}'")
    return presets[name]


def method_preset(method: str) -> dict[str, Any]:
    """The ``SchedulerConfig`` fields of ``method`` without a bundle: the schema's defaults with its
    scheduler's preset from ``conf/scheduler/`` and the method's own fields."""
    import dataclasses

    from eventvla.config import scheduler_presets
    from eventvla.runtime.schedulers import SchedulerConfig, with_preset

    check_names([method], [])
    scheduler, own = _METHOD_PRESETS[method]
    _preset(scheduler)  # a missing preset file is named
    defaults = dataclasses.asdict(SchedulerConfig(name=""))
    return dataclasses.asdict(with_preset(defaults, scheduler_presets(), name=scheduler, **own))


#: The methods, in the paper's table order (their scheduler fields: :func:`method_preset`).
METHODS: tuple[str, ...] = tuple(_METHOD_PRESETS)
#: What ``eventvla benchmark`` compares by default: every method but ``event_adaptive``, which under the
#: default fixed latency schedules exactly as ``event`` (it runs in the robustness table).
DEFAULT_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m != "event_adaptive")


def method_label(method: str, chunk_source: str = "policy") -> str:
    """The table/figure label of a method; an expert RTC row says it runs RTC's schedule unguided."""
    if chunk_source == "expert" and _METHOD_PRESETS[method][0] == "rtc":
        return "RTC (schedule only, no guidance)"
    return METHOD_LABELS[method]


def check_names(methods: list[str] | tuple[str, ...], settings: list[str] | tuple[str, ...],
                chunk_source: str = "policy") -> None:
    """Raises UsageError naming the unknown method, setting or chunk source and the allowed ones."""
    if chunk_source not in CHUNK_SOURCES:
        raise UsageError(f"config key 'chunk_source': unknown source {chunk_source!r}; expected one of "
                         f"{list(CHUNK_SOURCES)}")
    for m in methods:
        if m not in _METHOD_PRESETS:
            raise UsageError(f"config key 'method(s)': unknown method {m!r}; expected one of {list(METHODS)}")
    for s in settings:
        if s not in SETTINGS:
            raise UsageError(f"config key 'setting(s)': unknown setting {s!r}; expected one of {list(SETTINGS)}")


def scheduler_for(bundle: Any, method: str, delay_steps: int | None = None):
    """The ``SchedulerConfig`` of ``method``: the bundle's recorded parameters with its scheduler's
    preset as the bundle recorded it (``Bundle.scheduler_config``) and the method's own fields."""
    check_names([method], [])
    scheduler, own = _METHOD_PRESETS[method]
    overrides = {"name": scheduler, **own}
    if delay_steps is not None:
        overrides["delay_steps"] = int(delay_steps)
    return bundle.scheduler_config(**overrides)
