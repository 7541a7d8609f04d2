"""Messages and progress bars on stderr, shared by the long-running commands.

A bar appears only when stderr is a terminal; otherwise (logs, CI, batches)
messages are plain lines. ``--quiet`` silences both.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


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
