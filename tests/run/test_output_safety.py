"""`stereo run` never deletes or overwrites what it did not make, finds an
unwritable or full output location before the work, and leaves nothing behind
when it is killed or the disk fills (issue 17)."""

from __future__ import annotations

import errno
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from stereo.cli.main import main
from stereo.io.atomic import PARTIAL_MARKER

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"


def snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every path below ``folder`` with its bytes (None for a folder)."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in folder.rglob("*")}


def stereo(capsys, *args) -> tuple[int, str]:
    """``stereo ARGS`` in this process: exit status and stderr."""
    status = main([str(a) for a in args])
    return status, capsys.readouterr().err


@pytest.fixture
def workspace(tmp_path):
    """``tmp_path/data/quick`` (a copy of the quick pair) beside ``tmp_path/data/notes.txt``."""
    data = tmp_path / "data"
    shutil.copytree(QUICK, data / "quick")
    (data / "notes.txt").write_text("the user's own file")
    return data


def assert_refused(capsys, args, words, untouched: Path):
    before = snapshot(untouched)
    status, err = stereo(capsys, *args)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("stereo: error: "), err
    for word in words:
        assert word in lines[0], lines[0]
    assert "Traceback" not in err
    assert snapshot(untouched) == before


def test_force_never_deletes_the_pair_folder_or_its_parent(capsys, workspace, tmp_path):
    pair = workspace / "quick"
    for out in (pair, workspace):
        assert_refused(capsys, ["run", pair, "--out", out, "--force"],
                       ["is or contains", "quick (an input of this run)", "refusing"], tmp_path)


def test_force_never_deletes_the_config_file(capsys, workspace, tmp_path):
    config = workspace / "cfg" / "run.yaml"
    config.parent.mkdir()
    config.write_text("matching:\n  window: 7\n")
    assert_refused(capsys, ["run", workspace / "quick", "--out", config.parent, "--force", "--config", config],
                   ["run.yaml (an input of this run)"], tmp_path)


def test_force_never_deletes_the_current_folder(capsys, workspace, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "a.txt").write_text("mine")
    monkeypatch.chdir(work)
    for out in (".", "..", str(work)):
        assert_refused(capsys, ["run", workspace / "quick", "--out", out, "--force"],
                       ["is or contains the current folder"], tmp_path)


def test_force_never_deletes_a_folder_of_other_files(capsys, workspace, tmp_path):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"\xff\xd8")
    assert_refused(capsys, ["run", workspace / "quick", "--out", out, "--force"],
                   ["photos: is not a `stereo run` output (no readable report.json)",
                    "--force replaces only a `stereo run` output"], tmp_path)


@pytest.fixture(scope="module")
def earlier_output(tmp_path_factory):
    """A finished run of the quick pair, without report.html."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    assert main(["run", str(QUICK), "--out", str(out), "--no-report", "--quiet"]) == 0
    return out


def test_force_replaces_an_earlier_output_but_not_one_with_a_user_file(capsys, earlier_output, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(earlier_output, out)
    (out / "report.json").write_text((out / "report.json").read_text().replace('"total"', '"total_was"'))
    status, err = stereo(capsys, "run", QUICK, "--out", out, "--force", "--no-report", "--quiet")
    assert status == 0, err
    assert '"total_was"' not in (out / "report.json").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (out / "my_notes.txt").write_text("mine")
    assert_refused(capsys, ["run", QUICK, "--out", out, "--force", "--no-report"],
                   ["out: holds my_notes.txt, which `stereo run` does not write"], tmp_path)


def test_unwritable_or_full_location_is_found_before_the_work(capsys, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    assert_refused(capsys, ["run", QUICK, "--out", tmp_path / "file" / "out"],
                   ["out: cannot create the output folder", "file is not a folder"], tmp_path)

    import stereo.run as run_module

    def no_matching(*_args, **_kwargs):
        raise AssertionError("the run went on to matching")

    monkeypatch.setattr(run_module, "match_pair", no_matching)
    monkeypatch.setattr("shutil.disk_usage", lambda _p: shutil._ntuple_diskusage(10**10, 10**10 - 10**6, 10**6))
    assert_refused(capsys, ["run", QUICK, "--out", tmp_path / "new" / "out"],
                   ["out: the output needs about", "has 1 MB free"], tmp_path)


class FullDisk:
    """A file whose every write fails as on a full disk."""

    def __init__(self, fh):
        self._fh = fh

    def write(self, _data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self._fh, name)


def test_a_full_disk_names_the_file_and_leaves_nothing(capsys, tmp_path, monkeypatch):
    import stereo.io.chunked as chunked

    def full_disk(path, *args, **kwargs):  # the chunk writers' open: the disk fills at matches.csv
        fh = open(path, *args, **kwargs)
        return FullDisk(fh) if isinstance(path, Path) and path.name == "matches.csv" else fh

    monkeypatch.setattr(chunked, "open", full_disk, raising=False)
    assert_refused(capsys, ["run", QUICK, "--out", tmp_path / "a" / "out", "--no-report"],
                   ["matches.csv: cannot write CSV (No space left on device)"], tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_killed_run_leaves_a_temporary_that_the_next_run_sweeps(tmp_path, earlier_output):
    out = tmp_path / "out"
    killer = textwrap.dedent(f"""
        import os, signal
        import stereo.run as run_module
        def die(*args, **kwargs):
            os.kill(os.getpid(), signal.SIGKILL)
        run_module.write_matches = die
        run_module.run_pair({str(QUICK)!r}, {str(out)!r}, write_report_html=False)
    """)
    killed = subprocess.run([sys.executable, "-c", killer], capture_output=True, timeout=300)
    assert killed.returncode == -9
    left = [p for p in tmp_path.iterdir() if p.name.startswith(".out.tmp-")]
    assert len(left) == 1 and (left[0] / PARTIAL_MARKER).read_text().split()[0] == socket.gethostname()
    # Someone else's hidden folder of the same pattern, without the marker, stays.
    foreign = tmp_path / f".out.tmp-{left[0].name.split('-')[1]}-deadbeef"
    foreign.mkdir()
    shutil.copytree(earlier_output, out)
    assert main(["run", str(QUICK), "--out", str(out), "--force", "--no-report", "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [foreign.name, "out"]
    assert not (out / PARTIAL_MARKER).exists()
