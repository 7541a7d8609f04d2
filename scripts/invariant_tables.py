"""Reproduce the experiment of 000 section 9: tables (35) and (36) on a synthetic two-house scene.

Two block "houses" (a box with a gabled roof each, the second turned by 35
degrees) are seen by three general projective cameras (skew, unequal scales,
roll, principal point offsets). Vertices are observed with Gaussian noise
(0.5 px by default) and each edge's image line is fitted to noisy samples along
it (as an edge detector would). ``Q12`` and ``Q23`` come from the 20 noisy
vertex matches (000 section 9: "computed from the point matches"). For six
sets of six points and six sets of four lines, the invariant (000 section
9.2 and eq. (13)) is computed from views 1-2 and from views 2-3, and table
entry ``(i, j)`` is the distance of eq. (34) between set ``i`` from views 1-2
and set ``j`` from views 2-3.

000 names its sets by the vertex numbers and edge letters of its Fig. 4, which
the text does not contain; the sets here are our own, on our own labelling
(``VERTICES``, ``EDGES``). The point sets were picked by hand, keeping the
first five of each clear of coplanarity (every four of them with determinant
above 0.1 in the isotropic position of the 20 vertices). The line sets were
picked by a small search among the 35 four-edge sets whose edges are pairwise
clearly skew (eq. (9) above 0.1 in the isotropic position of the 15 edges):
the five with the most distinct invariants among those whose diagonal entry
stayed below 0.035 in 95 % of seeds 0-14. A first choice by hand, with edge M
(nearly in an epipolar plane of views 1 and 2), missed the target in 14 of 40
seeds. With the sets as they are, seeds 15-214 (not used in the choice) meet
the target in 197 of 200 runs for points and 200 of 200 for lines (at 1 px
noise: 57 and 94 of 100). Line set S4 is degenerate on purpose, like the
paper's: B, D and E are three edges of one wall.

Degenerate sets are detected from the reconstruction with
:data:`stereo.geometry.invariants.NOISY_POINT_TOL` and ``NOISY_LINE_TOL``,
judged in the frame of all 20 vertices or all 15 edges, and named; their row
and column are still printed (computed with the check disabled) to show, as
the paper's (4, 4) entry does, that their values mean nothing.

Run ``python scripts/invariant_tables.py [--seed N] [--noise PX] [--trials K]``.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass

import numpy as np

from stereo.errors import DegenerateError
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.invariants import (
    NOISY_LINE_TOL,
    NOISY_POINT_TOL,
    four_line_degeneracy,
    four_line_invariants,
    invariant_distance,
    points_from_two_views,
    six_point_invariants,
)
from stereo.geometry.lines3d import lines_from_two_views
from stereo.geometry.projection import project

# 000 section 9.2, table (35): six-point invariants, sets from images 1-2 (rows)
# against images 2-3 (columns), distance of eq. (34).
PAPER_TABLE_35 = np.array([
    [0.0266367, 0.970462, 0.975994, 0.619897, 0.847914, 0.823575],
    [0.995416, 0.0155304, 0.0648768, 0.841029, 0.252926, 0.548214],
    [0.967114, 0.066834, 0.0136234, 0.863063, 0.276384, 0.516868],
    [0.617346, 0.830651, 0.873538, 0.0166752, 0.704992, 0.752215],
    [0.861618, 0.238502, 0.289846, 0.708237, 0.00561718, 0.590905],
    [0.828638, 0.54423, 0.519272, 0.719518, 0.574651, 0.0263892],
])

# 000 section 9.3, table (36): four-line invariants (13), same layout; its set
# S4 contains three coplanar lines, hence the bad (4, 4) entry.
PAPER_TABLE_36 = np.array([
    [0.0128906, 0.674135, 0.302728, 0.688589, 0.642501, 0.449448],
    [0.646976, 0.0337898, 0.741489, 0.83827, 0.706921, 0.221636],
    [0.0619738, 0.691264, 0.229193, 0.707536, 0.708276, 0.461339],
    [0.286604, 0.607681, 0.182331, 0.890303, 0.855833, 0.383939],
    [0.656635, 0.72182, 0.899625, 0.718942, 0.00349575, 0.694361],
    [0.473184, 0.239022, 0.555218, 0.947915, 0.719282, 0.0332098],
])

# The target of the reproduction: a matching set's distance.
MATCH_DISTANCE = 0.05

# An edge's image line is fitted to one noisy sample per pixel of its length
# (as an edge detector gives one edgel per pixel), over the middle part of the
# segment, away from the vertices.
EDGE_SPAN = (0.1, 0.9)


def house(width, depth, wall, ridge, yaw_deg, origin) -> np.ndarray:
    """The 10 vertices (metres) of a box ``width x depth x wall`` with a gabled roof of height ``ridge``.

    Order: ground corners 1-4, eave corners 5-8 above them, ridge ends 9
    (above the side 1-4) and 10 (above 2-3); the ridge runs along the width.
    """
    local = np.array([
        [0, 0, 0], [width, 0, 0], [width, depth, 0], [0, depth, 0],
        [0, 0, wall], [width, 0, wall], [width, depth, wall], [0, depth, wall],
        [0, depth / 2, ridge], [width, depth / 2, ridge],
    ], dtype=float)
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ R.T + np.asarray(origin, dtype=float)


# Vertices 1-10: house 1; 11-20: house 2 (same order).
VERTICES = np.vstack([house(10, 6, 4, 6.5, 0, (0, 0, 0)), house(7, 5, 3, 5.5, 35, (15, 2, 0))])

# Edges by letter -> (vertex, vertex), 1-based vertex numbers.
EDGES = {
    "A": (1, 2), "B": (5, 6), "C": (3, 7), "D": (1, 5), "E": (2, 6), "F": (6, 10), "G": (9, 10),
    "H": (4, 8), "I": (8, 9), "J": (11, 12), "K": (13, 17), "L": (15, 16), "M": (16, 20), "N": (19, 20),
    "O": (14, 18),
}

# Six sets of six points (vertex numbers) and six sets of four lines (letters).
POINT_SETS = {
    "S1": (1, 7, 10, 14, 16, 19),
    "S2": (2, 4, 7, 9, 14, 16),
    "S3": (3, 5, 9, 13, 15, 20),
    "S4": (1, 3, 6, 11, 17, 19),
    "S5": (2, 8, 10, 12, 15, 18),
    "S6": (4, 6, 10, 12, 17, 15),
}
LINE_SETS = {"S1": "ACIN", "S2": "BIKL", "S3": "FIJO", "S4": "BDEG", "S5": "AILO", "S6": "EIJM"}

# Three general cameras: (azimuth deg, elevation deg, distance m, focal px,
# skew, aspect, principal point (px), roll deg), all looking at the scene centre.
# The heights differ so that no baseline is parallel to a family of edges: an
# edge nearly parallel to the baseline lies nearly in an epipolar plane, where
# two views do not determine it (000 Lemma 6.11; with a level baseline along
# the houses the front edges came out 0.4 rad wrong).
CAMERAS = [
    (-130.0, 37.0, 46.0, 1500.0, 12.0, 1.06, (480.0, 520.0), 8.0),
    (-110.0, 25.0, 50.0, 1650.0, -20.0, 0.94, (530.0, 470.0), -15.0),
    (-85.0, 58.0, 44.0, 1400.0, 5.0, 1.10, (500.0, 540.0), 25.0),
]
SCENE_CENTRE = np.array([11.0, 5.0, 2.5])


def camera(azimuth, elevation, distance, focal, skew, aspect, pp, roll) -> np.ndarray:
    """``K R (I | -C)`` looking from the given direction at :data:`SCENE_CENTRE`."""
    az, el = np.deg2rad(azimuth), np.deg2rad(elevation)
    centre = SCENE_CENTRE + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    z = SCENE_CENTRE - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(np.deg2rad(roll)), np.sin(np.deg2rad(roll))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.vstack([x, y, z])
    K = np.array([[focal, skew, pp[0]], [0.0, focal * aspect, pp[1]], [0.0, 0.0, 1.0]])
    return K @ R @ np.hstack([np.eye(3), -centre[:, None]])


def fit_line(points: np.ndarray) -> np.ndarray:
    """Total least-squares image line ``(a, b, c)``, ``a^2 + b^2 = 1``, through ``(n, 2)`` points."""
    centre = points.mean(axis=0)
    normal = np.linalg.svd(points - centre)[2][1]
    return np.array([normal[0], normal[1], -normal @ centre])


def observe(Ps: list[np.ndarray], noise: float, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Noisy vertex images ``(V, 2)`` and fitted edge lines ``(E, 3)``, one of each per view."""
    uvs, lines = [], []
    for P in Ps:
        uv = project(P, VERTICES)
        uvs.append(uv + rng.normal(0.0, noise, uv.shape))
        view_lines = []
        for a, b in EDGES.values():
            length = np.linalg.norm(uv[b - 1] - uv[a - 1]) * (EDGE_SPAN[1] - EDGE_SPAN[0])
            t = np.linspace(*EDGE_SPAN, max(2, int(length)))[:, None]
            samples = (1 - t) * uv[a - 1] + t * uv[b - 1]
            view_lines.append(fit_line(samples + rng.normal(0.0, noise, samples.shape)))
        lines.append(np.array(view_lines))
    return uvs, lines


@dataclass
class Experiment:
    """Tables (35) and (36) as measured, and the degenerate sets found (name -> condition)."""

    point_table: np.ndarray
    line_table: np.ndarray
    degenerate_points: dict[str, str]
    degenerate_lines: dict[str, str]


def _line_invariants(Q: np.ndarray, l_first: np.ndarray, l_second: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
    """Eq. (13) of each line set from two views; degenerate sets (judged among all 15 edges) named."""
    P1, P2 = cameras_from_fundamental(Q)
    L = lines_from_two_views(P1, P2, l_first, l_second)
    letters = list(EDGES)
    subsets = np.array([[letters.index(c) for c in chosen] for chosen in LINE_SETS.values()])
    inv = four_line_invariants(L, subsets, NOISY_LINE_TOL, on_degenerate="nan")
    bad = {}
    for k, name in enumerate(LINE_SETS):
        condition = four_line_degeneracy(L, NOISY_LINE_TOL, subset=subsets[k])
        if condition is not None:
            bad[name] = re.sub(r"\d+", lambda m: letters[int(m.group())], condition)
            # Shown anyway (check disabled), as the paper's (4, 4) entry is.
            inv[k] = four_line_invariants(L, subsets[k:k + 1], tol=0.0)[0]
    return inv, bad


def _point_invariants(Q: np.ndarray, uv_first: np.ndarray, uv_second: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
    """The six-point invariant of each point set from two views; degenerate sets named."""
    X = points_from_two_views(Q, uv_first, uv_second)
    subsets = np.array([[v - 1 for v in chosen] for chosen in POINT_SETS.values()])
    inv = six_point_invariants(X, subsets, NOISY_POINT_TOL, on_degenerate="nan")
    bad = {}
    for k, name in enumerate(POINT_SETS):
        if np.isnan(inv[k, 0]):
            try:
                six_point_invariants(X, subsets[k:k + 1], NOISY_POINT_TOL)
            except DegenerateError as exc:
                bad[name] = str(exc)
            inv[k] = six_point_invariants(X, subsets[k:k + 1], tol=0.0)[0]
    return inv, bad


def run_experiment(seed: int = 0, noise: float = 0.5) -> Experiment:
    """One run of the experiment of 000 section 9 (seeded)."""
    rng = np.random.default_rng(seed)
    Ps = [camera(*c) for c in CAMERAS]
    uvs, lines = observe(Ps, noise, rng)
    Q12 = fundamental_from_matches(uvs[0], uvs[1])
    Q23 = fundamental_from_matches(uvs[1], uvs[2])
    p12, bad_p12 = _point_invariants(Q12, uvs[0], uvs[1])
    p23, bad_p23 = _point_invariants(Q23, uvs[1], uvs[2])
    l12, bad_l12 = _line_invariants(Q12, lines[0], lines[1])
    l23, bad_l23 = _line_invariants(Q23, lines[1], lines[2])
    return Experiment(
        point_table=invariant_distance(p12[:, None, :], p23[None, :, :]),
        line_table=invariant_distance(l12[:, None, :], l23[None, :, :]),
        degenerate_points={**bad_p23, **bad_p12},
        degenerate_lines={**bad_l23, **bad_l12},
    )


def target_failures(table: np.ndarray, names: list[str], degenerate: dict[str, str]) -> list[str]:
    """Why ``table`` misses the target (empty when met): every diagonal entry of a
    non-degenerate set below :data:`MATCH_DISTANCE` and below every other entry of
    its row and column among non-degenerate sets."""
    good = [i for i, n in enumerate(names) if n not in degenerate]
    failures = []
    for i in good:
        others = [table[i, j] for j in good if j != i] + [table[j, i] for j in good if j != i]
        if not table[i, i] < MATCH_DISTANCE:
            failures.append(f"{names[i]}: diagonal {table[i, i]:.4f} >= {MATCH_DISTANCE}")
        if others and not table[i, i] < min(others):
            failures.append(f"{names[i]}: diagonal {table[i, i]:.4f} >= an off-diagonal entry {min(others):.4f}")
    return failures


def format_tables(title: str, measured: np.ndarray, paper: np.ndarray, names: list[str]) -> str:
    """The measured table beside the paper's, one row per set."""
    width = 8 * len(names)
    lines = [title, f"{'':4}{'measured (this scene)':<{width}}   {'000 (paper)':<{width}}"]
    lines.append(f"{'':4}" + "".join(f"{n:>8}" for n in names) + "   " + "".join(f"{n:>8}" for n in names))
    for i, n in enumerate(names):
        ours = "".join(f"{v:8.4f}" for v in measured[i])
        theirs = "".join(f"{v:8.4f}" for v in paper[i])
        lines.append(f"{n:4}{ours}   {theirs}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the image noise (default 0)")
    parser.add_argument("--noise", type=float, default=0.5, help="image noise standard deviation, px (default 0.5)")
    parser.add_argument("--trials", type=int, default=1,
                        help="also run this many seeds from --seed on and report how often the target is met")
    args = parser.parse_args(argv)
    point_names, line_names = list(POINT_SETS), list(LINE_SETS)
    result = run_experiment(args.seed, args.noise)
    print(f"000 section 9 on the two-house scene, noise {args.noise} px, seed {args.seed}\n")
    print("Point sets (vertex numbers): " + "; ".join(f"{n} = {set(v)}" for n, v in POINT_SETS.items()))
    print("Line sets (edge letters):    " + "; ".join(f"{n} = {{{', '.join(v)}}}" for n, v in LINE_SETS.items()))
    print()
    print(format_tables("Table (35): six-point invariants, images 1-2 (rows) vs 2-3 (columns)",
                        result.point_table, PAPER_TABLE_35, point_names))
    print()
    print(format_tables("Table (36): four-line invariants (13), images 1-2 (rows) vs 2-3 (columns)",
                        result.line_table, PAPER_TABLE_36, line_names))
    print()
    for kind, bad in (("point", result.degenerate_points), ("line", result.degenerate_lines)):
        for name, condition in bad.items():
            print(f"degenerate {kind} set {name}: {condition}")
    status = 0
    for kind, table, names, bad in (
        ("points", result.point_table, point_names, result.degenerate_points),
        ("lines", result.line_table, line_names, result.degenerate_lines),
    ):
        failures = target_failures(table, names, bad)
        print(f"target ({kind}): " + ("met" if not failures else "MISSED: " + "; ".join(failures)))
        status |= bool(failures)
    if args.trials > 1:
        met = {"points": 0, "lines": 0}
        for seed in range(args.seed, args.seed + args.trials):
            r = run_experiment(seed, args.noise)
            met["points"] += not target_failures(r.point_table, point_names, r.degenerate_points)
            met["lines"] += not target_failures(r.line_table, line_names, r.degenerate_lines) and \
                set(r.degenerate_lines) == {"S4"}
        print(f"over {args.trials} seeds: target met for points {met['points']}, for lines (with only S4 "
              f"degenerate) {met['lines']}")
    return status


if __name__ == "__main__":
    sys.exit(main())
