"""Clocks: the same scheduler runs against simulated time or the wall clock.

* ``SimClock``: deterministic. An inference submitted at tick t runs at once (in the caller's
  thread) and its chunk becomes available at tick t + d exactly, whatever the computation took;
  the world keeps stepping in between. Reproducible benchmarks and the closed-loop replay use it.
* ``ThreadClock``: real time. Inference runs on one worker thread while the control loop goes on;
  a chunk is available when the worker is done. With ``pace=True`` ``next_tick`` sleeps to hold
  ``control_hz`` (a robot loop); with ``pace=False`` the caller's own loop sets the rate (the
  integrator's 30 Hz callback). Overruns (a tick that started more than one period late) are counted.
  ``failure(job)`` says when the worker died or an inference ran past ``timeout_s``.

Both hand out integer ticks; the runtime measures delays in ticks, so the accounting is the same.

Usage:
    clock = SimClock(control_hz=30)
    tick = clock.next_tick(); job = clock.submit(fn, delay_steps=5); clock.ready(job); job.result()
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol


@dataclass
class Job:
    """One submitted inference. ``result()`` returns its value (or raises its exception)."""

    start_tick: int
    ready_tick: int | None = None  # sim time only
    future: Future | None = None  # wall clock only
    submitted_s: float = 0.0  # wall clock only: perf_counter() at submit
    value: Any = None
    wall_s: float = 0.0
    _error: BaseException | None = field(default=None, repr=False)

    def result(self) -> Any:
        if self.future is not None:
            self.value, self.wall_s = self.future.result()
            return self.value
        if self._error is not None:
            raise self._error
        return self.value


class Clock(Protocol):
    control_hz: float
    tick: int

    def next_tick(self) -> int:
        """Advances to the next control tick (sleeping if the clock paces) and returns its index."""

    def now_s(self) -> float:
        """Seconds since the first tick."""

    def submit(self, fn: Callable[[], Any], delay_steps: int) -> Job:
        """Starts ``fn`` (a policy inference) at the current tick."""

    def ready(self, job: Job) -> bool:
        """Whether ``job``'s result is available at the current tick."""

    def close(self) -> None:
        """Stops worker threads."""


class SimClock:
    """Simulated time: inference takes exactly ``delay_steps`` ticks, or a delay drawn from a latency
    model (:mod:`eventvla.runtime.latency`; the scheduler still plans with ``delay_steps``).

    Args:
        control_hz: Control rate (only used for ``now_s``).
        latency: A ``LatencyModel``; None = exactly the planned delay.
    """

    def __init__(self, control_hz: float = 30.0, latency: Any = None):
        self.control_hz = control_hz
        self.latency = latency
        self.tick = -1

    def next_tick(self) -> int:
        self.tick += 1
        return self.tick

    def now_s(self) -> float:
        return max(self.tick, 0) / self.control_hz

    def submit(self, fn: Callable[[], Any], delay_steps: int) -> Job:
        delay = delay_steps if self.latency is None else self.latency.sample(delay_steps)
        job = Job(start_tick=self.tick, ready_tick=self.tick + delay)
        start = time.perf_counter()
        try:
            job.value = fn()
        except Exception as err:  # surfaced at result(), when the chunk would have arrived
            job._error = err
        job.wall_s = time.perf_counter() - start
        return job

    def ready(self, job: Job) -> bool:
        return self.tick >= job.ready_tick

    def close(self) -> None:
        pass


class ThreadClock:
    """Wall-clock time with one inference worker thread.

    Args:
        control_hz: Control rate.
        pace: Sleep in ``next_tick`` to hold the rate (False when the caller's loop paces).
        timeout_s: An inference still running after this long is reported by :meth:`failure` (a hung
            worker: CUDA deadlock, a stuck driver); None = no timeout.

    The worker answers ``Exception`` through the job (the runtime rejects that chunk and goes on);
    anything else raised inside it (``SystemExit``, ``KeyboardInterrupt``) ends the thread, and
    :meth:`failure` then reports the worker dead on the next tick.
    """

    def __init__(self, control_hz: float = 30.0, pace: bool = True, timeout_s: float | None = None):
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError(f"timeout_s = {timeout_s}: expected > 0 s or None")
        self.control_hz, self.pace, self.timeout_s = control_hz, pace, timeout_s
        self.tick = -1
        self.overruns = 0
        self._t0: float | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="eventvla-inference", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, fn = item
            start = time.perf_counter()
            try:
                value = fn()
            except Exception as err:  # the chunk is rejected; the worker lives on
                future.set_exception(err)
                continue
            future.set_result((value, time.perf_counter() - start))

    def next_tick(self) -> int:
        now = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        self.tick += 1
        if self.pace:
            due = self._t0 + self.tick / self.control_hz
            if now > due + 1.0 / self.control_hz:
                self.overruns += 1
                self._t0 = now - self.tick / self.control_hz  # re-anchor rather than burst-catch-up
            elif now < due:
                time.sleep(due - now)
        return self.tick

    def now_s(self) -> float:
        return 0.0 if self._t0 is None else time.perf_counter() - self._t0

    def submit(self, fn: Callable[[], Any], delay_steps: int) -> Job:
        if not self._thread.is_alive():
            raise RuntimeError("the inference worker thread is not running")
        job = Job(start_tick=self.tick, future=Future(), submitted_s=time.perf_counter())
        self._queue.put((job.future, fn))
        return job

    def ready(self, job: Job) -> bool:
        return job.future.done()

    def failure(self, job: Job) -> str | None:
        """Why ``job`` can never deliver (its worker died, or it runs past ``timeout_s``), else None."""
        if job.future.done():
            return None
        if not self._thread.is_alive():
            return "the inference worker thread died"
        running = time.perf_counter() - job.submitted_s
        if self.timeout_s is not None and running > self.timeout_s:
            return f"inference still running after {running:.2f} s (timeout_s={self.timeout_s})"
        return None

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=1.0 if self.timeout_s is None else self.timeout_s)


def make_clock(kind: str, control_hz: float = 30.0, pace: bool = True,
               timeout_s: float | None = None) -> SimClock | ThreadClock:
    """``sim`` or ``wall`` (``timeout_s``: the wall clock's inference timeout)."""
    if kind == "sim":
        return SimClock(control_hz)
    if kind == "wall":
        return ThreadClock(control_hz, pace=pace, timeout_s=timeout_s)
    raise ValueError(f"unknown clock {kind!r}; expected 'sim' or 'wall'")
