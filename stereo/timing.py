"""Stage timings: the wall time of each stage of a job, as reports give them."""

from __future__ import annotations

import time
from collections.abc import Callable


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
