"""Stage timings: the wall time of each stage of a job, as reports give them."""

from __future__ import annotations

import numbers
import time
from collections.abc import Callable, Mapping


class Clock:
    """Wall time between successive :meth:`lap` calls, in seconds rounded to
    0.1 ms, in ``timings`` by stage name; ``on_lap(name, seconds)`` is told
    of each one."""

    def __init__(self, on_lap: Callable[[str, float], None] | None = None) -> None:
        self.timings: dict[str, float] = {}
        self._on_lap = on_lap
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = round(now - self._t, 4)
        self._t = now
        if self._on_lap is not None:
            self._on_lap(name, self.timings[name])


def stage_seconds(timings: Mapping) -> list[float]:
    """The wall times of a job's stages, whose sum is its total: the
    top-level numbers of ``timings`` (a stage's parts, such as
    ``"match.dense_matching"``, are inside its own entry, and ``"total"`` is
    the sum itself)."""
    return [float(v) for k, v in timings.items() if "." not in k and k != "total" and isinstance(v, numbers.Real)]
