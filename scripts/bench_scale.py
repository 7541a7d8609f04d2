#!/usr/bin/env python
"""Wall time and peak memory against image size (issue 18), printed; not a test.

Renders hills pairs of 1, 4, 16 and 64 megapixels (``stereo synth --terrain
hills --seed 21 --size`` 1024, 2048, 4096 and 8192) into a folder the user
names, kept between runs (a pair is rendered again only when its recorded
spec changed), then runs on each, as a child process of its own:

* ``stereo run --no-report`` (the project's pipeline), and
* the OpenCV pipeline of ``scripts/bench_corpus.py`` (its
  :func:`opencv_baseline`, imported, run by this script as a child with
  ``--baseline-child``).

``stereo run`` runs under ``--max-memory`` (default 2GB) with ``--workers``
(default 1): above a few megapixels it matches by tiles read by window, as
its memory ceiling allows (:mod:`stereo.budget`). Every DEM is scored
against the pair's truth (``stereo eval``: completeness, NMAD). Besides:

* ``--whole-size PX`` (default 2048): that pair again matched whole
  (``tiling.tile_px`` as large as the image, no ceiling), so that the tiled
  DEM's figures compare with the untiled one's;
* ``--dask-size PX`` (default the largest size): that pair again through
  ``--scheduler local`` with the same workers, its DEM compared cell by cell
  with the local run's;
* the report's time at the smallest size (``stereo run`` with the report,
  its ``report`` stage).

For each it prints the wall time, the wall time per megapixel (of the left
image) and the peak resident memory of the child's process tree: the larger
of the child's own peak (``ru_maxrss`` of ``os.wait4``, taken by a small
launcher process that forks it, see :data:`_CAP_AND_RUN`) and the peak of the
tree's summed RSS sampled from ``/proc`` every :data:`SAMPLE_S` seconds. It
also gives the time and memory of rendering each pair.

Every child runs under a memory limit (``--limit-gb``, default
:data:`DEFAULT_LIMIT_GB`): its address space is capped with
``RLIMIT_AS`` (a Python ``MemoryError``, which ``stereo run`` reports as out
of memory), and the sampler kills its process group if the tree's RSS
passes the limit anyway, so that the shared machine is never exhausted. A
child that fails is a row ("out of memory at 9.8 GB", or its error's first
line), not the end of the bench.

The figures go to this script's section of ``BENCHMARKS.md`` (``--no-write``
to only print them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_scale.py --pairs DIR [--sizes 1024 2048 ...] [--max-memory 2GB] [--workers N]
[--whole-size PX] [--dask-size PX] [--limit-gb N] [--no-baseline] [--no-eval] [--no-write] [--md PATH]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import benchmarks_md  # the bench scripts' shared writer, beside this file

from stereo.synth import SynthSpec

ROOT = Path(__file__).resolve().parents[1]

SIZES = (1024, 2048, 4096, 8192)
SEED = 21
# Under half the 24 GB the engineers share, and room for stereo run at 16 MP
# (its figure is in BENCHMARKS.md).
DEFAULT_LIMIT_GB = 10.0
SAMPLE_S = 0.2
_GB = 1e9
# A small Python process caps the address space and runs the command as its
# own child, then writes that child's ru_maxrss (KB) to a file and exits as it
# did. The command is forked from this small process, not from the bench: a
# fork's peak counts the resident pages it inherits (the bench's, ~0.1-0.5 GB).
_CAP_AND_RUN = """
import os, resource, signal, sys
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
pid = os.fork()
if pid == 0:
    os.execvp(sys.argv[3], sys.argv[3:])
_, status, usage = os.wait4(pid, 0)
with open(sys.argv[2], "w") as fh:
    fh.write(str(usage.ru_maxrss))
code = os.waitstatus_to_exitcode(status)
if code < 0:
    signal.signal(-code, signal.SIG_DFL)
    os.kill(os.getpid(), -code)
sys.exit(code)
"""


def _tree_rss(root: int) -> int:
    """Summed resident bytes of process ``root`` and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            children.setdefault(int(fields[1]), []).append(int(entry))
            rss[int(entry)] = int(fields[21]) * page
        except (OSError, ValueError, IndexError):
            continue
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo.extend(children.get(pid, []))
    return total


def run_limited(cmd: list[str], limit_gb: float, log: Path) -> dict:
    """Run ``cmd`` as a child under ``limit_gb``: ``{"ok", "wall_s", "peak_gb", "reason"}``."""
    limit = int(limit_gb * _GB)
    maxrss = log.with_suffix(".maxrss")
    maxrss.unlink(missing_ok=True)
    started = time.perf_counter()
    with open(log, "w") as out:
        child = subprocess.Popen([sys.executable, "-c", _CAP_AND_RUN, str(limit), str(maxrss), *cmd], stdout=out,
                                 stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT,
                                 env=dict(os.environ, PYTHONPATH=str(ROOT)))
    peak = [0]
    killed = [False]
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(SAMPLE_S):
            peak[0] = max(peak[0], _tree_rss(child.pid))
            if peak[0] > limit and not killed[0]:
                killed[0] = True
                os.killpg(child.pid, signal.SIGKILL)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        _, status, _ = os.wait4(child.pid, 0)
    except BaseException:  # interrupted: the child is in a session of its own, end it too
        os.killpg(child.pid, signal.SIGKILL)
        os.waitpid(child.pid, 0)
        raise
    child.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - started
    stop.set()
    sampler.join()
    try:
        own = int(maxrss.read_text()) * 1024
    except (OSError, ValueError):  # killed before it could say
        own = 0
    peak_gb = max(peak[0], own) / _GB
    text = log.read_text(errors="replace")
    reason = None
    if killed[0]:
        reason = f"out of memory: killed at {peak_gb:.1f} GB, over the {limit_gb:g} GB limit"
    elif "out of memory" in text.lower() or "MemoryError" in text:
        stage = re.search(r"out of memory in the (\w+) stage", text)
        where = f" in the {stage.group(1)} stage" if stage else ""
        reason = f"out of memory{where} at {peak_gb:.1f} GB (address space capped at {limit_gb:g} GB)"
    elif child.returncode < 0:
        # A C library that cannot allocate often crashes instead of raising.
        reason = (f"killed by {signal.Signals(-child.returncode).name} at {peak_gb:.1f} GB (address space capped "
                  f"at {limit_gb:g} GB: likely out of memory)")
    elif child.returncode != 0:
        lines = [ln for ln in text.splitlines() if ln.strip()]
        reason = f"exit {child.returncode}: {lines[-1][:160] if lines else 'no output'}"
    return {"ok": reason is None, "wall_s": wall, "peak_gb": peak_gb, "reason": reason}


def pair_spec(size: int) -> SynthSpec:
    return SynthSpec(terrain="hills", seed=SEED, size=size)


def ensure_pair(folder: Path, spec: SynthSpec, limit_gb: float, work: Path) -> dict | None:
    """Render ``spec`` into ``folder`` unless it holds it already; the render's figures, or None when cached."""
    if spec.rendered_in(folder):
        return None
    cmd = [sys.executable, "-m", "stereo", *shlex.split(spec.command(shlex.quote(str(folder))))[1:], "--force"]
    return run_limited(cmd, limit_gb, work / f"synth_{spec.size}.log")


def baseline_child(pair: str, out: str) -> int:
    """``--baseline-child``: the OpenCV pipeline on one pair; its record as JSON on the last line."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_corpus import opencv_baseline

    record = opencv_baseline(pair, out)
    print(json.dumps(record))
    return 0 if record["status"] == "ok" else 1


def _cell(record: dict, mpx: float) -> list[str]:
    inside = f"{record['inside_s']:.1f}" if record.get("inside_s") is not None else ""
    if not record["ok"]:
        return [record["reason"], f"{record['wall_s']:.1f}", "", inside, f"{record['peak_gb']:.2f}"]
    return ["ok", f"{record['wall_s']:.1f}", f"{record['wall_s'] / mpx:.2f}", inside, f"{record['peak_gb']:.2f}"]


def _stage(out: Path, name: str) -> float:
    """A stage's time in a run's report.json (s; NaN when missing)."""
    try:
        return float(json.loads((out / "report.json").read_text())["timings_s"][name])
    except (OSError, ValueError, KeyError, TypeError):
        return float("nan")


def _tiling(out: Path) -> str:
    """The tiles a run chose (report.json's tiling), or "whole image"."""
    try:
        tiling = json.loads((out / "report.json").read_text()).get("tiling")
    except (OSError, ValueError):
        return ""
    if not tiling:
        return "whole image"
    return f"tiles of {tiling['tile_px']} px, {tiling['workers']} worker(s), model {tiling['memory_estimate_gb']} GB"


def _report_total(out: Path) -> float | None:
    """``stereo run``'s own total of its stages (report.json), seconds."""
    try:
        return float(json.loads((out / "report.json").read_text())["timings_s"]["total"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _baseline_record(log: Path) -> dict:
    """The OpenCV pipeline's record (the log's last line), or {}."""
    try:
        record = json.loads(log.read_text().strip().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return {}
    return record if isinstance(record, dict) else {}


def _evaluate(pair: Path, out: Path) -> dict:
    """``stereo eval``'s figures of a run's DEM ({} when it cannot score it)."""
    target = out / "bench_eval.json"
    child = subprocess.run([sys.executable, "-m", "stereo", "eval", str(pair), str(out), "--json", str(target),
                            "--quiet"], capture_output=True, text=True)
    if child.returncode != 0:
        return {}
    return json.loads(target.read_text())


def _figures(record: dict) -> str:
    if not record:
        return ""
    return f"{record['completeness_pct']:.2f} % complete, NMAD {record['nmad_m']:.3f} m"


def _same_dem(a: Path, b: Path) -> str:
    """How two runs' dem.tif compare, cell by cell."""
    import numpy as np

    from stereo.io.geotiff import read_geotiff

    try:
        (da, ga), (db, gb) = read_geotiff(a / "dem.tif"), read_geotiff(b / "dem.tif")
    except Exception as exc:  # a missing or unreadable DEM is a row, not the end of the bench
        return f"cannot compare: {' '.join(str(exc).split())[:120]}"
    if ga != gb:
        return "different grids"
    both = np.isfinite(da) & np.isfinite(db)
    same_valid = np.array_equal(np.isfinite(da), np.isfinite(db))
    diff = float(np.max(np.abs(da[both] - db[both]))) if both.any() else 0.0
    return f"{'same' if same_valid else 'different'} valid cells, largest difference {diff:.3g} m"


# "wall s" is the child process's, interpreter start and imports included; "in-process s" the pipeline's own
# clock (stereo run's stages in report.json; the OpenCV pipeline without its scoring).
HEADER = ["size px", "MP", "pipeline", "status", "wall s", "s / MP", "in-process s", "peak RSS GB"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", help="folder of the rendered pairs, kept between runs")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), metavar="PX",
                        help=f"image sides to run (default {' '.join(map(str, SIZES))})")
    parser.add_argument("--limit-gb", type=float, default=DEFAULT_LIMIT_GB,
                        help=f"memory limit of every child, GB (default {DEFAULT_LIMIT_GB:g})")
    parser.add_argument("--max-memory", default="2GB", help="stereo run --max-memory (default 2GB)")
    parser.add_argument("--workers", type=int, default=1, help="stereo run --workers (default 1)")
    parser.add_argument("--whole-size", type=int, default=2048, metavar="PX",
                        help="the size also matched whole, to compare (default 2048; 0: none)")
    parser.add_argument("--dask-size", type=int, metavar="PX",
                        help="the size also run through --scheduler local (default: the largest; 0: none)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the OpenCV pipeline")
    parser.add_argument("--no-eval", action="store_true", help="skip stereo eval of the DEMs")
    parser.add_argument("--baseline-child", nargs=2, metavar=("PAIR", "OUT"), help=argparse.SUPPRESS)
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))  # so that children are ended
    if args.baseline_child:
        sys.exit(baseline_child(*args.baseline_child))
    if not args.pairs:
        parser.error("--pairs DIR is required")
    started = time.perf_counter()
    pairs = Path(args.pairs)
    pairs.mkdir(parents=True, exist_ok=True)
    rows, renders, figures = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        work = Path(tmp)
        for size in args.sizes:
            spec = pair_spec(size)
            folder = pairs / f"hills_{size}"
            mpx = size * size / 1e6
            print(f"{size} px ({mpx:.1f} MP): rendering or reusing {folder}", flush=True)
            render = ensure_pair(folder, spec, args.limit_gb, work)
            if render is not None:
                renders.append([size, f"{mpx:.1f}", *_cell(render, mpx)])
                print("  synth:", _cell(render, mpx), flush=True)
                if not render["ok"]:
                    rows.append([size, f"{mpx:.1f}", "stereo run", "no pair: " + render["reason"], "", "", "", ""])
                    continue
            out = work / f"run_{size}"
            run = [sys.executable, "-m", "stereo", "run", str(folder), "--out", str(out), "--no-report", "--quiet",
                   "--max-memory", args.max_memory, "--workers", str(args.workers)]
            ours = run_limited(run, args.limit_gb, work / f"run_{size}.log")
            ours["inside_s"] = _report_total(out)
            label = f"stereo run --no-report --max-memory {args.max_memory} --workers {args.workers}"
            rows.append([size, f"{mpx:.1f}", label, *_cell(ours, mpx)])
            figures.append([size, label, _tiling(out), "" if args.no_eval else _figures(_evaluate(folder, out))])
            print("  stereo run:", _cell(ours, mpx), figures[-1][2:], flush=True)
            if size == min(args.sizes):
                with_report = work / f"report_{size}"
                report = run_limited([*run[:6], str(with_report), "--quiet", *run[9:]], args.limit_gb,
                                     work / f"report_{size}.log")
                report["inside_s"] = _report_total(with_report)
                rows.append([size, f"{mpx:.1f}", "stereo run (with the report)", *_cell(report, mpx)])
                figures.append([size, "report stage", "", f"{_stage(with_report, 'report'):.2f} s"])
            if size == args.whole_size:
                whole = work / f"whole_{size}"
                config = work / "whole.yaml"
                config.write_text(f"tiling:\n  tile_px: {size}\n")
                record = run_limited([*run[:6], str(whole), "--no-report", "--quiet", "--config", str(config)],
                                     args.limit_gb, work / f"whole_{size}.log")
                record["inside_s"] = _report_total(whole)
                rows.append([size, f"{mpx:.1f}", "stereo run, whole image (tiling.tile_px = size)",
                             *_cell(record, mpx)])
                figures.append([size, "whole image", _tiling(whole),
                                "" if args.no_eval else _figures(_evaluate(folder, whole))])
            if size == (args.dask_size if args.dask_size is not None else max(args.sizes)):
                dask = work / f"dask_{size}"
                record = run_limited([*run[:6], str(dask), *run[7:], "--scheduler", "local"], args.limit_gb,
                                     work / f"dask_{size}.log")
                record["inside_s"] = _report_total(dask)
                rows.append([size, f"{mpx:.1f}", f"{label} --scheduler local", *_cell(record, mpx)])
                figures.append([size, "--scheduler local", _tiling(dask), _same_dem(out, dask)])
            if not args.no_baseline:
                log = work / f"opencv_{size}.log"
                theirs = run_limited([sys.executable, str(Path(__file__).resolve()), "--baseline-child", str(folder),
                                      str(work / f"opencv_{size}")], args.limit_gb, log)
                record = _baseline_record(log)
                theirs["inside_s"] = record.get("wall_s")
                if theirs["ok"] is False and record.get("reason") and theirs["reason"].startswith("exit"):
                    theirs["reason"] = "failed: " + " ".join(str(record["reason"]).split())[:200]
                rows.append([size, f"{mpx:.1f}", "OpenCV (bench_corpus.py)", *_cell(theirs, mpx)])
                print("  OpenCV:", _cell(theirs, mpx), flush=True)
                if ours["ok"] and theirs["ok"]:
                    inside = (f"{ours['inside_s'] / theirs['inside_s']:.2f}"
                              if ours["inside_s"] and theirs["inside_s"] else "")
                    rows.append([size, f"{mpx:.1f}", "ratio ours / OpenCV", "",
                                 f"{ours['wall_s'] / theirs['wall_s']:.2f}", "", inside,
                                 f"{ours['peak_gb'] / theirs['peak_gb']:.2f}"])
    body = ("Hills pairs (`stereo synth --terrain hills --seed 21 --size N`), each pipeline a child process under a "
            f"{args.limit_gb:g} GB limit; peak RSS of the child's process tree.\n\n"
            + benchmarks_md.table(HEADER, rows))
    body += ("\n\nThe DEMs against the truth (`stereo eval`), and the tiles each run chose:\n\n"
             + benchmarks_md.table(["size px", "run", "tiling", "figures"], figures))
    if renders:
        body += ("\n\nRendering the pairs (`stereo synth`, not cached this run):\n\n"
                 + benchmarks_md.table(HEADER[:2] + HEADER[3:], renders))
    print()
    print(body)
    benchmarks_md.write_section("bench_scale.py", body, args, time.perf_counter() - started)


if __name__ == "__main__":
    main()
