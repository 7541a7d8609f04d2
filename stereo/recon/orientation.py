"""Absolute orientation: from Q to cameras in world coordinates (002 sections 2.4, 2.5, 4).

A realisation ``(P1, P2)`` of ``Q`` (000 Proposition 4.9), and for three
views a third camera in the same projective frame, is tied to the world by
``H`` from the ground control observations in any of the images (002 section
2.5, the generalised Sutherland method): the absolute cameras are ``P_i H``.
The linear ``H`` carries the GCPs' image noise straight into the model, so a
small bundle adjustment then refines all the absolute cameras and the space
points of a subsample of the matches (tracks seen in two or more views),
minimising the image reprojection error of the GCPs and the matches together
(scipy.optimize.least_squares with the sparse Jacobian in closed form), all in normalised
image and world frames. GCPs whose residual, predicted by the ``H`` of the
others, stands far above the others' are flagged as blunders, and can be
dropped.

A GCP whose two observations were moved onto the dense match field
(:mod:`stereo.recon.gcp_refine`) is known far better on the matched surface
than along it: the field measures its parallax to a few hundredths of a
pixel, the clicks its position to a few tenths. Its observations then enter
the adjustment with that error model (:class:`SurfaceTies`), so that the
cameras put the GCP on the surface the DEM is made of and let it slide
along it, instead of trading its height against its position.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix, identity, vstack

from stereo.config import GcpConfig
from stereo.errors import NotEnoughMatchesError, StereoError
from stereo.geometry.absolute import absolute_transform_from_gcps
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.normalize import apply_transform, normalizing_transform
from stereo.geometry.projection import project
from stereo.recon.points import rays_least_squares
from stereo.robust import robust_sigma

# Matches that enter the bundle adjustment (a deterministic subsample): enough
# to pin the relative orientation far better than the GCPs can, few enough to
# keep the adjustment short. The GCPs fix the heights: from a few hundred to
# tens of thousands of matches, scripts/bench_run.py's pairs and triplets get
# the same NMAD to the millimetre or nearly (figures in BENCHMARKS.md).
BUNDLE_MATCHES = 500

# Huber scale of the adjustment in pixels: a match off by more than this
# counts linearly, so a rare wrong match does not bend the cameras.
HUBER_PX = 1.5

# A GCP is never a blunder below this residual (px), whatever the others are.
MIN_BLUNDER_PX = 1.0


@dataclass(frozen=True)
class SurfaceTies:
    """Pairs of GCP observations that lie on the dense match field: per tie
    the index of the observation in the field's ``first`` view and in its
    ``second``, the field's local derivative ``jacobian`` (T, 2, 2), d
    ``uv_second`` / d ``uv_first`` (px per px), and ``weight`` (T,), how many
    times better the pair's place on the surface is known than its position.

    In the adjustment the second observation's residual ``r_2`` is replaced
    by ``weight (r_2 - jacobian r_1)``: zero when the cameras move both
    projections of the GCP along the field together, large when they take it
    off the surface, ``r_1`` the first observation's residual (which keeps its
    own weight, the clicks' position)."""

    first: np.ndarray
    second: np.ndarray
    jacobian: np.ndarray
    weight: np.ndarray

    @classmethod
    def none(cls) -> SurfaceTies:
        return cls(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2, 2)), np.zeros(0))

    @classmethod
    def joined(cls, parts: list[SurfaceTies]) -> SurfaceTies:
        if not parts:
            return cls.none()
        return cls(*(np.concatenate([getattr(t, f.name) for t in parts]) for f in fields(cls)))

    def among(self, keep: np.ndarray) -> SurfaceTies:
        """The ties whose two observations are both ``keep`` (bool over the
        observations), their indices counted among those kept."""
        index = np.cumsum(keep) - 1
        both = keep[self.first] & keep[self.second]
        return SurfaceTies(index[self.first[both]], index[self.second[both]], self.jacobian[both],
                           self.weight[both])


@dataclass(frozen=True)
class GroundObservations:
    """The GCP observations in the views of a run: per observation the GCP's
    ``ids``, surveyed ``xyz`` (metres), ``view`` (index into the run's views)
    and clicked ``uv`` (px); ``ties``: those that lie on a match field
    (:class:`SurfaceTies`; None: none)."""

    ids: np.ndarray
    xyz: np.ndarray
    view: np.ndarray
    uv: np.ndarray
    ties: SurfaceTies | None = None


@dataclass(frozen=True)
class Orientation:
    """Cameras and the ground control's fit.

    ``P1``, ``P2``: the projective realisation of ``Q``; ``H``: the linear
    absolute transform (002 section 2.5); ``A1``, ``A2``: the refined absolute
    cameras mapping world ``(x, y, z, 1)`` to pixels; ``projective_cameras``
    and ``absolute_cameras``: all of them, one per view (``P1``, ``P2``, and
    for three views ``P3``; ``A1``, ``A2``, ``A3``); per GCP observation
    ``gcp_residual_px`` and ``gcp_residual_m`` (the pixel residual times the
    local ground sample distance) under the refined cameras, and under the
    linear ``H`` (``gcp_residual_linear_px``); ``blunder_ids`` flagged,
    ``dropped_ids`` left out of the solution; ``gcp_height_residual_px``,
    per observation the part of its residual that moves the model's heights:
    for the two observations of a tied GCP (:class:`SurfaceTies`) their
    projections' distance off the match field, ``|r_2 - J r_1|`` (sliding
    along the surface moves no height), for the others their residual.
    """

    P1: np.ndarray
    P2: np.ndarray
    H: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    gcp_residual_px: np.ndarray
    gcp_residual_m: np.ndarray
    gcp_residual_linear_px: np.ndarray
    blunder_ids: list
    dropped_ids: list
    bundle_cost_px: float
    projective_cameras: tuple = ()
    absolute_cameras: tuple = ()
    gcp_height_residual_px: np.ndarray | None = None


def ground_sample_distance(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Metres per pixel of camera ``P`` on the ground at ``X`` (N, 3): the
    inverse of the mean image length of one metre east and one metre north."""
    u0 = project(P, X)
    ue = project(P, X + [1.0, 0.0, 0.0])
    un = project(P, X + [0.0, 1.0, 0.0])
    return 2.0 / (np.linalg.norm(ue - u0, axis=1) + np.linalg.norm(un - u0, axis=1))


def leave_one_out_residuals(cameras: list[np.ndarray], ids: np.ndarray, xyz: np.ndarray, view: np.ndarray,
                            uv: np.ndarray) -> tuple[list, np.ndarray]:
    """Per GCP id, the largest residual (px) of its observations under the
    ``H`` solved without it (002 section 2.5 on the others).

    A least-squares ``H`` spreads one wrong GCP's error over all of them;
    predicted from the others, the wrong one stands out alone.
    """
    unique = list(dict.fromkeys(ids.tolist()))
    worst = np.full(len(unique), np.nan)
    for k, gid in enumerate(unique):
        out = ids == gid
        try:
            H = absolute_transform_from_gcps(cameras, xyz[~out], view[~out], uv[~out], refine=False)
        except StereoError:
            continue  # the others alone cannot fix H: this GCP is not checkable
        A = [P @ H for P in cameras]
        worst[k] = _gcp_residuals(A, xyz[out], view[out], uv[out]).max()
    return unique, worst


def find_blunders(cameras: list[np.ndarray], ids: np.ndarray, xyz: np.ndarray, view: np.ndarray, uv: np.ndarray,
                  factor: float, max_blunders: int = 3) -> list:
    """GCP ids whose leave-one-out residual exceeds ``factor`` robust sigmas
    of the others' (at least :data:`MIN_BLUNDER_PX`).

    One at a time: the worst GCP is judged against the leave-one-out
    residuals of the rest computed without it, since with it among them the
    others' residuals are inflated too; then the next worst, while GCPs are
    found and at least 9 ids remain.
    """
    found: list = []
    keep = np.ones(len(ids), bool)
    while len(found) < max_blunders and len(set(ids[keep].tolist())) > 9:
        unique, worst = leave_one_out_residuals(cameras, ids[keep], xyz[keep], view[keep], uv[keep])
        if not np.isfinite(worst).any():
            break
        k = int(np.nanargmax(worst))
        rest = keep & (ids != unique[k])
        _, others = leave_one_out_residuals(cameras, ids[rest], xyz[rest], view[rest], uv[rest])
        sigma = robust_sigma(others)
        if not worst[k] > max(factor * sigma, MIN_BLUNDER_PX):
            break
        found.append(unique[k])
        keep = rest
    return found


def _tie_mixing(ties: SurfaceTies | None, gcp_view: np.ndarray, scale: np.ndarray) -> csr_matrix:
    """The (2G, 2G) map from the GCP observations' residuals (normalised,
    two rows each) to those the adjustment minimises: the identity but for
    the ``ties``' second observations, whose rows become ``weight (r_2 -
    jacobian r_1)`` (:class:`SurfaceTies`); ``scale`` (V,) is each image's
    normalising scale, which the jacobian, in pixels, is converted by."""
    n = 2 * len(gcp_view)
    if ties is None or not len(ties.first):
        return identity(n, format="csr")
    first, second, w = ties.first, ties.second, ties.weight
    block = -(w * scale[gcp_view[second]] / scale[gcp_view[first]])[:, None, None] * ties.jacobian  # (T, 2, 2)
    rows = 2 * second[:, None, None] + np.arange(2)[None, :, None]
    cols = 2 * first[:, None, None] + np.arange(2)[None, None, :]
    diagonal = np.ones(n)
    diagonal[(2 * second[:, None] + np.arange(2)).ravel()] = np.repeat(w, 2)
    mixing = coo_matrix((np.concatenate([diagonal, block.ravel()]),
                         (np.concatenate([np.arange(n), np.broadcast_to(rows, block.shape).ravel()]),
                          np.concatenate([np.arange(n), np.broadcast_to(cols, block.shape).ravel()]))),
                        shape=(n, n))
    return mixing.tocsr()


def _bundle(A: list[np.ndarray], world: np.ndarray, gcp_view: np.ndarray, gcp_uv: np.ndarray,
            *uvs: np.ndarray, ties: SurfaceTies | None = None) -> tuple[list[np.ndarray], float]:
    """Refine the absolute cameras ``A`` (V of them) over GCP observations and matches.

    ``uvs``: one (M, 2) array of the matches' image points per camera, NaN
    rows where a camera does not see a match (each is seen by two or more).
    Everything is normalised (world by the GCPs' similarity, each image by
    its points'), the cameras have unit norm, and a gauge residual holds that
    norm; the match points are free. The GCP observations of ``ties``
    (indices into ``gcp_view``) lie on the match field: their residuals are
    those of :func:`_tie_mixing`. Returns the cameras and the final RMS
    reprojection error in pixels (of the matches and of the GCPs as
    observed, not as tied).
    """
    V = len(A)
    seen = [np.all(np.isfinite(uv), axis=1) for uv in uvs]
    Tw = normalizing_transform(world)
    T = [normalizing_transform(np.vstack([gcp_uv[gcp_view == k], uvs[k][seen[k]]])) for k in range(V)]
    scale = np.array([t[0, 0] for t in T])
    C = [T[k] @ A[k] @ np.linalg.inv(Tw) for k in range(V)]
    C = [c / np.linalg.norm(c) for c in C]
    wn = apply_transform(Tw, world)
    gn = np.empty_like(gcp_uv)
    for k in range(V):
        gn[gcp_view == k] = apply_transform(T[k], gcp_uv[gcp_view == k])
    m = [apply_transform(T[k], uvs[k][seen[k]]) for k in range(V)]
    X0 = apply_transform(Tw, rays_least_squares(A, uvs, world.mean(axis=0))[0])
    n_g, n_m = len(wn), len(uvs[0])
    n_cam = 12 * V
    mixing = _tie_mixing(ties, gcp_view, scale)

    def residuals(p: np.ndarray) -> np.ndarray:
        cams = p[:n_cam].reshape(V, 3, 4)
        X = p[n_cam:].reshape(-1, 3)
        rm = [(project(cams[k], X[seen[k]]) - m[k]).ravel() for k in range(V)]
        gauge = np.linalg.norm(cams.reshape(V, 12), axis=1) - 1.0
        return np.concatenate([mixing @ _gcp_offsets(cams, wn, gcp_view, gn).ravel(), *rm, gauge])

    # The sparse Jacobian in closed form (finite differences over its pattern
    # took half of the adjustment's time on hills): a GCP residual depends on
    # its camera, a match residual on its camera and its point, a gauge
    # residual on its camera.
    gcp_rows = 2 * np.arange(n_g)[:, None] + np.arange(2)  # (n_g, 2)
    match_index = [np.flatnonzero(s) for s in seen]
    match_rows, r0 = [], 2 * n_g
    for idx in match_index:
        match_rows.append(r0 + 2 * np.arange(len(idx))[:, None] + np.arange(2))
        r0 += 2 * len(idx)
    shape = (r0 + V, n_cam + 3 * n_m)

    def jacobian(p: np.ndarray) -> csr_matrix:
        cams = p[:n_cam].reshape(V, 3, 4)
        X = p[n_cam:].reshape(-1, 3)
        rows, cols, vals = [], [], []
        for k in range(V):
            for sel_rows, points, point_cols in (
                (gcp_rows[gcp_view == k], wn[gcp_view == k], None),
                (match_rows[k], X[match_index[k]], n_cam + 3 * match_index[k]),
            ):
                block_cols, block_vals = _projection_jacobian(cams[k], points, 12 * k, point_cols)
                rows.append(np.broadcast_to(sel_rows[:, :, None], block_cols.shape))
                cols.append(block_cols)
                vals.append(block_vals)
        rows.append(np.repeat(r0 + np.arange(V), 12))
        cols.append(np.arange(n_cam))
        vals.append((cams.reshape(V, 12) / np.linalg.norm(cams.reshape(V, 12), axis=1, keepdims=True)).ravel())
        full = coo_matrix((np.concatenate([v.ravel() for v in vals]),
                           (np.concatenate([r.ravel() for r in rows]), np.concatenate([c.ravel() for c in cols]))),
                          shape=shape).tocsr()
        return vstack([mixing @ full[: 2 * n_g], full[2 * n_g:]], format="csr")

    p0 = np.concatenate([c.ravel() for c in C] + [X0.ravel()])
    f_scale = HUBER_PX * float(scale.mean())
    fit = least_squares(residuals, p0, jac=jacobian, loss="huber", f_scale=f_scale, x_scale="jac",
                        method="trf", tr_solver="lsmr", max_nfev=60)
    cams = fit.x[:n_cam].reshape(V, 3, 4)
    refined = [np.linalg.inv(T[k]) @ cams[k] @ Tw for k in range(V)]
    rg = _gcp_offsets(cams, wn, gcp_view, gn)
    px = [rg[gcp_view == k] / scale[k] for k in range(V)]
    r0 = 2 * n_g
    for k in range(V):
        n_k = int(seen[k].sum())
        px.append(fit.fun[r0:r0 + 2 * n_k].reshape(-1, 2) / scale[k])
        r0 += 2 * n_k
    px = np.concatenate(px)
    return refined, float(np.sqrt(np.mean(np.sum(px**2, axis=1))))


def _projection_jacobian(C: np.ndarray, X: np.ndarray, cam_col: int, point_cols: np.ndarray | None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of the pixels ``project(C, X)`` (N, 2) with respect to
    the 12 entries of ``C`` (row-major, from column ``cam_col``) and, when
    ``point_cols`` (N,) is given, the three coordinates of each ``X`` (from
    those columns): the columns (N, 2, 12 or 15) and values of the block.

    With ``x = C (X, 1)`` and ``u = (x0 / x2, x1 / x2)``, ``du / dx = [[1,
    0, -u0], [0, 1, -u1]] / x2``; then ``du / dC_ij = du / dx_i X_j`` and
    ``du / dX = du / dx C[:, :3]``.
    """
    Xh = np.column_stack([X, np.ones(len(X))])
    x = Xh @ C.T
    u = x[:, :2] / x[:, 2:]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = 1.0
    J[:, :, 2] = -u
    J /= x[:, 2, None, None]
    d_cam = (J[:, :, :, None] * Xh[:, None, None, :]).reshape(len(X), 2, 12)
    cols = np.broadcast_to(cam_col + np.arange(12), d_cam.shape)
    if point_cols is None:
        return cols, d_cam
    d_point = J @ C[:, :3]
    point = np.broadcast_to(point_cols[:, None, None] + np.arange(3), d_point.shape)
    return np.concatenate([cols, point], axis=2), np.concatenate([d_cam, d_point], axis=2)


def orient(Q: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, observations: GroundObservations, gcp: GcpConfig,
           *, seed: int = 0) -> Orientation:
    """Absolute cameras from ``Q``, the matches ``uv1``, ``uv2`` (M, 2) and the
    GCP observations (:func:`orient_cameras`).

    ``observations.view`` is 0 for an observation in the first image, 1 in
    the second.
    """
    P1, P2 = cameras_from_fundamental(Q)
    return orient_cameras([P1, P2], [uv1, uv2], observations, gcp, seed=seed)


def orient_cameras(cameras: list[np.ndarray], uvs: list[np.ndarray], observations: GroundObservations,
                   gcp: GcpConfig, *, seed: int = 0) -> Orientation:
    """Absolute cameras from ``V >= 2`` projective cameras in one frame, the
    matches and the GCP observations (002 sections 2.5 and 4).

    ``cameras``: V (3, 4) arrays (e.g. ``cameras_from_fundamental(Q)`` and a
    third camera resected in their frame); ``uvs``: V (M, 2) arrays of the
    matches' image points, NaN rows where a view does not see a match;
    ``observations.view`` (index into ``cameras``) says which image each GCP
    observation is in, any of them; ``observations.ties`` enter the bundle
    adjustment as :class:`SurfaceTies` say. GCPs are flagged as blunders at
    ``gcp.blunder_factor`` robust sigmas; with ``gcp.reject_blunders`` the
    flagged GCPs are dropped and everything is solved again once. ``seed``
    picks the matches of the bundle adjustment (:data:`BUNDLE_MATCHES`).
    """
    gcp_ids, gcp_xyz, gcp_view, gcp_uv = observations.ids, observations.xyz, observations.view, observations.uv
    cameras = list(cameras)
    rng = np.random.default_rng(seed)
    n = len(uvs[0])
    pick = rng.choice(n, BUNDLE_MATCHES, replace=False) if n > BUNDLE_MATCHES else np.arange(n)
    picked = [uv[pick] for uv in uvs]
    keep = np.ones(len(gcp_ids), bool)
    dropped: list = []
    while True:
        if len(set(gcp_ids[keep].tolist())) < 8:
            raise NotEnoughMatchesError(
                f"gcps.csv: {len(set(gcp_ids[keep].tolist()))} ground control points are left after dropping "
                f"blunders {dropped}; at least 8 are needed"
            )
        H = absolute_transform_from_gcps(cameras, gcp_xyz[keep], gcp_view[keep], gcp_uv[keep])
        A = [P @ H for P in cameras]
        linear_px = _gcp_residuals(A, gcp_xyz, gcp_view, gcp_uv)
        ties = None if observations.ties is None else observations.ties.among(keep)
        A, cost = _bundle(A, gcp_xyz[keep], gcp_view[keep], gcp_uv[keep], *picked, ties=ties)
        res_px = _gcp_residuals(A, gcp_xyz, gcp_view, gcp_uv)
        blunders = find_blunders(cameras, gcp_ids[keep], gcp_xyz[keep], gcp_view[keep], gcp_uv[keep],
                                 gcp.blunder_factor)
        if not (gcp.reject_blunders and blunders) or dropped:
            break
        dropped = blunders
        keep = ~np.isin(gcp_ids, blunders)
    gsd = np.stack([ground_sample_distance(a, gcp_xyz) for a in A])[gcp_view, np.arange(len(gcp_view))]
    height_px = _height_residuals(A, gcp_xyz, gcp_view, gcp_uv, observations.ties)
    return Orientation(cameras[0], cameras[1], H, A[0], A[1], res_px, res_px * gsd, linear_px, blunders, dropped,
                       cost, tuple(cameras), tuple(A), height_px)


def _gcp_offsets(A: list[np.ndarray], xyz: np.ndarray, view: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Projection minus observation (G, 2) of every GCP observation, px."""
    return np.stack([project(a, xyz) for a in A])[view, np.arange(len(view))] - uv


def _gcp_residuals(A: list[np.ndarray], xyz: np.ndarray, view: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return np.linalg.norm(_gcp_offsets(A, xyz, view, uv), axis=1)


def _height_residuals(A: list[np.ndarray], xyz: np.ndarray, view: np.ndarray, uv: np.ndarray,
                      ties: SurfaceTies | None) -> np.ndarray:
    """:attr:`Orientation.gcp_height_residual_px`."""
    r = _gcp_offsets(A, xyz, view, uv)
    out = np.linalg.norm(r, axis=1)
    if ties is not None and len(ties.first):
        off = r[ties.second] - np.einsum("tij,tj->ti", ties.jacobian, r[ties.first])
        out[ties.first] = out[ties.second] = np.linalg.norm(off, axis=1)
    return out
