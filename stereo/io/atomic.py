"""All-or-nothing outputs that never touch what the program did not make.

Owns :class:`OutputKind` (what a folder made by one of the program's
commands looks like, so that ``--force`` replaces only such a folder),
:func:`check_output_dir` (the early check of ``--out``: may it be written or
replaced), :func:`check_output_writable` and :func:`check_free_space` (before
any work), :func:`sweep_stale_temporaries` (the temporaries of killed runs),
:func:`atomic_output_dir` (build a folder under a temporary sibling name,
rename it into place on success) and :func:`atomic_write_bytes` /
:func:`atomic_write_text` / :func:`write_text` (whole files, a failure naming
the file). Same-folder temporaries keep every rename on one file system,
where it is atomic.

A temporary folder is ``.<name>.tmp-<pid>-<hex>`` and holds the marker
:data:`PARTIAL_MARKER` (host and pid of its maker) until it is in place; an
output being replaced is renamed aside to ``.<name>.old-<pid>-<hex>`` and
deleted once the new one is in place. A run killed in between leaves them;
the next run into the same parent removes those whose maker is dead and
which are recognisably the program's (the marker, or for ``.old`` a folder
of its kind).
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import re
import secrets
import shutil
import socket
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from stereo.errors import InputError, InputFileError

PARTIAL_MARKER = ".stereo-partial"
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.(?P<tag>tmp|old)-(?P<pid>\d+)-[0-9a-f]{8}")


@dataclass(frozen=True)
class OutputKind:
    """The folders one command makes, recognised before ``--force`` replaces one.

    ``what`` names such a folder in messages ("a `stereo run` output"),
    ``maker`` the command ("`stereo run`"). ``marker`` is a JSON file (a path inside the folder) that every such
    folder has, holding an object with the keys ``marker_keys``; ``names``
    are the ``fnmatch`` patterns of every path (relative, ``/``-separated)
    the command writes inside it. A folder is of this kind when its marker
    reads and every path in it matches a pattern.
    """

    what: str
    maker: str
    marker: str
    marker_keys: tuple[str, ...]
    names: tuple[str, ...]

    def marker_reads(self, folder: Path) -> bool:
        """Whether ``folder``'s marker is a JSON object with the marker keys."""
        try:
            data = json.loads((folder / self.marker).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return False
        return isinstance(data, dict) and all(key in data for key in self.marker_keys)

    def foreign_path(self, folder: Path) -> str | None:
        """The first path inside ``folder`` that this kind does not write (None when all are its own)."""
        for root, dirs, files in os.walk(folder):
            base = Path(root).relative_to(folder)
            for name in sorted(dirs) + sorted(files):
                rel = (base / name).as_posix()
                own = name == PARTIAL_MARKER or any(fnmatch.fnmatchcase(rel, p) for p in self.names)
                inside = name in dirs and any(p.startswith(rel + "/") for p in self.names)
                if not (own or inside) or (name in dirs and os.path.islink(Path(root) / name)):
                    return rel
        return None

    def refusal(self, folder: Path) -> str | None:
        """Why ``folder`` may not be replaced as a folder of this kind (None
        when it may: it is of this kind, or empty)."""
        if not any(folder.iterdir()):
            return None
        if not self.marker_reads(folder):
            return f"is not {self.what} (no readable {self.marker})"
        foreign = self.foreign_path(folder)
        if foreign is not None:
            return f"holds {foreign}, which {self.maker} does not write"
        return None


def _absolute(path) -> Path:
    """``path`` made absolute and normalised (``.`` and ``..`` folded), links kept."""
    return Path(os.path.abspath(os.fspath(path)))


def _within(path: Path, folder: Path) -> bool:
    return path == folder or folder.is_relative_to(path)


def check_output_dir(out, force: bool = False, *, kind: OutputKind, protect: Iterable = ()) -> Path:
    """``out`` as an absolute Path, after checking that it may be written or replaced.

    Call it before any work so that a run does not fail at its end. Raises
    :class:`InputError` when ``out`` exists and ``force`` is false; when it
    is not a folder (a file is never replaced); and, with ``force``, when it
    is the current folder, one of the ``protect`` paths (the pair folder, the
    config file) or an ancestor of one, or neither empty nor a folder of
    ``kind`` (see :meth:`OutputKind.refusal`).
    """
    shown, out = out, _absolute(out)
    if out.parent == out:
        raise InputError(f"{shown}: is the root of the file system; choose a folder for --out")
    exists = out.exists() or out.is_symlink()
    for what, path in (("the current folder", Path.cwd()), *((f"{p} (an input of this run)", p) for p in protect)):
        if exists and _within(Path(os.path.realpath(out)), Path(os.path.realpath(path))):
            raise InputError(f"{shown}: is or contains {what}; refusing to write the output there "
                             "(choose a new folder for --out)")
    if exists:
        if not out.is_dir() or out.is_symlink():
            raise InputError(f"{shown}: exists and is not a folder; refusing to replace it")
        if not force:
            raise InputError(f"{shown}: output folder exists; use --force to overwrite")
        why = kind.refusal(out)
        if why is not None:
            raise InputError(f"{shown}: {why}; --force replaces only {kind.what} (move it away or choose "
                             "another --out)")
    return out


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path.parent != path:
        path = path.parent
    return path


def _output_parent(out: Path) -> Path:
    """The nearest existing ancestor of ``out``'s parent, which must be a folder."""
    where = _nearest_existing(out.parent)
    if not where.is_dir():
        raise InputFileError(f"{out}: cannot create the output folder ({where} is not a folder)")
    return where


def check_output_writable(out) -> None:
    """Raise :class:`InputFileError` unless a folder can be made beside ``out``
    (``out``'s missing parents count as made).

    A probe folder is created and removed in the nearest existing ancestor,
    so permissions, read-only file systems and a file where a folder should
    be are all found before any work.
    """
    out = _absolute(out)
    where = _output_parent(out)
    try:
        _sibling(where / "probe", "tmp", make_dir=True).rmdir()
    except OSError as exc:
        raise InputFileError(f"{out}: cannot write in {where} ({exc.strerror or exc})") from None


def check_free_space(out, need_bytes: int, what: str = "the output") -> None:
    """Raise :class:`InputFileError` unless the disk ``out`` goes on has
    ``need_bytes`` free; ``what`` names what needs them in the message."""
    out = _absolute(out)
    where = _output_parent(out)
    free = shutil.disk_usage(where).free
    if free < need_bytes:
        raise InputFileError(f"{out}: {what} needs about {need_bytes / 1e6:.0f} MB and {where} has "
                             f"{free / 1e6:.0f} MB free")


def _maker_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but another user's
        return True
    return True


def _left_by_dead_run(path: Path, tag: str, pid: int, kind: OutputKind) -> bool:
    """Whether ``path`` is one of the program's temporaries whose maker is dead."""
    if not path.is_dir() or path.is_symlink():
        return False
    if tag == "old":
        return not _maker_alive(pid) and kind.refusal(path) is None
    try:
        host, _, made_by = (path / PARTIAL_MARKER).read_text(encoding="utf-8").partition(" ")
    except (OSError, UnicodeDecodeError):
        return False
    return host == socket.gethostname() and made_by.strip() == str(pid) and not _maker_alive(pid)


def sweep_stale_temporaries(out, kind: OutputKind) -> list[Path]:
    """Remove the temporaries that killed runs left beside ``out``; return them.

    Only ``.<out name>.tmp-*`` folders with this host's marker and ``.<out
    name>.old-*`` folders of ``kind``, whose maker is no longer running, are
    removed; anything else is left alone.
    """
    out = _absolute(out)
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return []
    swept = []
    for path in entries:
        m = _TEMPORARY.fullmatch(path.name)
        if m and m["name"] == out.name and _left_by_dead_run(path, m["tag"], int(m["pid"]), kind):
            shutil.rmtree(path, ignore_errors=True)
            swept.append(path)
    return swept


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


def _commit(tmp: Path, out: Path, force: bool, kind: OutputKind, protect: tuple) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` (with ``force``) is
    renamed aside first and deleted only once the new folder is in place."""
    check_output_dir(out, force, kind=kind, protect=protect)  # it may have appeared while the run worked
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
    (out / PARTIAL_MARKER).unlink(missing_ok=True)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_output_dir(out, force: bool = False, *, kind: OutputKind, protect: Iterable = ()) -> Iterator[Path]:
    """Yield a temporary folder next to ``out``; on success it becomes ``out``.

    The temporary sibling is ``.<name>.tmp-<pid>-<random>``. On any exception
    in the body it is removed, with the parents this call created, and the
    exception propagates (an :class:`OSError` as an :class:`InputFileError`
    naming the file); ``out`` is then untouched. ``out`` is checked by
    :func:`check_output_dir` (``force``, ``kind``, ``protect``) before the
    body runs and again before it is replaced.
    """
    protect = tuple(protect)
    out = check_output_dir(out, force, kind=kind, protect=protect)
    sweep_stale_temporaries(out, kind)
    first_missing = None
    try:
        missing = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
        first_missing = missing[-1] if missing else None
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = _sibling(out, "tmp", make_dir=True)
        (tmp / PARTIAL_MARKER).write_text(f"{socket.gethostname()} {os.getpid()}\n", encoding="utf-8")
    except OSError as exc:
        _remove_made_parents(out, first_missing)
        raise InputFileError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
    try:
        yield tmp
        _commit(tmp, out, force, kind, protect)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_made_parents(out, first_missing)
        if isinstance(exc, OSError) and not isinstance(exc, InputError):
            where = exc.filename or out
            raise InputFileError(f"{where}: cannot write the output ({exc.strerror or exc})") from None
        raise


def _remove_made_parents(out: Path, first_missing: Path | None) -> None:
    """Remove the (empty) parents of ``out`` up to ``first_missing``, which a failed call made."""
    if first_missing is None:
        return
    for parent in (out.parent, *out.parent.parents):
        with contextlib.suppress(OSError):
            parent.rmdir()
        if parent == first_missing:
            return


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8, see :func:`_utf8`) to ``path``, a failure (a full disk) raising
    :class:`InputFileError` naming the file. For files inside an
    :func:`atomic_output_dir`, which is whole or absent anyway."""
    path = Path(path)
    try:
        path.write_bytes(_utf8(text))
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return path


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


def _utf8(text: str) -> bytes:
    """``text`` as UTF-8; the bytes of a file name that is not UTF-8 (which
    Python keeps as lone surrogates) become U+FFFD, so the file is valid text."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace").encode("utf-8")


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` as UTF-8 (see :func:`_utf8`)."""
    return atomic_write_bytes(path, _utf8(text))
