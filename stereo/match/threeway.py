"""Match triples over three views, and their checks (002 section 4).

Owns the three-view matching of 002 section 4. The reference (left) image
is matched with each of the others as for a pair
(:func:`~stereo.match.pipeline.match_pair`); both dense matchings sample the
same grid of the left image (without a pair's fill points,
``matching.fill_points_px``), so a grid point matched in both is a candidate
triple ``(u, u', u'')``. A triple is checked

* by transfer: ``u''`` must lie close to the point the trifocal tensor
  transfers from ``(u, u')`` (001 eq. (13)). The tensor is that of ``P1, P2``
  realising the left-right ``Q`` and ``P3`` resected from the triples (a
  robust DLT, :mod:`stereo.geometry.resection`). Where the tensor's transfer
  is undefined (``u`` at the epipole of the second camera) the epipolar
  transfer ``u'' = Q13 u x Q23 u'`` (000 section 3) is the fallback. It is not the main test because it fails near
  the trifocal plane (the plane of the three camera centres), where both
  epipolar lines are that plane's trace: for an along-track satellite
  triplet, whose centres are nearly collinear, that is every point (the
  report counts the triples whose two lines meet at less than
  :data:`EPIPOLAR_MIN_ANGLE_DEG`: all of them on the Pleiades triplet);
* by rotating the reference (002 section 4: "the same triple should be
  obtained, no matter which image is the reference image"): the right image
  is matched with the third (tie points: triples that passed the transfer
  check), and that matching must take ``u'`` close to ``u''``. The other
  directions of the rotation are the left-right checks each dense matching
  already makes (002 section 3): the round trips right to left of ``u'`` and
  third to left of ``u''`` return to ``u``, and third to right of ``u''``
  returns to ``u'``.

"Close" is :func:`tolerance`, a few sigmas of the distances' own spread. The
triples that pass both checks are confirmed: the reliable points. Every
other match of the three pairwise matchings is kept as a pair (two views):
the left grid points matched in only one other image, the matches of the
triples that failed or could not be confirmed, and the right-third matches
away from the confirmed triples. A point occluded in one view is seen in the
other two; that is where the third view adds completeness.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from stereo.config import Config
from stereo.errors import NotEnoughMatchesError, StereoError
from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.normalize import to_homogeneous
from stereo.geometry.resection import camera_from_points, projective_cameras
from stereo.geometry.transfer import transfer_epipolar
from stereo.geometry.triangulation import triangulate_many
from stereo.geometry.trifocal import transfer_point, trifocal_from_cameras
from stereo.match.pipeline import MatchResult, match_pair
from stereo.timing import Clock

PAIRS = ("left_right", "left_third", "right_third")

# The checks' tolerance: TOL_SIGMAS sigmas of the distances of the candidate
# triples, sigma estimated from their median (the distance of a 2-D Gaussian
# error has median 1.1774 sigma), kept between MIN_TOL_PX and MAX_TOL_PX.
# Chosen on the Pleiades triplet (scripts/bench_run.py): the triples farther
# off than about three sigmas have a height error against the reference DSM
# that grows quickly with the distance, those within it the least.
TOL_SIGMAS = 3.0
RAYLEIGH_MEDIAN = 1.1774
MIN_TOL_PX = 0.25
MAX_TOL_PX = 2.0

# Fewer candidate triples than this cannot fix the third camera reliably.
MIN_TRIPLES = 50

# The third camera is resected from a deterministic subsample of the triples.
RESECTION_POINTS = 4000

# The epipolar transfer is ill-conditioned where its two lines meet at less
# than this angle.
EPIPOLAR_MIN_ANGLE_DEG = 2.0

# Tie points of the right-third matching: the best-scoring triple that passed
# the transfer check in each cell of a TIE_CELLS x TIE_CELLS division of the
# right image.
TIE_CELLS = 4

# A right-third match repeats a confirmed triple when the triple's right
# point falls within this many grid cells of it.
DUPLICATE_CELLS = 1


@dataclass(frozen=True)
class TripletMatch:
    """Everything the three-view matcher found.

    ``pairs``: the three pairwise matchings
    (:class:`~stereo.match.pipeline.MatchResult`), keyed by :data:`PAIRS`;
    ``cameras``: projective ``(P1, P2, P3)``, ``P1, P2`` realising the
    left-right ``Q`` and ``P3`` resected in their frame; ``T``: their
    trifocal tensor; ``uv``: the tracks' image points in the left, right and
    third images, three (N, 2) arrays with NaN rows where a view does not see
    a track (each is seen in two or three); ``confirmed`` (N,): the track is
    a triple that passed both checks; ``score`` (N,): the least correlation
    score of a track's matches; ``counts``, ``timings`` (s) and ``warnings``;
    ``precision``: three (N,) arrays, the 1-sigma precision (px) of each
    view's position along the epipolar line of the track's first view that
    sees it (:attr:`~stereo.match.pipeline.MatchResult.precision`), NaN for
    that first view and the views that do not see the track.
    """

    pairs: dict
    cameras: tuple
    T: np.ndarray
    uv: tuple
    confirmed: np.ndarray
    score: np.ndarray
    counts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    precision: tuple = ()

    @property
    def seen(self) -> np.ndarray:
        """(3, N) bool: which views see each track."""
        return np.array([np.all(np.isfinite(uv), axis=1) for uv in self.uv])


def grid_keys(uv: np.ndarray, step: int) -> np.ndarray:
    """Integer keys (N,) of points on the dense matching grid
    (``step // 2 + k step``, :func:`~stereo.match.epipolar.fields_to_matches`)."""
    cr = np.rint((uv - step // 2) / step).astype(np.int64)
    return cr[:, 1] * (1 << 32) + cr[:, 0]


def join_on_grid(uv_a: np.ndarray, uv_b: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` of the grid points that both ``uv_a`` (N, 2) and
    ``uv_b`` (M, 2), points of the same image's grid, contain."""
    _, ia, ib = np.intersect1d(grid_keys(uv_a, step), grid_keys(uv_b, step), assume_unique=True,
                               return_indices=True)
    return ia, ib


def field_at(grid_uv: np.ndarray, match_uv: np.ndarray, step: int, query: np.ndarray) -> np.ndarray:
    """A dense matching ``grid_uv -> match_uv`` ((N, 2) each, ``grid_uv`` on
    the grid of ``step``) interpolated bilinearly at ``query`` (Q, 2); NaN
    where any of the four grid points around a query is unmatched."""
    if len(grid_uv) == 0:
        return np.full((len(query), 2), np.nan)
    cr = np.rint((grid_uv - step // 2) / step).astype(np.int64)
    h, w = int(cr[:, 1].max()) + 2, int(cr[:, 0].max()) + 2
    table = np.full((h, w, 2), np.nan)
    table[cr[:, 1], cr[:, 0]] = match_uv
    f = (np.asarray(query, float) - step // 2) / step
    inside = np.all(np.isfinite(f), axis=1) & (f[:, 0] >= 0) & (f[:, 1] >= 0) & (f[:, 0] < w - 1) & (f[:, 1] < h - 1)
    f = np.where(inside[:, None], f, 0.0)
    c0, r0 = np.floor(f[:, 0]).astype(np.int64), np.floor(f[:, 1]).astype(np.int64)
    fc, fr = (f[:, 0] - c0)[:, None], (f[:, 1] - r0)[:, None]
    value = ((table[r0, c0] * (1 - fc) + table[r0, c0 + 1] * fc) * (1 - fr)
             + (table[r0 + 1, c0] * (1 - fc) + table[r0 + 1, c0 + 1] * fc) * fr)
    return np.where(inside[:, None], value, np.nan)


def third_camera(P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, uv3: np.ndarray,
                 seed: int = 0) -> np.ndarray:
    """``P3`` in the frame of ``P1, P2`` from triples ``uv1, uv2, uv3`` (N, 2):
    the triples' points triangulated by the first two cameras (000 section
    4.3), then :func:`~stereo.geometry.resection.camera_from_points` on a
    deterministic subsample of them."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(uv1), RESECTION_POINTS, replace=False) if len(uv1) > RESECTION_POINTS else slice(None)
    X = triangulate_many([P1, P2], [uv1[pick], uv2[pick]])
    return camera_from_points(X, uv3[pick], seed)


def epipolar_angle(Q13: np.ndarray, Q23: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Angle (degrees, (N,)) at which the epipolar lines ``Q13 u`` and
    ``Q23 u'`` of the third image meet: the conditioning of the epipolar
    transfer (000 section 3), 0 on the trifocal plane."""
    l1 = to_homogeneous(uv1) @ Q13.T
    l2 = to_homogeneous(uv2) @ Q23.T
    n1, n2 = l1[:, :2], l2[:, :2]
    cross = np.abs(n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0])
    sine = cross / (np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1))
    return np.degrees(np.arcsin(np.clip(sine, 0.0, 1.0)))


def transfer_to_third(cameras, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The third image's points of matches ``uv1 <-> uv2`` (N, 2) by the
    trifocal tensor of ``cameras`` (001 eq. (13)), with the epipolar transfer
    (000 section 3) where the tensor's is undefined and the epipolar lines
    meet at :data:`EPIPOLAR_MIN_ANGLE_DEG` or more; NaN where neither holds.
    Also returns the epipolar lines' angle (degrees, (N,))."""
    P1, P2, P3 = cameras
    uv3 = transfer_point(trifocal_from_cameras(P1, P2, P3), uv1, uv2)
    Q13, Q23 = fundamental_from_cameras(P1, P3), fundamental_from_cameras(P2, P3)
    angle = epipolar_angle(Q13, Q23, uv1, uv2)
    undefined = ~np.all(np.isfinite(uv3), axis=1) & (angle >= EPIPOLAR_MIN_ANGLE_DEG)
    if undefined.any():
        uv3[undefined] = transfer_epipolar(Q13, Q23, uv1[undefined], uv2[undefined])
    return uv3, angle


def tolerance(distances: np.ndarray) -> float:
    """The tolerance (px) of a check whose candidates are ``distances`` (N,)
    off: :data:`TOL_SIGMAS` sigmas estimated from their median, within
    [:data:`MIN_TOL_PX`, :data:`MAX_TOL_PX`]."""
    finite = distances[np.isfinite(distances)]
    sigma = float(np.median(finite)) / RAYLEIGH_MEDIAN if len(finite) else 0.0
    return float(np.clip(TOL_SIGMAS * sigma, MIN_TOL_PX, MAX_TOL_PX))


def check_triples(uv3: np.ndarray, transferred: np.ndarray, rotated: np.ndarray,
                  transfer_tol: float | None = None, rotation_tol: float | None = None) -> dict:
    """The two checks of candidate triples ending in ``uv3`` (N, 2).

    ``transferred``: the third image's points transferred from the triples'
    other two (:func:`transfer_to_third`); ``rotated``: where the
    right-third matching takes their right-image points (NaN where it has
    no match). Tolerances default to :func:`tolerance` of the distances.

    Returns
    -------
    dict
        ``transfer_px``, ``rotation_px`` (N,) the distances of ``uv3`` from
        ``transferred`` and ``rotated``; ``transfer_tol_px``,
        ``rotation_tol_px``; and the masks (N,) ``transfer_rejected``,
        ``rotation_rejected`` (the transfer held, the rotation gave another
        point), ``unconfirmed`` (the transfer held, the rotation gave none)
        and ``confirmed`` (both held).
    """
    transfer = np.linalg.norm(transferred - uv3, axis=1)
    rotation = np.linalg.norm(rotated - uv3, axis=1)
    t_tol = tolerance(transfer) if transfer_tol is None else transfer_tol
    r_tol = tolerance(rotation) if rotation_tol is None else rotation_tol
    transfer_ok = transfer <= t_tol  # NaN compares False: no transfer, no triple
    has_rotation = np.isfinite(rotation)
    return {
        "transfer_px": transfer, "rotation_px": rotation, "transfer_tol_px": t_tol, "rotation_tol_px": r_tol,
        "transfer_rejected": ~transfer_ok,
        "rotation_rejected": transfer_ok & has_rotation & ~(rotation <= r_tol),
        "unconfirmed": transfer_ok & ~has_rotation,
        "confirmed": transfer_ok & (rotation <= r_tol),
    }


def spread_ties(uv_a: np.ndarray, uv_b: np.ndarray, score: np.ndarray, shape: tuple[int, int],
                cells: int = TIE_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """Tie points for matching image a with image b: in each cell of a
    ``cells x cells`` division of image a (``shape`` (h, w)), the pair with
    the highest ``score``."""
    h, w = shape
    cell = (np.clip(uv_a[:, 1] * cells // h, 0, cells - 1) * cells
            + np.clip(uv_a[:, 0] * cells // w, 0, cells - 1)).astype(int)
    order = np.lexsort((-score, cell))
    first = order[np.r_[True, cell[order][1:] != cell[order][:-1]]]
    return uv_a[first], uv_b[first]


def near(points: np.ndarray, uv: np.ndarray, step: int, shape: tuple[int, int], cells: int = DUPLICATE_CELLS
         ) -> np.ndarray:
    """(M,) bool: whether each of ``uv`` (M, 2) lies within ``cells`` cells of
    ``step`` px of one of ``points`` (N, 2), in an image of ``shape`` (h, w)."""
    h, w = shape
    grid = np.zeros((h // step + 1, w // step + 1), bool)

    def cell(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cr = np.floor(p / step).astype(np.int64)
        return np.clip(cr[:, 1], 0, grid.shape[0] - 1), np.clip(cr[:, 0], 0, grid.shape[1] - 1)

    grid[cell(points)] = True
    grid = ndimage.binary_dilation(grid, np.ones((2 * cells + 1,) * 2, bool)) if cells else grid
    return grid[cell(uv)]


def _match_named(name: str, image1: np.ndarray, image2: np.ndarray, ties, config: Config,
                 names: tuple[str, str]) -> MatchResult:
    """:func:`match_pair`, its errors saying which pair failed."""
    try:
        return match_pair(image1, image2, *(ties or (None, None)), config, names=names)
    except StereoError as exc:
        raise type(exc)(f"{name} matching: {exc}") from None


def match_triplet(
    left: np.ndarray,
    right: np.ndarray,
    third: np.ndarray,
    tiepoints: tuple[np.ndarray, np.ndarray] | None,
    tiepoints_third: tuple[np.ndarray, np.ndarray] | None,
    config: Config | None = None,
    names: tuple[str, str, str] = ("left image", "right image", "third image"),
) -> TripletMatch:
    """Match three images and build checked tracks (see the module docstring).

    ``left``, ``right``, ``third``: 2-D grey arrays; ``tiepoints``:
    ``(uv_left, uv_right)``, ``tiepoints_third``: ``(uv_left, uv_third)``,
    four or more rough tie points each, or None for tie points found by SIFT;
    ``names`` name the images in errors.
    """
    config = config or Config()
    # Tracks are joined on the left image's grid: no fill points off it.
    config = replace(config, matching=replace(config.matching, fill_points_px=0))
    step = config.matching.grid_step
    seed = config.geometry.seed
    clock = Clock()
    lap, timings = clock.lap, clock.timings
    m12 = _match_named("left-right", left, right, tiepoints, config, (names[0], names[1]))
    lap("left_right")
    m13 = _match_named("left-third", left, third, tiepoints_third, config, (names[0], names[2]))
    lap("left_third")

    i12, i13 = join_on_grid(m12.uv1, m13.uv1, step)
    if len(i12) < MIN_TRIPLES:
        raise NotEnoughMatchesError(
            f"third image: only {len(i12)} left grid points are matched in both the right and the third image, "
            f"at least {MIN_TRIPLES} are needed; the three images may not share enough ground"
        )
    u, u2, u3 = m12.uv1[i12], m12.uv2[i12], m13.uv2[i13]
    P1, P2 = projective_cameras(m12.Q, m12.uv1, m12.uv2)
    cameras = (P1, P2, third_camera(P1, P2, u, u2, u3, seed))
    transferred, angle = transfer_to_third(cameras, u, u2)
    transfer = np.linalg.norm(transferred - u3, axis=1)
    triple_score = np.minimum(m12.score[i12], m13.score[i13])
    passed = transfer <= tolerance(transfer)
    tie_r, tie_t = spread_ties(u2[passed], u3[passed], triple_score[passed], right.shape)
    lap("transfer_check")

    m23 = _match_named("right-third", right, third, (tie_r, tie_t), config, (names[1], names[2]))
    lap("right_third")

    checks = check_triples(u3, transferred, field_at(m23.uv1, m23.uv2, step, u2))
    ok = checks["confirmed"]
    rest12 = np.setdiff1d(np.arange(len(m12.uv1)), i12[ok])
    rest13 = np.setdiff1d(np.arange(len(m13.uv1)), i13[ok])
    rest23 = np.flatnonzero(~near(u2[ok], m23.uv1, step, right.shape))
    n3, n12, n13, n23 = int(ok.sum()), len(rest12), len(rest13), len(rest23)

    def unseen(n: int) -> np.ndarray:
        return np.full((n, 2), np.nan)

    uv_left = np.vstack([u[ok], m12.uv1[rest12], m13.uv1[rest13], unseen(n23)])
    uv_right = np.vstack([u2[ok], m12.uv2[rest12], unseen(n13), m23.uv1[rest23]])
    uv_third = np.vstack([u3[ok], unseen(n12), m13.uv2[rest13], m23.uv2[rest23]])
    score = np.concatenate([triple_score[ok], m12.score[rest12], m13.score[rest13], m23.score[rest23]])
    confirmed = np.arange(len(score)) < n3

    def nan(n: int) -> np.ndarray:
        return np.full(n, np.nan)

    precision = (
        nan(len(score)),
        np.concatenate([m12.precision[i12][ok], m12.precision[rest12], nan(n13), nan(n23)]),
        np.concatenate([m13.precision[i13][ok], nan(n12), m13.precision[rest13], m23.precision[rest23]]),
    )
    lap("tracks")

    def median(x: np.ndarray) -> float | None:
        return float(np.nanmedian(x)) if np.isfinite(x).any() else None

    counts = {
        "left_right": m12.counts, "left_third": m13.counts, "right_third": m23.counts,
        "triple_checks": {
            "candidates": len(i12),
            **{name: int(checks[name].sum()) for name in
               ("confirmed", "transfer_rejected", "rotation_rejected", "unconfirmed")},
            "transfer_median_px": median(checks["transfer_px"]),
            "rotation_median_px": median(checks["rotation_px"]),
            "transfer_tol_px": checks["transfer_tol_px"], "rotation_tol_px": checks["rotation_tol_px"],
            "epipolar_ill_conditioned": int(np.count_nonzero(angle < EPIPOLAR_MIN_ANGLE_DEG)),
            "right_third_tie_points": len(tie_r),
        },
        "tracks": {"confirmed_triples": n3, "left_right": n12, "left_third": n13, "right_third": n23},
    }
    notes = [f"{name}: {w}" for name, m in zip(PAIRS, (m12, m13, m23)) for w in m.warnings]
    return TripletMatch(
        pairs=dict(zip(PAIRS, (m12, m13, m23))), cameras=cameras, T=trifocal_from_cameras(*cameras),
        uv=(uv_left, uv_right, uv_third), confirmed=confirmed, score=score, counts=counts, timings=timings,
        warnings=notes, precision=precision,
    )
