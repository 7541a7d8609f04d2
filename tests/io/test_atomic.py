"""All-or-nothing output folders and files (stereo.io.atomic)."""

from __future__ import annotations

import os

import pytest

from stereo.errors import InputError, InputFileError
from stereo.io.atomic import atomic_output_dir, atomic_write_bytes, atomic_write_text, check_output_dir


def siblings(parent):
    return sorted(p.name for p in parent.iterdir())


def test_success_renames_the_temporary_folder_into_place(tmp_path):
    out = tmp_path / "out"
    with atomic_output_dir(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(f".out.tmp-{os.getpid()}-")
        assert not out.exists()
        (tmp / "dem.tif").write_text("grid")
    assert (out / "dem.tif").read_text() == "grid"
    assert siblings(tmp_path) == ["out"]


def test_new_folder_gets_ordinary_permissions(tmp_path):
    reference = tmp_path / "reference"
    reference.mkdir()
    with atomic_output_dir(tmp_path / "out"):
        pass
    assert (tmp_path / "out").stat().st_mode == reference.stat().st_mode


def test_exception_leaves_neither_output_nor_temporary(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="stage failed"):
        with atomic_output_dir(out) as tmp:
            (tmp / "partial.csv").write_text("u_left\n")
            raise RuntimeError("stage failed")
    assert siblings(tmp_path) == []


def test_existing_output_without_force_raises_before_the_body(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    ran = []
    with pytest.raises(InputError, match=r"out: output folder exists; use --force to overwrite"):
        with atomic_output_dir(out):
            ran.append(True)
    assert ran == [] and (out / "old.txt").read_text() == "old"
    assert siblings(tmp_path) == ["out"]
    with pytest.raises(InputError, match="use --force"):
        check_output_dir(out)


def test_force_replaces_the_old_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with atomic_output_dir(out, force=True) as tmp:
        assert (out / "old.txt").exists()  # the old result stays until the new one is complete
        (tmp / "new.txt").write_text("new")
    assert siblings(out) == ["new.txt"]
    assert siblings(tmp_path) == ["out"]


def test_force_with_failure_keeps_the_old_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(ValueError):
        with atomic_output_dir(out, force=True):
            raise ValueError("bad input")
    assert siblings(out) == ["old.txt"] and siblings(tmp_path) == ["out"]


def test_output_that_appears_during_the_run_is_not_clobbered(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(InputError, match="output folder exists"):
        with atomic_output_dir(out):
            out.mkdir()
    assert siblings(tmp_path) == ["out"]


def test_a_file_is_never_replaced(tmp_path):
    target = tmp_path / "out"
    target.write_text("precious")
    with pytest.raises(InputError, match="is not a folder"):
        check_output_dir(target, force=True)
    assert target.read_text() == "precious"


def test_missing_parents_are_created_and_check_returns_the_path(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    assert check_output_dir(str(out)) == out
    with atomic_output_dir(out) as tmp:
        (tmp / "x").write_text("1")
    assert (out / "x").exists()


def test_unwritable_parent_is_an_input_file_error(tmp_path):
    parent = tmp_path / "file"
    parent.write_text("not a folder")
    with pytest.raises(InputFileError, match="cannot create the output folder"):
        with atomic_output_dir(parent / "out"):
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
