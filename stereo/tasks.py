"""Independent tasks run on an executor or in this process, each failure named.

Owns :func:`run_tasks`, which the tiled run's three stages (the dense
matching, the triangulation and the DEM, each by tiles) share: apply a
picklable function to every task on an executor of
:mod:`stereo.batch.executor` (whose ``map_unordered`` it calls), or here
when there is none, and turn a task the executor reports failed into one
error that says which task it was. Apart from :mod:`stereo.batch`, whose
package imports the run, so that the stages can import it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

from stereo.errors import StereoError


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], executor, where: Callable[[int], str]
              ) -> Iterator[tuple[int, Any]]:
    """``(index, result)`` of ``fn`` on every task as each ends: on
    ``executor`` (its ``map_unordered``, any order) or, when None, in this
    process in order. A task the executor reports failed raises
    :class:`~stereo.errors.StereoError` ``"<where(index)> failed: <reason>"``
    (in this process the task's own error propagates)."""
    if executor is None:
        for i, task in enumerate(tasks):
            yield i, fn(task)
        return
    for i, result, error in executor.map_unordered(fn, tasks):
        if error is not None:
            raise StereoError(f"{where(i)} failed: {error}")
        yield i, result
