"""How long an inference takes in simulated time: a seeded latency model for ``SimClock``.

The scheduler plans with the configured delay d (the gap H - d assumes a chunk arrives d ticks after
its request); the clock makes each chunk arrive after a delay drawn from the model, so a chunk can be
late (a deadline miss; with zero margin the buffer runs dry and the robot holds its last command):

* ``fixed``: exactly d (the paper's accounting; the default);
* ``jitter``: round(d * exp(sigma * N(0, 1))), at least 1: lognormal around d;
* ``spikes``: d, or with probability ``spike_prob`` round(spike_factor * d) (a GC pause, a clock drop,
  another process on the GPU);
* ``trace``: the measured delays of ``trace`` (ticks), in order, cycled.

Each trial seeds its own generator, so the same seed draws the same delays. The estimator's compute
time can follow a model too (``Runtime(estimator_latency=...)``: planned 1 tick, the evaluation fits in
the tick it runs in); an evaluation that outlasts its 15 Hz slot costs the next slot (counted).

Usage:
    model = LatencyModel(LatencyConfig(kind="jitter", sigma=0.3), seed=1000)
    model.sample(5)   # e.g. 6
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LATENCY_KINDS: tuple[str, ...] = ("fixed", "jitter", "spikes", "trace")


@dataclass(frozen=True)
class LatencyConfig:
    """The latency model of simulated inference (``latency.*`` keys of replay and benchmark).

    Attributes:
        kind: ``fixed``, ``jitter``, ``spikes`` or ``trace``.
        sigma: ``jitter``: standard deviation of log(delay / d).
        spike_prob: ``spikes``: probability that an inference is a spike.
        spike_factor: ``spikes``: a spike's delay as a multiple of d.
        trace: ``trace``: measured delays in control ticks, replayed in order (cycled).
    """

    kind: str = "fixed"
    sigma: float = 0.3
    spike_prob: float = 0.1
    spike_factor: float = 3.0
    trace: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.kind not in LATENCY_KINDS:
            raise ValueError(f"config key 'latency.kind': {self.kind!r}, expected one of {list(LATENCY_KINDS)}")
        if self.kind == "trace" and (not self.trace or min(self.trace) < 0):
            raise ValueError("config key 'latency.trace': latency.kind=trace needs a non-empty list of delays >= 0")
        if not (self.sigma >= 0 and 0 <= self.spike_prob <= 1 and self.spike_factor >= 0):
            raise ValueError(f"config keys 'latency.*': sigma {self.sigma} >= 0, spike_prob {self.spike_prob} in "
                             f"[0, 1] and spike_factor {self.spike_factor} >= 0 expected")

    @property
    def is_fixed(self) -> bool:
        return self.kind == "fixed"


class LatencyModel:
    """Draws per-inference delays (control ticks) from a :class:`LatencyConfig`, seeded.

    Args:
        cfg: The model.
        seed: Seed of this trial's generator.
        stream: Separates independent draws of one seed (the policy's delays and the estimator's).
    """

    def __init__(self, cfg: LatencyConfig, seed: int = 0, stream: int = 7919):
        self.cfg = cfg
        self._rng = np.random.default_rng([int(seed), int(stream)])
        self._next = 0
        self.sampled: list[int] = []

    def sample(self, planned: int) -> int:
        """The delay of the next inference given the planned d (recorded in :attr:`sampled`)."""
        cfg = self.cfg
        if cfg.kind == "fixed":
            delay = int(planned)
        elif cfg.kind == "jitter":
            delay = max(1, int(round(planned * math.exp(cfg.sigma * float(self._rng.standard_normal())))))
        elif cfg.kind == "spikes":
            spike = float(self._rng.random()) < cfg.spike_prob
            delay = int(round(cfg.spike_factor * planned)) if spike else int(planned)
        else:
            delay = int(cfg.trace[self._next % len(cfg.trace)])
            self._next += 1
        self.sampled.append(delay)
        return delay


#: The stream of the estimator's draws (``LatencyModel(cfg, seed, stream=ESTIMATOR_STREAM)``).
ESTIMATOR_STREAM = 104723
