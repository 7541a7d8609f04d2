"""``stereo batch``: many pairs, each into its own output folder, in parallel,
resumable.

Owns finding the pairs (:func:`find_pairs`), deciding what each needs
(:func:`plan_job`: run it, only collect the record of a complete output, or
keep an earlier record), running the jobs through an executor of
:mod:`stereo.batch.executor` (:func:`run_jobs`), the batch's record files
``<out>/batch.json`` and ``<out>/batch.csv`` (rewritten atomically after
every pair, so a killed batch leaves them whole) and the lock that keeps two
batches out of one folder. :func:`run_batch` puts them together.

Resume rules. A pair is complete when ``<out>/<name>/report.json`` exists
and was made with the config the pair would run with now (the ``--config``
file, then its ``pair.yaml``); outputs are written atomically by
``stereo run``, so a folder with ``report.json`` is never half-written. A
complete pair is not run again (``status: skipped``). A pair that failed
under the same ``--config`` is not retried unless ``retry_failed``. Every
other pair runs; an output made with another config is replaced (only once
the new one is complete). A folder at ``<out>/<name>`` that is not a run
output is never touched: that pair fails and says so.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from stereo import __version__
from stereo.batch.executor import CONNECT_TIMEOUT_S, check_workers, open_executor
from stereo.batch.jobs import (
    ABSENT,
    COLLECT,
    COMPLETE,
    FOREIGN,
    OTHER_CONFIG,
    RUN,
    Job,
    blank_record,
    expected_hash,
    output_fingerprint,
    output_state,
    run_job,
    utc_now,
)
from stereo.config import asdict, load_config
from stereo.errors import InputError, InputFileError
from stereo.io.atomic import atomic_write_text, sweep_stale_temporaries
from stereo.io.images import IMAGE_SUFFIXES
from stereo.quality import VERDICTS
from stereo.run import RUN_OUTPUT, OutputOptions

BATCH_JSON = "batch.json"
BATCH_CSV = "batch.csv"
LOCK_FILE = ".batch.lock"
STATUSES = ("ok", "failed", "skipped", "pending")
# batch.csv: these columns first, then the figures of the records, flattened, by group.
_CSV_HEAD = ("name", "status", "verdict", "reason", "runs", "ran_now", "wall_s", "timings_s.total")
_CSV_GROUPS = ("eval", "self_check", "residuals", "counts", "timings_s", None)  # None: the rest
_CSV_LEFT_OUT = ("traceback", "kind", "pair", "out")
_REASON_WIDTH = 70  # the summary table cuts longer reasons (batch.json has them whole)


def is_pair_folder(path) -> bool:
    """Whether ``path`` is a folder with a ``left`` and a ``right`` image."""
    path = Path(path)
    if not path.is_dir():
        return False
    stems = {p.stem for p in _entries(path) if p.suffix.lower() in IMAGE_SUFFIXES}
    return {"left", "right"} <= stems


def _entries(folder: Path) -> list[Path]:
    try:
        return list(folder.iterdir())
    except OSError as exc:
        raise InputFileError(f"{folder}: cannot list the folder ({exc.strerror or exc})") from None


def not_quite_a_pair(path: Path) -> str | None:
    """Why the folder ``path``, which holds a pair's files (tie points, GCPs,
    an image named left or right in any case), is not a pair folder; None
    when it holds none of them (or is a pair folder)."""
    entries = _entries(path) if path.is_dir() else []
    if is_pair_folder(path) or not entries:
        return None
    images = [p.name for p in entries if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.lower() in ("left", "right")]
    csvs = [p.name for p in entries if p.name in ("tiepoints.csv", "gcps.csv")]
    if not images and not csvs:
        return None
    stems = {p.stem for p in entries if p.suffix.lower() in IMAGE_SUFFIXES}
    wrong_case = [name for name in images if Path(name).stem not in ("left", "right")]
    if wrong_case:
        return (f"{path}: not a pair folder: {', '.join(sorted(wrong_case))} must be named in lowercase "
                "(left.<ext>, right.<ext>)")
    missing = [view for view in ("left", "right") if view not in stems]
    return f"{path}: not a pair folder: no {' and no '.join(missing)} image ({', '.join(IMAGE_SUFFIXES)})"


def find_pairs(paths: Iterable, exclude=None) -> list[Path]:
    """The pair folders named by ``paths``: each is a pair folder, or a folder
    whose pair folders one level below are taken (sorted by name).

    ``exclude`` (the batch's output folder) is never taken as a pair. Raises
    :class:`InputError` for a path that is neither, or two pairs of one name
    (they would share an output folder).
    """
    skip = Path(exclude).resolve() if exclude is not None else None
    found: list[Path] = []
    for given in map(Path, paths):
        if not given.is_dir():
            raise InputFileError(f"{given}: not found; expected a pair folder or a folder of pair folders")
        if is_pair_folder(given):
            found.append(given)
            continue
        below = sorted(p for p in _entries(given) if p.resolve() != skip and is_pair_folder(p))
        if not below:
            raise InputError(f"{given}: no pair folder here or one level below; a pair folder holds left.<ext>, "
                             f"right.<ext>, tiepoints.csv and gcps.csv ({', '.join(IMAGE_SUFFIXES)})")
        found.extend(below)
    by_name: dict[str, Path] = {}
    for folder in found:
        other = by_name.setdefault(folder.name, folder)
        if other.resolve() != folder.resolve():
            raise InputError(f"two pairs are named {folder.name!r} ({other} and {folder}); each pair's output "
                             "folder is named after it, so rename one")
    return list(by_name.values())


@contextlib.contextmanager
def batch_lock(out: Path) -> Iterator[None]:
    """Hold ``<out>/.batch.lock`` for the batch; the kernel releases it if the
    batch dies, so a killed batch never blocks the next one."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, as for any tool without one
        yield
        return
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"{out}: another `stereo batch` or `stereo tune` is writing here; wait for it to end "
                             "or choose another --out") from None
        yield
    finally:
        os.close(fd)


def remove_stale_temporaries(out: Path, names: Iterable[str]) -> None:
    """Remove the temporaries that killed runs left next to the pairs' output
    folders in ``out`` (:func:`~stereo.io.atomic.sweep_stale_temporaries`)."""
    for name in names:
        sweep_stale_temporaries(out / name, RUN_OUTPUT)


def plan_job(job: Job, previous: dict | None, batch_hash: str, retry_failed: bool, force: bool = False) -> Job | dict:
    """What ``job`` (a :data:`~stereo.batch.jobs.RUN` job) needs, by the
    resume rules of this module: the job to submit (a run, a forced run, or a
    collection of a complete output), or the record to keep without running.

    ``previous`` is the pair's record in the earlier ``batch.json`` (or
    None), ``batch_hash`` the fingerprint of the ``--config`` file. With
    ``force`` every pair runs again, replacing an earlier output of `stereo
    run` (never a folder that is not one).
    """
    expected = expected_hash(job.pair, job.config, job.outputs)
    state = output_state(job.out, expected)
    earlier_same_config = previous is not None and previous.get("batch_config_hash") == batch_hash
    if force and state != FOREIGN:
        return replace(job, kind=RUN, force=state != ABSENT)
    if state == COMPLETE:
        if previous is not None and previous.get("status") in ("ok", "skipped") and \
                previous.get("config_hash") == expected:
            return {**previous, "status": "skipped", "ran_now": False}
        return replace(job, kind=COLLECT, force=False)
    if state == FOREIGN:
        return blank_record(job, reason=f"{job.out}: exists and is not a `stereo run` output (no readable "
                                        "report.json); move it away or choose another --out",
                            ran_now=False, runs=0)
    if state == ABSENT and earlier_same_config and previous.get("status") == "failed" and not retry_failed:
        return {**previous, "ran_now": False}
    return replace(job, kind=RUN, force=state == OTHER_CONFIG)


def image_bytes(pair_folder) -> int:
    """Bytes of a pair's left and right image files: a cheap stand-in for
    how long its run takes (0 when the folder cannot be listed)."""
    try:
        return sum(p.stat().st_size for p in Path(pair_folder).iterdir()
                   if p.stem in ("left", "right") and p.suffix.lower() in IMAGE_SUFFIXES)
    except OSError:
        return 0


def run_jobs(jobs: Sequence[Job], executor, on_record: Callable[[int, dict], None]) -> None:
    """Run ``jobs`` through ``executor``, calling ``on_record(index, record)``
    as each ends; a job lost by the executor gets a failed record.

    The runs of the largest pairs start first (longest processing time
    first): a long run started last would leave the other workers idle
    while it ends; ``scripts/bench_batch.py`` times a batch of the sample
    pairs given in turn (quick, hills, urban, ...) on two workers (figures in
    BENCHMARKS.md).
    """
    sizes = {pair: image_bytes(pair) for pair in {job.pair for job in jobs}}
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i].kind != RUN, -sizes[jobs[i].pair]))
    for k, record, error in executor.map_unordered(run_job, [jobs[i] for i in order]):
        i = order[k]
        if error is not None:
            record = blank_record(jobs[i], reason=error)
        on_record(i, record)


@dataclass
class Progress:
    """Where a batch stands, for a progress bar: pairs ``done`` of
    ``total`` (ok, failed, skipped) and ``running`` now (at most the
    workers); ``record`` is the pair that just ended, if any."""

    total: int
    ok: int = 0
    failed: int = 0
    skipped: int = 0
    running: int = 0
    record: dict | None = None

    @property
    def done(self) -> int:
        return self.ok + self.failed + self.skipped

    def ended(self, record: dict, left: int, workers: int) -> None:
        """Count ``record``'s pair as ended, ``left`` pairs still to run on ``workers``."""
        setattr(self, record["status"], getattr(self, record["status"]) + 1)
        self.running = min(workers, left)
        self.record = record


@dataclass(frozen=True)
class BatchResult:
    """The records of every pair (in the order given) and where they are."""

    records: list[dict]
    json_path: Path
    csv_path: Path
    executor: str
    wall_s: float
    tallies: dict = field(default_factory=dict)


def _tally(records: Iterable[dict]) -> dict[str, int]:
    counts = dict.fromkeys(STATUSES, 0)
    for record in records:
        counts[record["status"]] += 1
    return counts


def verdict_tally(records: Iterable[dict]) -> dict[str, int]:
    """How many records have each verdict of :data:`stereo.quality.VERDICTS`
    (records without one, such as a run that stopped before its self-check,
    are not counted)."""
    counts = dict.fromkeys(VERDICTS, 0)
    for record in records:
        if record.get("verdict") in counts:
            counts[record["verdict"]] += 1
    return counts


def _flatten(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        flat: dict = {}
        for key, sub in value.items():
            flat.update(_flatten(sub, f"{prefix}{key}."))
        return flat
    if isinstance(value, list):
        value = ";".join(map(str, value))
    return {prefix[:-1]: value}


def records_csv(records: Sequence[dict]) -> str:
    """``records`` as CSV text: one row a pair, nested figures as dotted columns."""
    rows = [{k: v for k, v in _flatten(r).items() if k.split(".")[0] not in _CSV_LEFT_OUT} for r in records]
    columns = list(_CSV_HEAD)
    for group in _CSV_GROUPS:
        for row in rows:
            columns.extend(k for k in row if k not in columns and (group is None or k.split(".")[0] == group))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in columns})
    return text.getvalue()


def _cell(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def summary_table(records: Sequence[dict]) -> str:
    """The batch as an aligned text table: one line a pair."""
    header = ("pair", "status", "verdict", "time s", "points", "complete %", "NMAD m", "reason")
    rows = []
    for r in records:
        ev = r.get("eval") or {}
        reason = r.get("reason") or r.get("eval_note") or ""
        if len(reason) > _REASON_WIDTH:
            reason = reason[: _REASON_WIDTH - 3] + "..."
        rows.append((r["name"], r["status"], r.get("verdict") or "-", _cell(r.get("wall_s"), ".1f"),
                     _cell((r.get("counts") or {}).get("points_kept"), "d"),
                     _cell(ev.get("completeness_pct"), ".1f"), _cell(ev.get("nmad_m"), ".3f"), reason))
    widths = [max(len(str(row[j])) for row in (header, *rows)) for j in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) if j in (0, 1, 2, 7) else str(c).rjust(w)
                       for j, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()
             for row in (header, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def read_batch_json(path: Path) -> dict[str, dict]:
    """The records of an earlier ``batch.json`` by pair name ({} when absent).
    A file that is not a batch record raises :class:`InputFileError`, so
    that a batch never overwrites a file it did not write."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        records = {r["name"]: r for r in data["pairs"]}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputFileError(f"{path}: not a batch record ({type(exc).__name__}); move it away to start "
                             "this batch afresh") from None
    return records


def _plan_batch(folders: Sequence[Path], out: Path, config_path: str | None, previous: dict, batch_hash: str,
                retry_failed: bool, report_html: bool, force: bool = False,
                outputs: OutputOptions = OutputOptions()) -> tuple[list[dict], list[Job], list[int]]:
    """``(records, jobs, slots)``: a record for every pair (``pending`` for
    those to run), the jobs to submit and the slot of each job's record."""
    records: list[dict] = []
    jobs: list[Job] = []
    slots: list[int] = []
    for folder in folders:
        job = Job(folder.name, str(folder.resolve()), str((out / folder.name).resolve()), config_path,
                  report_html=report_html, outputs=outputs)
        prior = previous.get(folder.name)
        planned = plan_job(job, prior, batch_hash, retry_failed, force)
        if isinstance(planned, Job):
            slots.append(len(records))
            jobs.append(planned)
            records.append(blank_record(planned, status="pending", runs=(prior or {}).get("runs", 0)))
        else:
            records.append({"runs": 0, **planned, "batch_config_hash": batch_hash})
    return records, jobs, slots


def run_batch(
    pairs: Iterable,
    out,
    config=None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    report_html: bool = True,
    timeout_s: float = CONNECT_TIMEOUT_S,
    on_progress: Callable[[Progress], None] | None = None,
    on_start: Callable[[str, int], None] | None = None,
    force: bool = False,
    resolution: float | None = None,
    crs: str | None = None,
    nodata: float = math.nan,
) -> BatchResult:
    """Run every pair of ``pairs`` (see :func:`find_pairs`) into
    ``<out>/<pair name>/``, resuming an earlier batch in ``out``.

    ``workers`` and ``scheduler`` choose the executor
    (:func:`~stereo.batch.executor.open_executor`). ``on_start`` receives the
    executor's description and the number of jobs to run; ``on_progress`` a
    :class:`Progress` at the start and after every pair. A failing pair does
    not stop the others; bad arguments (no pair, a bad config, a scheduler
    that does not answer) raise a :class:`~stereo.errors.StereoError` before
    any pair runs. ``force`` runs every pair again (:func:`plan_job`).
    ``resolution``, ``crs`` and ``nodata`` are :func:`~stereo.run.run_pair`'s
    options of the outputs, for every pair; an output made with others is
    not complete.
    """
    out = Path(out)
    pairs = list(pairs)
    folders = find_pairs(pairs, exclude=out)
    skip = out.resolve()
    almost = [(p, why) for given in map(Path, pairs) if not is_pair_folder(given)
              for p in sorted(_entries(given)) if p.resolve() != skip and (why := not_quite_a_pair(p)) is not None]
    check_workers(workers)
    config_path = str(Path(config).resolve()) if config is not None else None
    outputs = OutputOptions.checked(resolution, crs, nodata)
    base = load_config(config_path)
    if outputs.resolution is not None:
        base = base.replace({"dem.resolution": outputs.resolution}, source="--resolution")
    batch_hash = output_fingerprint(asdict(base), outputs.epsg, outputs.nodata if math.isfinite(outputs.nodata)
                                    else None)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputFileError(f"{out}: cannot create the batch folder ({exc.strerror or exc})") from None
    clock = time.perf_counter()
    with batch_lock(out):
        previous = read_batch_json(out / BATCH_JSON)
        remove_stale_temporaries(out, (f.name for f in folders))
        records, jobs, slots = _plan_batch(folders, out, config_path, previous, batch_hash, retry_failed,
                                           report_html, force, outputs)
        # Folders that hold a pair's files but are not pair folders fail, saying why, instead of vanishing.
        records += [blank_record(Job(p.name, str(p.resolve()), str((out / p.name).resolve()), config_path),
                                 reason=why, ran_now=False, runs=0, batch_config_hash=batch_hash)
                    for p, why in almost]
        header = {"stereo_version": __version__, "command": "batch", "out": str(out.resolve()),
                  "config": config_path, "batch_config_hash": batch_hash, "started": utc_now(), "finished": None,
                  "executor": None, "workers": None}

        def save() -> None:
            document = {**header, "tallies": _tally(records), "verdicts": verdict_tally(records), "pairs": records}
            atomic_write_text(out / BATCH_JSON, json.dumps(document, indent=1) + "\n")
            atomic_write_text(out / BATCH_CSV, records_csv(records))

        progress = Progress(total=len(records), **{k: v for k, v in _tally(records).items() if k != "pending"})
        notify = on_progress or (lambda _p: None)
        if jobs:
            with open_executor(workers, scheduler, timeout_s) as executor:
                header.update(executor=executor.description, workers=executor.workers)
                save()
                if on_start is not None:
                    on_start(executor.description, len(jobs))
                remaining = len(jobs)
                progress.running = min(executor.workers, len(jobs))
                notify(progress)

                def finished(i: int, record: dict) -> None:
                    nonlocal remaining
                    slot = slots[i]
                    runs = records[slot].get("runs", 0)
                    if jobs[i].kind == COLLECT:
                        # Complete before this batch: not run again, only its record collected.
                        status = "skipped" if record["status"] == "ok" else "failed"
                        record.update(status=status, runs=max(1, runs), ran_now=False)
                    else:
                        record.update(runs=runs + 1, ran_now=True)
                    record["batch_config_hash"] = batch_hash
                    records[slot] = record
                    save()
                    remaining -= 1
                    progress.ended(record, remaining, executor.workers)
                    notify(progress)

                run_jobs(jobs, executor, finished)
        else:
            if on_start is not None:
                on_start("nothing to run", 0)
            notify(progress)
        header["finished"] = utc_now()
        save()
    return BatchResult(records, out / BATCH_JSON, out / BATCH_CSV, header["executor"] or "none",
                       round(time.perf_counter() - clock, 3), _tally(records))
