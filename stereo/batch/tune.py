"""``stereo tune``: search a space of config values for the best DEMs.

Owns the plan of a search (:func:`plan_search`: the whole grid when it fits
the budget, otherwise successive halving over the pairs, or random points),
the objective (:data:`OBJECTIVES`, :func:`score_trials`), the run of the
trials through the batch's executor and resume rules (:func:`run_tune`) and
what it writes: ``leaderboard.csv``, ``tune.json``, ``best.yaml`` (a
``configs/``-style file) and ``objective.png``.

The budget counts runs (one trial on one pair is one run). The base config
(``--config``, or the defaults) is always run too, outside the budget, as the
trial ``base``, unless a point of the space is the same config; it is the
reference the best point of the space is compared with (the best is always
a point of the space).

Objectives (the figures of every pair, averaged over the pairs):

* with truth (``stereo eval``'s figures): ``nmad`` (mean NMAD, m, lower is
  better), ``completeness`` (mean completeness, %, higher is better) and
  ``combined`` (the default: the mean over the pairs of
  ``NMAD / (completeness / 100)``, in metres: the NMAD inflated by the share
  of the ground left without a value, lower is better);
* without truth, ``self``: a self-consistency figure, not an accuracy: the
  mean, over the left-right agreement (higher is better), the point
  roughness and the GCP residual (lower is better, see
  :func:`stereo.batch.jobs.self_check`), of the trial's rank among the
  trials compared (1 = best; ties share their mean rank).

A trial that fails on any pair gets no objective and ranks last.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.stats import rankdata

from stereo import __version__
from stereo.batch.batch import (
    Progress,
    batch_lock,
    find_pairs,
    plan_job,
    remove_stale_temporaries,
    run_jobs,
)
from stereo.batch.executor import CONNECT_TIMEOUT_S, open_executor
from stereo.batch.jobs import COLLECT, Job, has_truth
from stereo.batch.space import SearchSpace, load_space
from stereo.config import Config, asdict, load_config
from stereo.errors import InputError, InputFileError, StereoError
from stereo.io.atomic import atomic_write_bytes, atomic_write_text
from stereo.io.pairfolder import read_pair

SEARCHES = ("auto", "grid", "random", "halving")
# name: (better, meaning)
OBJECTIVES = {
    "combined": ("lower", "mean over pairs of NMAD / (completeness / 100), m"),
    "nmad": ("lower", "mean NMAD over pairs, m"),
    "completeness": ("higher", "mean completeness over pairs, %"),
    "self": ("lower", "mean rank over left-right agreement, point roughness and GCP residual (no truth)"),
}
TRUTH_OBJECTIVES = ("combined", "nmad", "completeness")
SELF_FIGURES = {"lr_agreement_pct": "higher", "roughness_m": "lower", "gcp_rms_m": "lower"}
# Figures of a trial (means over its pairs), in the leaderboard's order.
FIGURES = ("completeness_pct", "nmad_m", "rmse_m", "bias_m", "p99_abs_m", "q_epipolar_rms_px", "gcp_rms_m",
           "epipolar_rms_px", "lr_agreement_pct", "roughness_m", "wall_s")
BASE = "base"
HALVING_KEEP = 0.5  # successive halving keeps this share of the candidates at each rung
MAX_GRID_POINTS = 2**62  # the largest space whose points can be drawn at random
TRIALS_FOLDER = "trials"
_SCREEN_ROWS = 30


@dataclass
class Trial:
    """One config of the search: its ``overrides`` of the base config, and
    its records (by pair name), ``figures`` and ``objective`` once run."""

    id: str
    overrides: dict
    config: Config
    records: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    objective: float | None = None
    reason: str | None = None

    @property
    def pairs(self) -> int:
        return len(self.records)


@dataclass(frozen=True)
class TuneResult:
    """The trials, best first, the space's keys, the best trial of the space,
    the trial of the base config (``base``, or the point of the space that
    is the base config), and where the files are."""

    trials: list[Trial]
    keys: tuple[str, ...]
    best: Trial | None
    base: Trial | None
    method: str
    objective: str
    files: dict
    warnings: list[str]
    wall_s: float


def _rungs(n_pairs: int) -> list[int]:
    """Pairs per rung of successive halving: 1, 2, 4, ... and all of them."""
    counts = [1]
    while counts[-1] < n_pairs:
        counts.append(min(n_pairs, 2 * counts[-1]))
    return counts


def _keep(n0: int, rung: int) -> int:
    return max(1, math.ceil(n0 * HALVING_KEEP**rung))


def _halving_cost(n0: int, rungs: Sequence[int]) -> int:
    """Runs of successive halving from ``n0`` candidates: the survivors of
    each rung run only on the rung's new pairs."""
    return sum(_keep(n0, k) * (m - (rungs[k - 1] if k else 0)) for k, m in enumerate(rungs))


def plan_search(size: int, n_pairs: int, budget: int, search: str = "auto", seed: int = 0
                ) -> tuple[str, list[int], list[int]]:
    """``(method, grid indices of the trials, pairs per rung)`` of a search.

    ``auto`` runs the whole grid when ``size * n_pairs <= budget``, else
    successive halving (with one pair, that is a random search). ``grid``
    refuses a grid over the budget; ``random`` draws ``budget // n_pairs``
    points (seeded); ``halving`` draws as many points as the budget allows
    for: every candidate runs on one pair, the better half on two, and so on
    to all the pairs.
    """
    if search not in SEARCHES:
        raise InputError(f"--search: expected one of {', '.join(SEARCHES)}, got {search!r}")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise InputError(f"--budget: expected an integer >= 1 (runs), got {budget!r}")
    if size > MAX_GRID_POINTS:
        raise InputError(f"the search space has {size} points, too many to draw from; use fewer values")
    full = size * n_pairs
    if search in ("auto", "grid") and full <= budget:
        return "grid", list(range(size)), [n_pairs]
    if search == "grid":
        raise InputError(f"--search grid: the grid is {size} points x {n_pairs} pairs = {full} runs, more than "
                         f"--budget {budget}; raise the budget or use --search random or halving")
    if budget < n_pairs and (search == "random" or n_pairs == 1):
        raise InputError(f"--budget {budget} runs is less than one trial on every pair ({n_pairs} runs)")
    rng = np.random.default_rng(seed)
    if search == "random" or n_pairs == 1:
        n = min(size, budget // n_pairs)
        return "random", sorted(int(i) for i in rng.choice(size, n, replace=False)), [n_pairs]
    rungs = _rungs(n_pairs)
    n0 = 0
    while n0 < size and _halving_cost(n0 + 1, rungs) <= budget:
        n0 += 1
    if n0 == 0:
        raise InputError(f"--budget {budget} runs is too small for successive halving over {n_pairs} pairs "
                         f"(one candidate needs {_halving_cost(1, rungs)})")
    return "halving", sorted(int(i) for i in rng.choice(size, n0, replace=False)), rungs


def _flat_items(mapping: dict, prefix: str = ""):
    for key, value in mapping.items():
        if isinstance(value, dict):
            yield from _flat_items(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _mean(values: Iterable) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _pair_figures(record: dict) -> dict:
    figures = {**(record.get("eval") or {}), **(record.get("self_check") or {}), "wall_s": record.get("wall_s")}
    return {k: figures.get(k) for k in FIGURES}


def _combined(figures: dict) -> float | None:
    nmad, complete = figures.get("nmad_m"), figures.get("completeness_pct")
    if nmad is None or complete is None:
        return None
    return math.inf if complete <= 0 else nmad / (complete / 100.0)


def score_trials(trials: Sequence[Trial], pairs: Sequence[str], objective: str) -> None:
    """Set ``figures`` (means over ``pairs``) and ``objective`` of every
    trial, comparing them over the same ``pairs`` (see the module docstring);
    a trial that failed on one of them, or lacks a figure, gets ``reason``
    and no objective."""
    ranked: list[Trial] = []
    for trial in trials:
        per_pair = [_pair_figures(trial.records[p]) for p in pairs if p in trial.records]
        trial.figures = {k: _mean(f[k] for f in per_pair) for k in FIGURES}
        trial.objective, trial.reason = None, None
        failed = [trial.records[p] for p in pairs if p in trial.records and trial.records[p]["status"] == "failed"]
        if failed:
            trial.reason = f"failed on {failed[0]['name']}: {failed[0]['reason']}"
            continue
        if objective in TRUTH_OBJECTIVES:
            key = {"nmad": "nmad_m", "completeness": "completeness_pct"}.get(objective)
            values = [_combined(f) if key is None else f[key] for f in per_pair]
            if any(v is None for v in values) or not values:
                trial.reason = "no eval figure for some pair (see its eval_note in tune.json)"
                continue
            trial.objective = float(np.mean(values))
        else:
            if any(f[k] is None for f in per_pair for k in SELF_FIGURES):
                trial.reason = "a self-consistency figure is missing for some pair"
                continue
            ranked.append(trial)
    if ranked:
        ranks = [rankdata([t.figures[k] if better == "lower" else -t.figures[k] for t in ranked])
                 for k, better in SELF_FIGURES.items()]
        for trial, mean_rank in zip(ranked, np.mean(ranks, axis=0), strict=True):
            trial.objective = float(mean_rank)


def _sort_key(objective: str) -> Callable[[Trial], tuple]:
    sign = 1.0 if OBJECTIVES[objective][0] == "lower" else -1.0
    return lambda t: (t.objective is None, -t.pairs, sign * t.objective if t.objective is not None else 0.0, t.id)


def _trial_csv_rows(trials: Sequence[Trial], keys: Sequence[str]) -> tuple[list[str], list[list]]:
    header = ["rank", "trial", "objective", *keys, "pairs", *FIGURES, "reason"]
    rows = []
    for rank, t in enumerate(trials, 1):
        values = dict(_flat_items(asdict(t.config)))
        rows.append([rank, t.id, t.objective, *(values[k] for k in keys), t.pairs,
                     *(t.figures.get(k) for k in FIGURES), t.reason])
    return header, rows


def leaderboard_csv(trials: Sequence[Trial], keys: Sequence[str]) -> str:
    """The trials (best first) as CSV: rank, id, objective, the values of the
    space's ``keys``, the number of pairs run and every figure."""
    header, rows = _trial_csv_rows(trials, keys)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    return text.getvalue()


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def leaderboard_table(trials: Sequence[Trial], keys: Sequence[str], limit: int = _SCREEN_ROWS) -> str:
    """The leaderboard as aligned text, best first (at most ``limit`` rows)."""
    header, rows = _trial_csv_rows(trials, keys)
    header = [h.replace("matching.", "m.").replace("geometry.", "g.") for h in header]
    shown = [[_fmt(v) for v in row[:-1]] + [row[-1] or ""] for row in rows[:limit]]
    widths = [max(len(str(r[j])) for r in (header, *shown)) for j in range(len(header))]
    lines = ["  ".join(str(c).rjust(w) if j < len(header) - 1 else str(c) for j, (c, w) in
                       enumerate(zip(row, widths, strict=True))).rstrip() for row in (header, *shown)]
    if len(rows) > limit:
        lines.append(f"... {len(rows) - limit} more in leaderboard.csv")
    return "\n".join(lines)


def _scalar(value) -> str:
    """``value`` as a YAML scalar that reads back as itself (PyYAML writes 1e-05 as 1.0e-05, which
    YAML 1.1 reads as a number, not a string)."""
    return yaml.safe_dump(value, default_flow_style=True).splitlines()[0]


def config_yaml(config: Config, header: Sequence[str] = (), marks: dict | None = None) -> str:
    """``config`` as a ``configs/``-style YAML file: every key by section,
    ``header`` lines as comments on top, ``marks`` (dotted key -> comment)
    at the end of their lines."""
    marks = marks or {}
    lines = [f"# {line}" if line else "#" for line in header]
    for section, values in asdict(config).items():
        lines.extend(["", f"{section}:"])
        for key, value in values.items():
            mark = marks.get(f"{section}.{key}")
            lines.append(f"  {key}: {_scalar(value)}" + (f"  # {mark}" if mark else ""))
    return "\n".join(lines).lstrip("\n") + "\n"


def objective_figure(trials: Sequence[Trial], space: SearchSpace, objective: str, best: Trial | None,
                     reference: Trial | None = None) -> bytes:
    """PNG: the objective of every trial against each parameter of the space,
    one panel each; filled dots ran on every pair, hollow ones were dropped
    early by successive halving; the best is the red star, the base
    config's objective the dashed line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = space.keys
    fig = Figure(figsize=(4.0 * len(keys), 3.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    scored = [t for t in trials if t.objective is not None and math.isfinite(t.objective) and t.id != BASE]
    most = max((t.pairs for t in scored), default=0)
    for ax, key in zip(axes, keys, strict=True):
        values = space.values[key]
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        position = (lambda v: v) if numeric else (lambda v, vs=values: vs.index(v))
        for full in (True, False):
            group = [t for t in scored if (t.pairs == most) == full]
            if not group:
                continue
            ax.scatter([position(t.overrides[key]) for t in group], [t.objective for t in group], s=28,
                       facecolors="#1f77b4" if full else "none", edgecolors="#1f77b4",
                       label="all pairs" if full else "dropped early")
        if best is not None and key in best.overrides and best.objective is not None:
            ax.scatter([position(best.overrides[key])], [best.objective], marker="*", s=180, color="#d62728",
                       label="best", zorder=3)
        if reference is not None and reference.objective is not None and math.isfinite(reference.objective):
            ax.axhline(reference.objective, color="0.4", linestyle="--", linewidth=1, label="base config")
        if not numeric:
            ax.set_xticks(range(len(values)), [str(v) for v in values])
        ax.set_xlabel(key)
        ax.set_ylabel(f"{objective} ({OBJECTIVES[objective][0]} is better)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"stereo tune: {OBJECTIVES[objective][1]}", fontsize=10)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def _pair_overrides_warnings(folders: Sequence[Path], keys: Iterable[str]) -> list[str]:
    """Warnings for pairs whose ``pair.yaml`` sets a key of the space (it
    overrides every trial's value, so that key is not tuned on that pair)."""
    warnings = []
    for folder in folders:
        try:
            overrides = read_pair(folder, views=("left", "right")).config_overrides
        except StereoError:
            continue  # its runs will fail and say why
        clash = sorted({k for k, _ in _flat_items(overrides)} & set(keys))
        if clash:
            warnings.append(f"{folder}/pair.yaml sets {', '.join(clash)}, which overrides the trials' values there")
    return warnings


def _run_trials(work: Sequence[tuple[Trial, Sequence[Path]]], out: Path, executor, progress: Progress,
                notify: Callable[[Progress], None], force: bool = False) -> None:
    """Run each trial of ``work`` on its pairs (those it has no record of),
    into ``<out>/trials/<trial>/<pair>/``, adding the records to the trials;
    an output already complete is collected, not run again (with ``force``
    it is run again and replaced)."""
    jobs: list[Job] = []
    owners: list[tuple[Trial, str]] = []
    for trial, trial_pairs in work:
        trial_dir = out / TRIALS_FOLDER / trial.id
        for folder in trial_pairs:
            if folder.name in trial.records:
                continue
            job = Job(f"{trial.id}/{folder.name}", str(folder.resolve()), str((trial_dir / folder.name).resolve()),
                      str((trial_dir / "config.yaml").resolve()), report_html=False)
            planned = plan_job(job, None, "", retry_failed=True, force=force)
            if isinstance(planned, Job):
                jobs.append(planned)
                owners.append((trial, folder.name))
            else:  # a folder in the way that is not a run output
                trial.records[folder.name] = planned
                progress.failed += 1
    left = len(jobs)
    progress.running = min(executor.workers, left)
    notify(progress)

    def finished(i: int, record: dict) -> None:
        nonlocal left
        trial, name = owners[i]
        if jobs[i].kind == COLLECT and record["status"] == "ok":
            record["status"] = "skipped"
        trial.records[name] = record
        left -= 1
        progress.ended(record, left, executor.workers)
        notify(progress)

    run_jobs(jobs, executor, finished)


def run_tune(
    pairs: Iterable,
    space,
    out,
    *,
    config=None,
    budget: int = 100,
    search: str = "auto",
    objective: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    seed: int = 0,
    timeout_s: float = CONNECT_TIMEOUT_S,
    on_start: Callable[[str, str, int], None] | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    force: bool = False,
) -> TuneResult:
    """Search ``space`` (a space file) over ``pairs``, writing into ``out``.

    ``config`` is the base config file (default: the defaults); ``objective``
    one of :data:`OBJECTIVES` (default: ``combined`` when every pair has
    truth, else ``self``). ``on_start`` receives the executor's description,
    the method and the number of runs planned; ``on_progress`` a
    :class:`~stereo.batch.batch.Progress` over the runs. Trial outputs
    already complete in ``out`` (from an interrupted tuning run) are reused,
    not run again, unless ``force``. Bad arguments raise a
    :class:`~stereo.errors.StereoError` before any run.
    """
    out = Path(out)
    folders = find_pairs(pairs, exclude=out)
    config_path = str(Path(config).resolve()) if config is not None else None
    base = load_config(config_path)
    space = space if isinstance(space, SearchSpace) else load_space(space, base)
    with_truth = all(has_truth(f) for f in folders)
    objective = objective or ("combined" if with_truth else "self")
    if objective not in OBJECTIVES:
        raise InputError(f"--objective: expected one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if objective in TRUTH_OBJECTIVES and not with_truth:
        lacking = next(f for f in folders if not has_truth(f))
        raise InputError(f"--objective {objective} needs truth and {lacking} has none (truth/dem.tif or "
                         "truth/ref_dsm.tif); use --objective self")
    method, indices, rungs = plan_search(space.size, len(folders), budget, search, seed)
    warnings = _pair_overrides_warnings(folders, space.keys)
    width = max(3, len(str(space.size - 1)))
    trials = [Trial(f"t{i:0{width}d}", space.point(i), base.replace(space.point(i), source=space.source))
              for i in indices]
    if all(asdict(t.config) != asdict(base) for t in trials):
        trials.insert(0, Trial(BASE, {}, base))
    names = [f.name for f in folders]

    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    try:
        (out / TRIALS_FOLDER).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputFileError(f"{out}: cannot create the tuning folder ({exc.strerror or exc})") from None
    clock = time.perf_counter()
    with batch_lock(out):
        for trial in trials:
            folder = out / TRIALS_FOLDER / trial.id
            folder.mkdir(exist_ok=True)
            remove_stale_temporaries(folder, names)
            atomic_write_text(folder / "config.yaml", config_yaml(trial.config, [
                f"stereo tune trial {trial.id}: " + (", ".join(f"{k} = {v}" for k, v in trial.overrides.items())
                                                     or "the base config")]))
        planned = _halving_cost(len(indices), rungs) if method == "halving" else len(indices) * len(folders)
        planned += len(folders) if trials[0].id == BASE else 0
        progress = Progress(total=planned)
        notify = on_progress or (lambda _p: None)
        with open_executor(workers, scheduler, timeout_s) as executor:
            if on_start is not None:
                on_start(executor.description, method, planned)
            notify(progress)
            candidates = [t for t in trials if t.id != BASE]
            for k, count in enumerate(rungs):
                # The base runs on every pair at once; the candidates on the rung's pairs.
                work = [(t, folders) for t in trials if t.id == BASE and k == 0]
                _run_trials([*work, *((t, folders[:count]) for t in candidates)], out, executor, progress, notify,
                            force)
                if k + 1 < len(rungs):
                    score_trials(candidates, names[:count], objective)
                    candidates = sorted(candidates, key=_sort_key(objective))[: _keep(len(indices), k + 1)]
    for group in sorted({t.pairs for t in trials}):
        score_trials([t for t in trials if t.pairs == group], names[:group], objective)
    ranked = sorted(trials, key=_sort_key(objective))
    best = next((t for t in ranked if t.objective is not None and t.pairs == len(folders) and t.id != BASE), None)
    reference = next((t for t in trials if asdict(t.config) == asdict(base)), None)
    files = _write_outputs(out, ranked, best, reference, space, base, method, objective, names, warnings)
    return TuneResult(ranked, space.keys, best, reference, method, objective, files, warnings,
                      round(time.perf_counter() - clock, 3))


def _write_outputs(out: Path, ranked: list[Trial], best: Trial | None, reference: Trial | None,
                   space: SearchSpace, base: Config, method: str, objective: str, names: list[str],
                   warnings: list[str]) -> dict:
    files = {"leaderboard": out / "leaderboard.csv", "json": out / "tune.json", "plot": out / "objective.png"}
    atomic_write_text(files["leaderboard"], leaderboard_csv(ranked, space.keys))
    document = {
        "stereo_version": __version__, "command": "tune", "space": {k: list(v) for k, v in space.values.items()},
        "space_file": space.source, "method": method, "objective": objective,
        "objective_meaning": OBJECTIVES[objective][1], "better": OBJECTIVES[objective][0], "pairs": names,
        "best": best.id if best else None, "base": reference.id if reference else None, "warnings": warnings,
        "trials": [{"id": t.id, "overrides": t.overrides, "objective": t.objective, "reason": t.reason,
                    "figures": t.figures, "records": t.records} for t in ranked],
    }
    atomic_write_text(files["json"], json.dumps(document, indent=1, default=str) + "\n")
    atomic_write_bytes(files["plot"], objective_figure(ranked, space, objective, best, reference))
    if best is not None:
        files["best"] = out / "best.yaml"
        base_values = dict(_flat_items(asdict(base)))
        marks = {k: f"tuned (base {_scalar(base_values[k])})" for k in best.overrides}
        header = [
            f"Best configuration of `stereo tune` over {len(names)} pair(s) ({', '.join(names)}): trial {best.id},",
            (f"objective {objective} = {best.objective:.6g} ({OBJECTIVES[objective][1]}; "
             f"{OBJECTIVES[objective][0]} is better), by a {method} search of {space.source}."),
            "Use it with: stereo run <pair> --out <dir> --config best.yaml",
        ]
        atomic_write_text(files["best"], config_yaml(best.config, header, marks))
    return files

