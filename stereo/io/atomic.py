"""All-or-nothing outputs: an output folder, or one file, appears complete or
not at all.

Owns :func:`check_output_dir` (the early ``--force`` check),
:func:`atomic_output_dir` (build a folder under a temporary sibling name,
rename it into place on success) and :func:`atomic_write_bytes` /
:func:`atomic_write_text` (a temporary file in the same folder, then
``os.replace``). Same-folder temporaries keep every rename on one file
system, where it is atomic.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

from stereo.errors import InputError, InputFileError


def check_output_dir(out, force: bool = False) -> Path:
    """``out`` as a Path, after checking that it may be (over)written.

    Call it before any work so that a run does not fail at its end.
    Raises :class:`InputError` if ``out`` exists and ``force`` is false, or
    if it exists and is not a folder (a file is never replaced).
    """
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not force:
            raise InputError(f"{out}: output folder exists; use --force to overwrite")
        if not out.is_dir() or out.is_symlink():
            raise InputError(f"{out}: exists and is not a folder; refusing to replace it")
    return out


def _sibling(target: Path, tag: str, make_dir: bool) -> Path:
    """Create a new hidden sibling ``.<name>.<tag>-<pid>-<random>`` of ``target``
    (a folder, or an empty file opened with default permissions)."""
    while True:
        candidate = target.with_name(f".{target.name}.{tag}-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            if make_dir:
                os.mkdir(candidate)  # mode 0o777 less the umask, as for any new folder
            else:
                os.close(os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return candidate
        except FileExistsError:
            continue


def _commit(tmp: Path, out: Path, force: bool) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` (with ``force``) is
    renamed aside first and deleted only once the new folder is in place."""
    check_output_dir(out, force)  # the folder may have appeared while the run worked
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
        os.rename(out, old)
    try:
        os.rename(tmp, out)
    except OSError:
        if old is not None:
            os.rename(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_output_dir(out, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder next to ``out``; on success it becomes ``out``.

    The temporary sibling is ``.<name>.tmp-<pid>-<random>``. On any exception
    in the body it is removed and the exception propagates; ``out`` is then
    untouched. An existing ``out`` without ``force`` raises
    :class:`InputError` before the body runs; with ``force`` it is replaced
    (renamed aside, the new folder renamed in, the old one deleted).
    """
    out = check_output_dir(out, force)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = _sibling(out, "tmp", make_dir=True)
    except OSError as exc:
        raise InputFileError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        _commit(tmp, out, force)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and not isinstance(exc, InputError):
            raise InputFileError(f"{out}: cannot move the finished output into place ({exc.strerror or exc})") from None
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``:
    readers see the old file or the complete new one, never a part."""
    path = Path(path)
    tmp = None
    try:
        tmp = _sibling(path, "tmp", make_dir=False)
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise InputFileError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return path


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded with ``encoding``."""
    return atomic_write_bytes(path, text.encode(encoding))
