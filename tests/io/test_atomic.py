"""All-or-nothing output folders and files (stereo.io.atomic)."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys

import pytest

from stereo.errors import InputError, InputFileError
from stereo.io.atomic import (
    PARTIAL_MARKER,
    OutputKind,
    atomic_output_dir,
    atomic_write_bytes,
    atomic_write_text,
    check_output_dir,
    check_free_space,
    check_output_writable,
    sweep_stale_temporaries,
    write_text,
)

KIND = OutputKind(what="a test output", maker="the test", marker="made.json", marker_keys=("by",),
                  names=("made.json", "*.txt", "sub/*.csv"))


def make_output(folder, *files):
    """A folder of KIND with ``files`` (paths relative to it) besides its marker."""
    folder.mkdir(parents=True)
    (folder / "made.json").write_text('{"by": "test"}')
    for name in files:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(name)
    return folder


def siblings(parent):
    return sorted(p.name for p in parent.iterdir())


def test_success_renames_the_temporary_folder_into_place(tmp_path):
    out = tmp_path / "out"
    with atomic_output_dir(out, kind=KIND) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(f".out.tmp-{os.getpid()}-")
        assert not out.exists()
        (tmp / "dem.tif").write_text("grid")
    assert (out / "dem.tif").read_text() == "grid"
    assert siblings(tmp_path) == ["out"]


def test_new_folder_gets_ordinary_permissions(tmp_path):
    reference = tmp_path / "reference"
    reference.mkdir()
    with atomic_output_dir(tmp_path / "out", kind=KIND):
        pass
    assert (tmp_path / "out").stat().st_mode == reference.stat().st_mode


def test_exception_leaves_neither_output_nor_temporary(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="stage failed"):
        with atomic_output_dir(out, kind=KIND) as tmp:
            (tmp / "partial.csv").write_text("u_left\n")
            raise RuntimeError("stage failed")
    assert siblings(tmp_path) == []


def test_existing_output_without_force_raises_before_the_body(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    ran = []
    with pytest.raises(InputError, match=r"out: output folder exists; use --force to overwrite"):
        with atomic_output_dir(out, kind=KIND):
            ran.append(True)
    assert ran == [] and (out / "old.txt").read_text() == "old"
    assert siblings(tmp_path) == ["out"]
    with pytest.raises(InputError, match="use --force"):
        check_output_dir(out, kind=KIND)


def test_force_replaces_the_old_folder(tmp_path):
    out = make_output(tmp_path / "out", "old.txt", "sub/a.csv")
    with atomic_output_dir(out, force=True, kind=KIND) as tmp:
        assert (out / "old.txt").exists()  # the old result stays until the new one is complete
        assert (tmp / PARTIAL_MARKER).exists()
        (tmp / "new.txt").write_text("new")
    assert siblings(out) == ["new.txt"]
    assert siblings(tmp_path) == ["out"]


def test_force_with_failure_keeps_the_old_folder(tmp_path):
    out = make_output(tmp_path / "out", "old.txt")
    with pytest.raises(ValueError):
        with atomic_output_dir(out, force=True, kind=KIND):
            raise ValueError("bad input")
    assert siblings(out) == ["made.json", "old.txt"] and siblings(tmp_path) == ["out"]


def test_force_replaces_an_empty_folder(tmp_path):
    (tmp_path / "out").mkdir()
    with atomic_output_dir(tmp_path / "out", force=True, kind=KIND) as work:
        write_text(work / "a.txt", "a")
    assert siblings(tmp_path / "out") == ["a.txt"]


def tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize("case, message", [
    ("no marker", "is not a test output (no readable made.json); --force replaces only a test output"),
    ("bad marker", "no readable made.json"),
    ("foreign file", "holds notes.md, which the test does not write"),
    ("foreign nested file", "holds sub/photo.jpg, which the test does not write"),
    ("foreign folder", "holds data, which the test does not write"),
])
def test_force_replaces_only_a_folder_of_its_kind(tmp_path, case, message):
    out = make_output(tmp_path / "out", "old.txt")
    if case == "no marker":
        (out / "made.json").unlink()
    elif case == "bad marker":
        (out / "made.json").write_text('{"other": 1}')
    elif case == "foreign file":
        (out / "notes.md").write_text("mine")
    elif case == "foreign nested file":
        (out / "sub").mkdir()
        (out / "sub" / "photo.jpg").write_text("mine")
    else:
        (out / "data").mkdir()
    before = tree(tmp_path)
    with pytest.raises(InputError, match=re.escape(message)):
        with atomic_output_dir(out, force=True, kind=KIND):
            pass
    assert tree(tmp_path) == before


def test_force_never_replaces_an_input_the_current_folder_or_their_ancestors(tmp_path, monkeypatch):
    parent = make_output(tmp_path / "parent", "a.txt")
    pair = make_output(parent / "pair", "b.txt")  # even a folder that looks like an output
    config = parent / "c.txt"
    config.write_text("config")
    before = tree(tmp_path)
    for out in (pair, parent):
        with pytest.raises(InputError, match=r"is or contains .*pair \(an input of this run\); refusing"):
            check_output_dir(out, force=True, kind=KIND, protect=[pair])
    with pytest.raises(InputError, match=r"c.txt \(an input of this run\)"):
        check_output_dir(parent, force=True, kind=KIND, protect=[config])
    monkeypatch.chdir(pair)
    for out in (".", "..", str(pair)):
        with pytest.raises(InputError, match="is or contains the current folder; refusing"):
            check_output_dir(out, force=True, kind=KIND)
    with pytest.raises(InputError, match="root of the file system"):
        check_output_dir("/", force=True, kind=KIND)
    assert tree(tmp_path) == before
    # A new folder inside the pair folder is fine: nothing there is replaced.
    assert check_output_dir("out", kind=KIND, protect=[pair]) == pair / "out"


def test_a_linked_folder_is_never_replaced(tmp_path):
    target = make_output(tmp_path / "target", "a.txt")
    (tmp_path / "out").symlink_to(target)
    with pytest.raises(InputError, match="not a folder"):
        check_output_dir(tmp_path / "out", force=True, kind=KIND)
    out = make_output(tmp_path / "out2")
    (out / "sub").symlink_to(target)
    with pytest.raises(InputError, match="holds sub, which"):
        check_output_dir(out, force=True, kind=KIND)
    assert tree(target) == ["a.txt", "made.json"]


def dead_pid():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def temporary(parent, name, tag, pid, marker=None):
    folder = parent / f".{name}.{tag}-{pid}-{os.urandom(4).hex()}"
    folder.mkdir()
    (folder / "dem.tif").write_text("partial")
    if marker is not None:
        (folder / PARTIAL_MARKER).write_text(marker)
    return folder


def test_temporaries_of_killed_runs_are_swept_and_nothing_else(tmp_path):
    host, dead = socket.gethostname(), dead_pid()
    gone = [temporary(tmp_path, "out", "tmp", dead, f"{host} {dead}\n")]
    old = make_output(tmp_path / f".out.old-{dead}-0123abcd", "x.txt")
    gone.append(old)
    kept = [
        temporary(tmp_path, "out", "tmp", os.getpid(), f"{host} {os.getpid()}\n"),  # a live run's
        temporary(tmp_path, "out", "tmp", dead + 100000, None),  # no marker: not ours
        temporary(tmp_path, "out", "tmp", dead, f"elsewhere {dead}\n"),  # another host's, on a shared disk
        temporary(tmp_path, "other", "tmp", dead, f"{host} {dead}\n"),  # another output's
        temporary(tmp_path, "out", "old", dead, None),  # not of the kind
    ]
    (tmp_path / f".out.tmp-{dead}-0123abce").write_text("a file")
    assert sorted(sweep_stale_temporaries(tmp_path / "out", KIND)) == sorted(gone)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in gone)
    # The next output into the same parent sweeps them too.
    stale = temporary(tmp_path, "out", "tmp", dead, f"{host} {dead}\n")
    with atomic_output_dir(tmp_path / "out", kind=KIND) as work:
        assert not stale.exists()
        write_text(work / "a.txt", "a")
    assert siblings(tmp_path / "out") == ["a.txt"]


def test_output_space_is_checked_before_any_work(tmp_path, monkeypatch):
    check_output_writable(tmp_path / "new" / "deeper" / "out")
    check_free_space(tmp_path / "new" / "deeper" / "out", 1000)
    assert siblings(tmp_path) == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputFileError, match=r"out: cannot create the output folder \(.*file is not a folder\)"):
        check_output_writable(tmp_path / "file" / "out")
    five_mb_free = shutil._ntuple_diskusage(10**9, 10**9 - 5 * 10**6, 5 * 10**6)
    monkeypatch.setattr("shutil.disk_usage", lambda _path: five_mb_free)
    with pytest.raises(InputFileError, match=r"out: the output needs about 20 MB and .* has 5 MB free"):
        check_free_space(tmp_path / "out", 20 * 10**6)
    assert siblings(tmp_path) == ["file"]


def test_a_failure_removes_the_parents_it_made_and_names_the_file(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(InputFileError, match=r"/dev/full: cannot write \(No space left on device\)"):
        with atomic_output_dir(out, kind=KIND):
            write_text("/dev/full", "x" * 10**6)
    with pytest.raises(InputFileError, match=r"missing.csv: cannot write the output"):
        with atomic_output_dir(out, kind=KIND) as work:
            open(work / "no" / "missing.csv", "w")
    assert siblings(tmp_path) == []


def test_output_that_appears_during_the_run_is_not_clobbered(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(InputError, match="output folder exists"):
        with atomic_output_dir(out, kind=KIND):
            out.mkdir()
    assert siblings(tmp_path) == ["out"]


def test_a_file_is_never_replaced(tmp_path):
    target = tmp_path / "out"
    target.write_text("precious")
    with pytest.raises(InputError, match="is not a folder"):
        check_output_dir(target, force=True, kind=KIND)
    assert target.read_text() == "precious"


def test_missing_parents_are_created_and_check_returns_the_path(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    assert check_output_dir(str(out), kind=KIND) == out
    with atomic_output_dir(out, kind=KIND) as tmp:
        (tmp / "x").write_text("1")
    assert (out / "x").exists()


def test_unwritable_parent_is_an_input_file_error(tmp_path):
    parent = tmp_path / "file"
    parent.write_text("not a folder")
    with pytest.raises(InputFileError, match="cannot create the output folder"):
        with atomic_output_dir(parent / "out", kind=KIND):
            pass


def test_atomic_write_replaces_whole_files(tmp_path):
    path = tmp_path / "batch.json"
    atomic_write_text(path, '{"a": 1}')
    atomic_write_bytes(path, b'{"a": 2}')
    assert path.read_text() == '{"a": 2}'
    assert siblings(tmp_path) == ["batch.json"]
    with pytest.raises(InputFileError, match="cannot write"):
        atomic_write_text(tmp_path / "missing" / "x.json", "{}")
    assert siblings(tmp_path) == ["batch.json"]
