"""Camera frames rendered on demand: an observation's ``images`` mapping that renders (or converts)
a camera only when something reads it, at most once.

A closed-loop trial needs pixels only on the ticks an inference starts or the estimator scores
(every second tick for the event methods, every fifth or fewer for the fixed gaps without an
estimator), while the world steps every tick. Rendering the rest is most of a trial's non-policy
time. A frame belongs to the world state of its tick: reading it after the world stepped on raises
(:class:`StaleFrameError`) instead of rendering the wrong scene, so a consumer that keeps an
observation for later (a wall-clock worker thread) must read its frames first or use eager images.

Usage:
    images = LazyFrames({"front": lambda: render("front")}, alive=lambda: world.steps == 7)
    images["front"]          # rendered now, cached
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

import numpy as np


class StaleFrameError(RuntimeError):
    """A lazy frame read after the world moved past the tick it belongs to."""


class LazyFrames(Mapping):
    """``{camera: uint8 HWC}`` whose values are produced on first read.

    Args:
        makers: camera -> zero-argument callable returning the frame.
        alive: Returns whether the frames may still be produced (the world is at their tick).
    """

    def __init__(self, makers: dict[str, Callable[[], np.ndarray]], alive: Callable[[], bool]):
        self._makers, self._alive = dict(makers), alive
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, cam: str) -> np.ndarray:
        if cam not in self._cache:
            maker = self._makers[cam]  # KeyError for an unknown camera, as a dict
            if not self._alive():
                raise StaleFrameError(f"camera {cam!r}: frame read after the world stepped past its tick "
                                      "(read lazy frames in the tick they belong to)")
            self._cache[cam] = maker()
        return self._cache[cam]

    def __contains__(self, cam: object) -> bool:  # (Mapping's would produce the frame to answer)
        return cam in self._makers

    def __iter__(self) -> Iterator[str]:
        return iter(self._makers)

    def __len__(self) -> int:
        return len(self._makers)

    @property
    def produced(self) -> list[str]:
        """The cameras produced so far."""
        return list(self._cache)


def mapped(frames: Mapping, fn: Callable[[np.ndarray], np.ndarray]) -> Mapping:
    """``{cam: fn(frames[cam])}``, lazily when ``frames`` is lazy (each camera converted on first read)."""
    if isinstance(frames, LazyFrames):
        return LazyFrames({cam: (lambda c=cam: fn(frames[c])) for cam in frames}, alive=frames._alive)
    return {cam: fn(img) for cam, img in frames.items()}
