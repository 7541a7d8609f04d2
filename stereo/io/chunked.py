"""Files written chunk by chunk, whole or absent.

Owns :class:`ChunkedWriter`, the life the point-cloud and match-table writers share
(:class:`stereo.io.ply.PlyWriter`, :class:`stereo.io.las.LasWriter`, :class:`stereo.io.matches.MatchesWriter`), so
that a tiled run can write what it makes tile by tile and never hold a whole cloud: a context manager whose
``append`` writes the next chunk and whose :meth:`~ChunkedWriter.close` finishes the file with what is known only at
the end (counts, bounds). A failure to write, or an exception in the ``with`` body, closes and removes every file the
writer made, its target and its temporaries, so no part of a file is left behind.

The target must not exist: the writers write into a run's new temporary folder
(:func:`stereo.io.atomic.atomic_output_dir`, which the caller provides) and never replace a file they did not make.
Temporaries are hidden files beside the target, so they go where the target goes and are swept with that folder.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from stereo.errors import InputError, InputFileError


class ChunkedWriter:
    """Base of the chunk writers.

    A subclass checks its arguments, then makes its files inside ``with self._writing():`` with :meth:`_create`
    (the target, or a file that becomes it) and :meth:`_temporary` (removed at close), writes each chunk inside
    ``with self._writing():`` after checking it, and finishes the file in :meth:`_finish`. A chunk that fails its
    checks raises :class:`InputError` and writes nothing: the file stays as it was.
    """

    kind = "file"  # the file's format, in messages
    _errors: tuple[type[BaseException], ...] = (OSError,)  # the failures of a write, reported as InputFileError

    def __init__(self, path):
        self.path = Path(path)
        self._made: list[Path] = []  # every file made, removed on failure
        self._temporaries: list[Path] = []  # those removed at close too
        self._handles: list[BinaryIO] = []
        self._state = "open"  # then "closed" (finished) or "aborted" (its files removed)
        if self.path.exists() or self.path.is_symlink():
            raise InputFileError(f"{self.path}: exists; a {self.kind} writer makes a new file and replaces none")

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """Run a write; any exception in it aborts the writer, and one of :attr:`_errors` becomes an
        :class:`InputFileError` naming the target."""
        if self._state != "open":
            raise InputError(f"{self.path}: the {self.kind} writer is {self._state}; it writes no more")
        try:
            yield
        except BaseException as exc:  # an interrupt in the middle of a write leaves no part of a file either
            reason = self._reason(exc)
            self.abort()
            if isinstance(exc, self._errors):
                raise InputFileError(f"{self.path}: cannot write {self.kind} ({reason})") from None
            raise

    def _reason(self, exc: BaseException) -> str:
        """What made a write fail, for its message."""
        return getattr(exc, "strerror", None) or str(exc)

    def _create(self, path: Path, mode: str = "xb") -> BinaryIO:
        """Open the new file ``path`` (exclusive creation: an existing file is never replaced)."""
        fh = open(path, mode)
        self._made.append(path)
        self._handles.append(fh)
        return fh

    def _temporary(self) -> BinaryIO:
        """Open a new hidden file beside the target, removed when the writer closes."""
        fd, name = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.part-")
        self._made.append(Path(name))
        self._temporaries.append(Path(name))
        fh = open(fd, "wb+")
        self._handles.append(fh)
        return fh

    def _finish(self) -> None:
        """Complete the target from what the chunks left (the subclass's)."""

    def close(self) -> Path:
        """Finish the file, close it and remove the temporaries; the target's path. Closing twice is harmless."""
        if self._state != "closed":
            with self._writing():
                self._finish()
                for fh in self._handles:
                    fh.close()  # a buffered write that fails at the last flush is a failure of the writer too
            self._state = "closed"
            for path in self._temporaries:
                path.unlink(missing_ok=True)
        return self.path

    def abort(self) -> None:
        """Close and remove every file the writer made; after it, the writer takes no chunk."""
        self._state = "aborted"
        for fh in self._handles:
            with contextlib.suppress(OSError):
                fh.close()
        for path in self._made:
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
