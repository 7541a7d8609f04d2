"""`stereo batch`: local processes and Dask, a failing pair, resume after kill -9, bad input."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.batch import find_pairs, open_executor, run_batch
from stereo.batch.batch import BATCH_CSV, BATCH_JSON, plan_job
from stereo.batch.executor import LocalExecutor
from stereo.batch.jobs import COLLECT, RUN, Job
from stereo.errors import ConfigError, InputError, StereoError
from stereo.io.geotiff import read_geotiff

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
# The quick sample pair scores about 92 % complete and 0.6 m NMAD (scripts/bench_run.py).
MIN_COMPLETENESS_PCT = 85.0
MAX_NMAD_M = 1.0


def copies(folder: Path, *names: str) -> list[Path]:
    """Copies of the quick sample pair under ``folder``, one per name."""
    folder.mkdir(parents=True, exist_ok=True)
    return [Path(shutil.copytree(QUICK, folder / name)) for name in names]


def corrupt(pair: Path) -> Path:
    """Truncate the pair's left image: it no longer decodes."""
    left = pair / "left.tif"
    left.write_bytes(left.read_bytes()[:3000])
    return pair


def cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "stereo", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=ROOT, check=False, **kwargs)


@pytest.fixture(scope="module")
def local_batch(tmp_path_factory):
    """Two good pairs and one corrupt one, on two local processes."""
    base = tmp_path_factory.mktemp("batch")
    *_, qbad = copies(base / "pairs", "qa", "qb", "qbad")
    corrupt(qbad)
    out = base / "out"
    result = run_batch([base / "pairs"], out, workers=2, report_html=False)
    return base / "pairs", out, result


def test_every_pair_gets_a_record_and_a_failure_stops_no_other(local_batch):
    _, out, result = local_batch
    by_name = {r["name"]: r for r in result.records}
    assert [r["name"] for r in result.records] == ["qa", "qb", "qbad"]
    assert result.tallies == {"ok": 2, "failed": 1, "skipped": 0, "pending": 0}
    assert "2 local processes" in result.executor
    bad = by_name["qbad"]
    assert bad["status"] == "failed" and "left.tif" in bad["reason"] and "\n" not in bad["reason"]
    assert bad["traceback"] is None  # a user's input error, not a bug
    assert not (out / "qbad").exists()
    for name in ("qa", "qb"):
        r = by_name[name]
        assert r["status"] == "ok" and r["ran_now"] and r["runs"] == 1
        assert r["eval"]["completeness_pct"] > MIN_COMPLETENESS_PCT
        assert 0.0 < r["eval"]["nmad_m"] < MAX_NMAD_M
        assert r["counts"]["points_kept"] > 1000 and r["timings_s"]["total"] > 0
        assert 0 < r["self_check"]["lr_agreement_pct"] <= 100 and r["self_check"]["roughness_m"] > 0
        assert r["peak_rss_mb"] > 50
        assert (out / name / "dem.tif").is_file() and not (out / name / "report.html").exists()
    # Two copies of one pair give one DEM: the runs are deterministic whichever worker ran them.
    (za, _), (zb, _) = read_geotiff(out / "qa" / "dem.tif"), read_geotiff(out / "qb" / "dem.tif")
    assert za.shape == zb.shape and ((za == zb) | (np.isnan(za) & np.isnan(zb))).all()


def test_batch_json_and_csv_say_the_same(local_batch):
    _, out, result = local_batch
    document = json.loads((out / BATCH_JSON).read_text())
    assert document["finished"] is not None and document["tallies"] == result.tallies
    assert [r["status"] for r in document["pairs"]] == ["ok", "ok", "failed"]
    with open(out / BATCH_CSV, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [row["name"] for row in rows] == ["qa", "qb", "qbad"]
    assert [row["status"] for row in rows] == ["ok", "ok", "failed"]
    assert float(rows[0]["eval.nmad_m"]) == pytest.approx(result.records[0]["eval"]["nmad_m"])
    assert rows[2]["reason"] == result.records[2]["reason"]


def test_same_arguments_again_run_nothing_and_retry_failed_reruns_the_failure(local_batch):
    pairs, out, _ = local_batch
    stamp = (out / "qa" / "report.json").stat().st_mtime_ns
    again = run_batch([pairs], out, workers=2, report_html=False)
    assert [(r["status"], r["ran_now"], r["runs"]) for r in again.records] == [
        ("skipped", False, 1), ("skipped", False, 1), ("failed", False, 1)]
    assert again.executor == "none"  # nothing was submitted: no pool was even started
    retried = run_batch([pairs], out, workers=2, report_html=False, retry_failed=True)
    assert [(r["status"], r["ran_now"], r["runs"]) for r in retried.records] == [
        ("skipped", False, 1), ("skipped", False, 1), ("failed", True, 2)]
    assert (out / "qa" / "report.json").stat().st_mtime_ns == stamp


def test_a_changed_config_reruns_and_an_unbatched_output_is_collected(local_batch, tmp_path):
    _, out, _ = local_batch
    shutil.copytree(out / "qa", tmp_path / "out" / "qa")  # a complete output, as `stereo run` leaves it
    pair = local_batch[0] / "qa"
    collected = run_batch([pair], tmp_path / "out", workers=1, report_html=False)
    record = collected.records[0]
    assert record["status"] == "skipped" and not record["ran_now"] and record["eval"]["nmad_m"] > 0
    config = tmp_path / "fill.yaml"
    config.write_text("dem:\n  fill_max_px: 3\n")
    changed = run_batch([pair], tmp_path / "out", config, workers=1, report_html=False)
    assert changed.records[0]["status"] == "ok" and changed.records[0]["ran_now"]
    report = json.loads((tmp_path / "out" / "qa" / "report.json").read_text())
    assert report["config"]["dem"]["fill_max_px"] == 3
    assert not list((tmp_path / "out").glob(".qa.*"))  # no temporary left beside it


def test_force_runs_a_complete_pair_again_but_never_replaces_a_foreign_folder(local_batch, tmp_path):
    pairs, out, _ = local_batch
    shutil.copytree(out / "qa", tmp_path / "qa")  # a complete output of the same config

    def job(where):
        return Job("qa", str(pairs / "qa"), str(tmp_path / where), None, report_html=False)

    assert plan_job(job("qa"), None, "", retry_failed=False).kind == COLLECT
    forced = plan_job(job("qa"), None, "", retry_failed=False, force=True)
    assert forced.kind == RUN and forced.force
    fresh = plan_job(job("new"), None, "", retry_failed=False, force=True)
    assert fresh.kind == RUN and not fresh.force
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("not a run")
    refused = plan_job(job("notes"), None, "", retry_failed=False, force=True)
    assert isinstance(refused, dict) and "is not a `stereo run` output" in refused["reason"]


def test_output_options_apply_to_every_pair_and_a_change_reruns(local_batch, tmp_path):
    pair = local_batch[0] / "qa"
    out = tmp_path / "out"
    first = run_batch([pair], out, workers=1, report_html=False, resolution=3.0, nodata=-9999.0)
    assert first.records[0]["status"] == "ok"
    dem, grid = read_geotiff(out / "qa" / "dem.tif")
    assert grid.resolution == 3.0 and np.isnan(dem).any()
    with tifffile.TiffFile(out / "qa" / "dem.tif") as tif:
        assert tif.pages[0].tags["GDAL_NODATA"].value.strip("\0") == "-9999.0"
    again = run_batch([pair], out, workers=1, report_html=False, resolution=3.0, nodata=-9999.0)
    assert again.records[0]["status"] == "skipped"
    other = run_batch([pair], out, workers=1, report_html=False, resolution=3.0)  # NaN nodata: another output
    assert other.records[0]["status"] == "ok" and other.records[0]["ran_now"]
    with tifffile.TiffFile(out / "qa" / "dem.tif") as tif:
        assert tif.pages[0].tags["GDAL_NODATA"].value.strip("\0") == "nan"
    with pytest.raises(StereoError, match="--crs"):
        run_batch([pair], out, workers=1, crs="EPSG:4326")


def test_dask_local_cluster_runs_the_batch(tmp_path):
    pytest.importorskip("distributed")
    pairs = copies(tmp_path / "pairs", "da", "db")
    result = run_batch(pairs, tmp_path / "out", workers=2, scheduler="local", report_html=False)
    assert "LocalCluster" in result.executor
    assert [r["status"] for r in result.records] == ["ok", "ok"]
    assert all(r["eval"]["completeness_pct"] > MIN_COMPLETENESS_PCT for r in result.records)
    assert all(r["pid"] != os.getpid() for r in result.records)  # run in the workers, not here


def statuses(out: Path) -> list[str] | None:
    """The pairs' statuses in ``out``'s batch.json, None before it exists."""
    try:
        return [r["status"] for r in json.loads((out / BATCH_JSON).read_text())["pairs"]]
    except FileNotFoundError:
        return None


def test_a_batch_killed_after_its_first_pair_resumes_with_the_rest(tmp_path):
    pairs = copies(tmp_path / "pairs", "ka", "kb", "kc")
    out = tmp_path / "out"
    args = ("batch", tmp_path / "pairs", "--out", out, "--workers", "1", "--no-report", "--quiet")
    proc = subprocess.Popen([sys.executable, "-m", "stereo", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while statuses(out) != ["ok", "pending", "pending"] and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # the batch only: its worker must die with it
    proc.wait()
    assert statuses(out) == ["ok", "pending", "pending"]
    assert [p.parent.name for p in out.glob("*/report.json")] == ["ka"]
    stamp = (out / "ka" / "report.json").stat().st_mtime_ns

    resumed = run_batch(pairs, out, workers=1, report_html=False)
    runs = {r["name"]: (r["status"], r["ran_now"], r["runs"]) for r in resumed.records}
    assert runs == {"ka": ("skipped", False, 1), "kb": ("ok", True, 1), "kc": ("ok", True, 1)}
    assert (out / "ka" / "report.json").stat().st_mtime_ns == stamp
    assert not list(out.glob(".k*"))  # the killed run's temporary was cleared


def _die_on_two(x: int) -> int:
    if x == 2:
        os._exit(3)  # as a worker killed by the kernel for its memory
    return 10 * x


def test_a_job_that_kills_its_worker_fails_alone():
    outcomes = {i: (result, error) for i, result, error in LocalExecutor(2).map_unordered(_die_on_two, [1, 2, 3])}
    assert outcomes[0] == (10, None) and outcomes[2] == (30, None)
    assert outcomes[1][0] is None and "worker process died" in outcomes[1][1]


def test_bad_input_gets_a_clear_message(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no pair folder"):
        find_pairs([tmp_path / "empty"])
    twins = [*copies(tmp_path / "a", "same"), *copies(tmp_path / "b", "same")]
    with pytest.raises(InputError, match="two pairs are named 'same'"):
        find_pairs(twins)
    with pytest.raises(InputError, match="--workers"), open_executor(0):
        pass
    bad_config = tmp_path / "bad.yaml"
    bad_config.write_text("matching:\n  window: 4\n")
    with pytest.raises(ConfigError, match="matching.window"):
        run_batch([twins[0]], tmp_path / "out", bad_config)
    # A folder that is not a run output is never replaced: its pair fails and says so.
    (tmp_path / "out2" / "same").mkdir(parents=True)
    (tmp_path / "out2" / "same" / "notes.txt").write_text("mine")
    result = run_batch([twins[0]], tmp_path / "out2", workers=1)
    assert result.records[0]["status"] == "failed" and "not a `stereo run` output" in result.records[0]["reason"]
    assert (tmp_path / "out2" / "same" / "notes.txt").read_text() == "mine"


def test_a_scheduler_that_does_not_answer_is_one_line(tmp_path):
    pytest.importorskip("distributed")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(InputError, match="no Dask scheduler answers"):
        run_batch([QUICK], tmp_path / "out", scheduler=f"tcp://127.0.0.1:{port}", timeout_s=1.0)


def test_cli_reports_an_empty_folder_in_one_line(tmp_path):
    (tmp_path / "nothing").mkdir()
    result = cli("batch", tmp_path / "nothing", "--out", tmp_path / "out")
    assert result.returncode == 2
    assert result.stderr.startswith("stereo: error:") and "no pair folder" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_cli_batch_prints_the_summary_and_fails_on_a_failed_pair(local_batch):
    pairs, out, _ = local_batch
    result = cli("batch", pairs, "--out", out, "--workers", "1", "--no-report")
    assert result.returncode == 1  # qbad failed (earlier; not retried)
    assert "qbad" in result.stdout and "skipped" in result.stdout and "1 failed" in result.stdout
    assert "Traceback" not in result.stderr
    assert "Memory:" in cli("batch", "--help").stdout  # how the memory a pair needs scales is stated
