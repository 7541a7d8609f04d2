"""Messages, progress bars and the flags every subcommand shares, on stderr.

A bar appears only when stderr is a terminal; otherwise (logs, CI, batches)
messages are plain lines. ``--quiet`` silences both.

``--verbose`` (:mod:`stereo.cli.flags`) adds details through :mod:`logging`:
the ``stereo`` logger at level INFO, set up by :func:`configure_logging`,
each line ``stereo: ...`` on stderr as the other messages, written through
the bar when one is shown.
"""

from __future__ import annotations

import logging
import sys

from tqdm import tqdm

LOGGER = "stereo"


class _BarHandler(logging.Handler):
    """Log records as ``stereo: message`` lines on stderr, through tqdm so
    that a progress bar on the terminal is redrawn below them."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(f"stereo: {self.format(record)}", file=sys.stderr)
        except Exception:  # noqa: BLE001 -- logging's rule: a failing handler must not raise
            self.handleError(record)


def configure_logging(quiet: bool = False, verbose: bool = False) -> None:
    """The ``stereo`` logger's level and handler for one command: INFO with
    ``verbose``, ERROR with ``quiet``, else WARNING."""
    logger = logging.getLogger(LOGGER)
    logger.setLevel(logging.ERROR if quiet else logging.INFO if verbose else logging.WARNING)
    logger.handlers = [h for h in logger.handlers if not isinstance(h, _BarHandler)] + [_BarHandler()]
    logger.propagate = False


def verbose_log() -> logging.Logger:
    """The logger the commands' ``--verbose`` details go to."""
    return logging.getLogger(f"{LOGGER}.cli")


class Reporter:
    """``say`` prints one ``stereo: ...`` line; ``bar`` opens a progress bar
    (once, and only on a terminal) through which later lines are written."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.progress: tqdm | None = None

    def say(self, message: str) -> None:
        if self.quiet:
            return
        if self.progress is not None:
            self.progress.write(f"stereo: {message}", file=sys.stderr)
        else:
            print(f"stereo: {message}", file=sys.stderr, flush=True)

    def bar(self, total: int, desc: str, unit: str) -> tqdm | None:
        if self.progress is None and not self.quiet and sys.stderr.isatty():
            # No rate or ETA: the stages (and pairs) of a job take very different times.
            self.progress = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                                 bar_format="{desc}: {n_fmt}/{total_fmt} {unit}s |{bar}| {elapsed}{postfix}")
        return self.progress

    def advance(self, done: int, total: int, desc: str, unit: str, postfix: str) -> bool:
        """Move the bar (opened on the first call) to ``done`` of ``total``
        with ``postfix``; False when no bar is shown."""
        bar = self.bar(total, desc, unit)
        if bar is None:
            return False
        bar.n = done
        bar.set_postfix_str(postfix)
        return True

    def close(self) -> None:
        if self.progress is not None:
            self.progress.close()
