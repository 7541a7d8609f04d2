"""Progress within a stage: what a long stage tells whoever shows it.

The stages themselves report through :class:`stereo.timing.Clock`; within the
dense stage, which takes most of a run, :func:`tell` says which pyramid level
(or tile) is running. A command that shows progress installs a listener for
the duration of a job with :func:`listening`; without one, :func:`tell` does
nothing. A context variable, not an argument threaded through every stage,
since only the command line shows it and the matcher's signatures stay the
numerical ones.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextvars import ContextVar

_LISTENER: ContextVar[Callable[[str], None] | None] = ContextVar("stereo_progress", default=None)


@contextlib.contextmanager
def listening(listener: Callable[[str], None]) -> Iterator[None]:
    """Send :func:`tell`'s messages to ``listener`` within the ``with`` block."""
    token = _LISTENER.set(listener)
    try:
        yield
    finally:
        _LISTENER.reset(token)


def current_listener() -> Callable[[str], None] | None:
    """The listener installed now, for a stage that adds to its messages."""
    return _LISTENER.get()


def tell(message: str) -> None:
    """Tell the listener, if any, what is running now (e.g. ``"level 2 of 4"``)."""
    listener = _LISTENER.get()
    if listener is not None:
        listener(message)
