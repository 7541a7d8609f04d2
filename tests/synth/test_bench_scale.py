"""``scripts/bench_scale.py``'s children under a memory limit: a child that
runs out is a row saying so, never the end of the bench or of the machine."""

from __future__ import annotations

import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import bench_scale

FILL = "b = b'x' * 300_000_000; import time; time.sleep(4)"  # 0.3 GB resident


def test_a_child_within_its_limit_is_measured(tmp_path):
    record = bench_scale.run_limited([sys.executable, "-c", FILL], 1.0, tmp_path / "ok.log")
    assert record["ok"] and record["reason"] is None
    assert 0.3 < record["peak_gb"] < 0.5 and record["wall_s"] >= 4.0


def test_a_child_over_its_address_space_is_out_of_memory(tmp_path):
    record = bench_scale.run_limited([sys.executable, "-c", "b = bytearray(900_000_000)"], 0.5, tmp_path / "a.log")
    assert not record["ok"] and record["reason"].startswith("out of memory at ")
    assert "address space capped at 0.5 GB" in record["reason"]
    # stereo run's own message names the stage that ran out.
    said = "import sys; print('stereo: error: p: out of memory in the match stage; ...'); sys.exit(2)"
    record = bench_scale.run_limited([sys.executable, "-c", said], 0.5, tmp_path / "b.log")
    assert record["reason"].startswith("out of memory in the match stage at ")


def test_a_process_tree_over_the_limit_is_killed(tmp_path):
    """Two grandchildren of 0.3 GB each: each within the cap, their sum over it."""
    spawn = (f"import subprocess, sys; ps = [subprocess.Popen([sys.executable, '-c', {FILL!r}]) for _ in range(2)]; "
             "[p.wait() for p in ps]")
    record = bench_scale.run_limited([sys.executable, "-c", spawn], 0.5, tmp_path / "tree.log")
    assert not record["ok"] and record["reason"].startswith("out of memory: killed at ")
    assert record["peak_gb"] > 0.5 and record["wall_s"] < 4.0
