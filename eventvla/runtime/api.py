"""The integrator API: observations in, actions out at the control rate.

``Controller`` wires a deployment bundle (event estimator + thresholds + scheduler parameters), a
policy and a scheduler into one object whose ``step(observation)`` the robot's 30 Hz loop calls.
Inference runs on a worker thread (wall clock) or, for replays, in simulated time.

An observation is either an ``eventvla.sim.world.Observation`` (``images={"front": uint8 HWC, ...}``,
``state``, ``instruction``) or a dict with the dataset keys (``observation.images.<cam>``,
``observation.state``, ``task``).

Usage:
    from eventvla.policy.adapter import load_policy
    from eventvla.runtime.api import Controller

    policy = load_policy("runs/sim/finetune/final")
    with Controller("runs/sim/bundle", policy, scheduler="event", task="pick_place",
                    hold_fn=lambda obs: robot.current_command()) as ctl:
        while robot.ok():                      # 30 Hz
            robot.command(ctl.step(robot.observe()))

Until the first chunk arrives (and whenever the buffer runs dry before anything was executed) the
robot must keep executing the command it already has. ``hold_fn(observation)`` says what that is;
without it the observation's ``setpoint`` is used (the sim world's observations carry one), and an
observation without either is an error: holding the *measured* state is not holding the command
(a gripper squeezing a cube measures the cube's width and would open to it).
    print(ctl.summary())
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eventvla.images import to_chw_float
from eventvla.keys import IMAGE_PREFIX, STATE, camera_name
from eventvla.runtime.bundle import Bundle, check_trigger, load_bundle
from eventvla.runtime.clock import Clock, make_clock
from eventvla.runtime.loop import ChunkResult, Estimator, InferenceRequest, PolicyFn, Runtime
from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler


def _images_of(observation: Any) -> dict[str, Any]:
    images = getattr(observation, "images", None)
    if images is None and isinstance(observation, dict):
        images = {camera_name(k): v for k, v in observation.items() if k.startswith(IMAGE_PREFIX)}
    if not images:
        raise ValueError("observation has no camera images (expected .images or observation.images.* keys)")
    return images


def observation_frame(observation: Any, cameras: tuple[str, ...] | list[str], task: str | None = None) -> dict:
    """A live observation as the policy's frame dict (dataset keys; ``PolicyHandle.make_batch`` input)."""
    images = _images_of(observation)
    frame: dict[str, Any] = {}
    for cam in cameras:
        short = camera_name(cam)
        if short not in images:
            raise KeyError(f"observation lacks camera {short!r} (has {sorted(images)}); the policy needs {list(cameras)}")
        frame[cam] = images[short]
    state = getattr(observation, "state", None)
    if state is None and isinstance(observation, dict):
        state = observation.get(STATE, observation.get("state"))
    frame[STATE] = np.asarray(state, dtype=np.float32)
    instruction = getattr(observation, "instruction", None)
    if instruction is None and isinstance(observation, dict):
        instruction = observation.get("task", observation.get("instruction"))
    frame["task"] = instruction if instruction is not None else (task or "")
    return frame


class BundleEstimator:
    """The runtime's estimator backed by a bundle's TorchScript module.

    Args:
        bundle: A loaded bundle.
        device: Where observations' images go (the module's device).
        trigger: ``decoder`` (the learned event decoder) or ``featdist`` (the training-free feature
            distance over ``task``'s calibrated cameras).
        task: The task whose featdist cameras apply (``featdist`` only).
    """

    #: The anchor is the vision feature of the inference's observation (the policy's own forward).
    anchor_from_policy = True

    def __init__(self, bundle: Bundle, device: str | None = None, trigger: str = "decoder",
                 task: str | None = None):
        check_trigger(trigger)
        self.module = bundle.estimator
        self.cameras = bundle.cameras
        self.device = torch.device(device or bundle.meta["estimator"]["device"])
        self.trigger = trigger
        self.weights = None
        if trigger == "featdist":
            if task is None:
                raise ValueError("trigger 'featdist' needs task= (its cameras are per task)")
            self.weights = torch.tensor(bundle.featdist_task(task)["weights"], dtype=torch.float32,
                                        device=self.device)
        #: Estimators with equal keys score in one batch (:func:`eventvla.runtime.loop.score_all`).
        self.batch_key = (id(self.module), trigger,
                          None if self.weights is None else tuple(self.weights.tolist()))

    def images(self, observation: Any) -> torch.Tensor:
        """(1, n_cams, 3, h, w) float [0, 1] in the bundle's camera order."""
        frame = observation_frame(observation, self.cameras)
        return torch.stack([to_chw_float(frame[c]) for c in self.cameras]).unsqueeze(0).to(self.device)

    def encode(self, observation: Any) -> torch.Tensor:
        with torch.no_grad():
            return self.module.encode(self.images(observation))

    def score(self, anchor: Any, observation: Any) -> float:
        return self.score_batch([anchor], [observation])[0]

    def score_batch(self, anchors: list[Any], observations: list[Any]) -> list[float]:
        """The scores of several (anchor, observation) pairs in one forward of the module."""
        rows = []
        for anchor in anchors:
            anchor = torch.as_tensor(anchor, device=self.device)
            rows.append(anchor.unsqueeze(0) if anchor.dim() == 3 else anchor)  # one frame's (n_cams, tokens, width)
        anchor = torch.cat(rows)
        images = torch.cat([self.images(o) for o in observations])
        with torch.no_grad():
            if self.weights is not None:
                out = self.module.feature_distance(anchor, images, self.weights)
            else:
                out = self.module(anchor, images)
        return [float(v) for v in out]


def answer_requests(policy: Any, requests: list[InferenceRequest], seeds: list[int], task: str | None = None,
                    frames: list[dict] | None = None) -> list[ChunkResult]:
    """Chunks for several inference requests from a ``PolicyHandle``, in one batched forward per group of
    requests that the policy can answer together: the unguided ones, and RTC-guided ones with the same
    delay, execution horizon and leftover length (lockstep trials of one schedule request alike).

    The flow noise of request r is seeded by ``(seeds[r], r.chunk_id)`` alone, so a request gets the
    same noise whatever it is batched with; the leftover arrives in robot units and is mapped into the
    model frame of the request's own state.

    A policy with one LoRA adapter per task answers with ``task``'s (``PolicyHandle.use_task``; a policy
    with one set of weights ignores it).

    Args:
        task: The task the requests belong to (selects the adapter; the instruction when an
            observation carries none).
        frames: The requests' observations as frame dicts (read at request time); None: read now.
    """
    use_task = getattr(policy, "use_task", None)
    if use_task is not None:
        use_task(task)
    frames = frames or [observation_frame(r.observation, policy.cameras, task) for r in requests]
    out: list[ChunkResult | None] = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(requests):
        left = None if r.prev_chunk_left_over is None else len(r.prev_chunk_left_over)
        key = () if r.inference_delay is None else (r.inference_delay, r.execution_horizon, left)
        groups.setdefault(key, []).append(i)
    for key, idx in groups.items():
        batch = policy.make_batch([frames[i] for i in idx])
        noise = policy.flow_noise([seeds[i] * 1_000_003 + requests[i].chunk_id for i in idx])
        kwargs = {}
        if key:  # guided (RTC)
            left = None
            if key[2] is not None:  # robot units -> the model frame of each request's own state
                left = policy.actions_to_model(
                    torch.stack([torch.as_tensor(requests[i].prev_chunk_left_over) for i in idx]), batch.raw_state)
            kwargs = {"inference_delay": key[0], "execution_horizon": key[1], "prev_chunk_left_over": left}
        result = policy.predict_chunk(batch, noise, **kwargs)
        for row, i in enumerate(idx):
            out[i] = ChunkResult(actions=result.actions[row].cpu().numpy(), features=result.features[row:row + 1])
    return out


def policy_callable(policy: Any, seed: int = 0, task: str | None = None) -> PolicyFn:
    """Wraps a ``PolicyHandle`` (``eventvla.policy.adapter``) as the runtime's ``policy_fn``.

    The flow noise is seeded per (seed, chunk index) for reproducible rollouts; RTC arguments are
    passed when the request carries them (the handle must then be ``policy.rtc(...)``'s twin); the
    leftover arrives in robot units and is mapped into the model frame of the request's own state
    (:func:`answer_requests`).
    """

    def policy_fn(request: InferenceRequest) -> ChunkResult:
        return answer_requests(policy, [request], [seed], task)[0]

    return policy_fn


class PendingChunk:
    """A chunk that a :class:`BatchedPolicy` answers later: reading ``actions`` or ``features`` answers
    every request queued so far in one batched forward (in sim time, at the first arrival)."""

    def __init__(self, batcher: BatchedPolicy):
        self._batcher, self.value = batcher, None

    @property
    def actions(self) -> np.ndarray:
        return self._resolve().actions

    @property
    def features(self) -> Any:
        return self._resolve().features

    def _resolve(self) -> ChunkResult:
        if self.value is None:
            self._batcher.flush()
        return self.value


class BatchedPolicy:
    """One ``PolicyHandle`` serving several runtimes stepped in lockstep (simulated time only): each
    runtime's ``policy_fn`` (:meth:`policy_fn`) reads its request's observation at once and queues it;
    the queue is answered in one batched forward when the first of its chunks is needed
    (:func:`answer_requests`). Every request keeps its own seeded flow noise, so a trial's chunks
    equal its unbatched ones to float tolerance.

    Args:
        policy: A ``PolicyHandle`` (its RTC twin for a guided scheduler).
        task: The instruction used when an observation carries none.
    """

    def __init__(self, policy: Any, task: str | None = None):
        self.policy, self.task = policy, task
        self._queue: list[tuple[InferenceRequest, int, dict, PendingChunk]] = []

    def policy_fn(self, seed: int) -> PolicyFn:
        """The ``policy_fn`` of the runtime whose flow noise is seeded with ``seed``."""

        def policy_fn(request: InferenceRequest) -> ChunkResult:
            pending = PendingChunk(self)
            frame = observation_frame(request.observation, self.policy.cameras, self.task)  # read in its tick
            self._queue.append((request, int(seed), frame, pending))
            return pending  # type: ignore[return-value]

        return policy_fn

    def flush(self) -> None:
        """Answers every queued request."""
        queue, self._queue = self._queue, []
        if not queue:
            return
        answers = answer_requests(self.policy, [q[0] for q in queue], [q[1] for q in queue], self.task,
                                  frames=[q[2] for q in queue])
        for (_, _, _, pending), answer in zip(queue, answers, strict=True):
            pending.value = answer


class Controller:
    """Observations in, actions out at the control rate, scheduled as the bundle says.

    Args:
        bundle: A bundle folder or a loaded ``Bundle``.
        policy: A ``PolicyHandle`` (wrapped with :func:`policy_callable`; its RTC twin is made for
            ``scheduler="rtc"``) or any ``policy_fn(InferenceRequest) -> ChunkResult``.
        scheduler: A scheduler name (the bundle's parameters with that name) or a ``SchedulerConfig``.
        task: The task whose event threshold applies (``event`` scheduler).
        clock: ``wall`` (worker thread; the caller's loop sets the rate), ``sim`` (inference takes
            exactly d steps) or a Clock instance.
        seed: Flow-noise seed (PolicyHandle only).
        hold_fn: ``hold_fn(observation) -> (action_dim,)``: the command the robot is executing, sent
            while no chunk has arrived yet; None: the observation's ``setpoint`` (error when absent).
        estimator: An estimator to use instead of the bundle's (``event`` only; e.g. the sim's
            perturbation oracle, ``eventvla.sim.expert.PerturbationOracle``).
        threshold: The event threshold to use instead of the bundle's for ``task`` (``event`` only).
        trigger: The bundle's estimator that declares events: ``decoder`` (the learned event decoder,
            the paper's) or ``featdist`` (the training-free feature distance, with its own per-task
            threshold and cameras); ``event`` only.
        max_failures: Rejected inferences in a row after which the runtime stops safely.
        max_frame_age_s: Oldest camera frames (the observation's ``image_age_s``) scored or sent to the
            policy; None: no bound.
        inference_timeout_s: Wall clock: an inference running longer stops the runtime (a hung worker).
        estimator_latency: A ``LatencyModel`` of each estimator evaluation's compute time (ticks; sim
            time): an evaluation that outlasts its slot skips the next (``Runtime``).
        **overrides: SchedulerConfig fields to change (e.g. ``gap_steps=5``, ``delay_steps=8``,
            ``adaptive_margin=True``).
    """

    def __init__(self, bundle: Bundle | str | Path, policy: Any, scheduler: str | SchedulerConfig = "event",
                 task: str | None = None, clock: str | Clock = "wall", seed: int = 0,
                 hold_fn: Callable[[Any], np.ndarray] | None = None, estimator: Estimator | None = None,
                 threshold: float | None = None, trigger: str = "decoder", max_failures: int = 3,
                 max_frame_age_s: float | None = None, inference_timeout_s: float | None = None,
                 estimator_latency: Any = None, **overrides: Any):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        if isinstance(scheduler, SchedulerConfig):
            cfg = scheduler
        else:
            cfg = self.bundle.scheduler_config(name=scheduler, **overrides)
        if cfg.name != "event":
            threshold = None
        elif threshold is None:
            if task is None:
                raise ValueError(f"scheduler 'event' needs task= (calibrated: {sorted(self.bundle.thresholds)})")
            threshold = self.bundle.threshold(task, trigger)
        sched = build_scheduler(cfg, threshold)
        if hasattr(policy, "predict_chunk"):
            if sched.guided:
                policy = policy.rtc(enabled=True, execution_horizon=sched.execution_horizon)
            policy = policy_callable(policy, seed=seed, task=task)
        if isinstance(clock, str):
            clock = make_clock(clock, cfg.control_hz, pace=False, timeout_s=inference_timeout_s)
        if not sched.uses_estimator:
            estimator = None
        elif estimator is None:
            estimator = BundleEstimator(self.bundle, trigger=trigger, task=task)
        self.scheduler_config = cfg
        self.runtime = Runtime(sched, policy, estimator, clock, hold_fn=hold_fn, max_failures=max_failures,
                               max_frame_age_s=max_frame_age_s, estimator_latency=estimator_latency)

    def step(self, observation: Any) -> np.ndarray:
        """The action (action_dim,) float32 to send at this control tick."""
        return self.runtime.step(observation)

    def reset(self) -> None:
        """Starts a new episode (the next step runs the initial inference)."""
        self.runtime.reset()

    def records(self) -> dict:
        """Accounting rows and summary (JSON-able)."""
        return self.runtime.accounting.to_dict()

    def summary(self) -> dict:
        return self.runtime.accounting.summary()

    def close(self) -> None:
        self.runtime.close()

    def __enter__(self) -> Controller:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
