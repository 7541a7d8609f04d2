"""Space points from their images in two or more views.

Owns the linear (homogeneous DLT) triangulation of 000 section 4.3 (solved
in a whitened frame and reweighted once, so that it is accurate in any
projective frame), its many-view form, the midpoint method of 002 section 2.4
and the closest distance between the two rays of a match, which the elevation
grid reports as an error layer.

Returned space points are homogeneous ``(N, 4)`` rows of unit norm, signed so
that the last coordinate is ``>= 0``; a point at infinity has last coordinate 0.
``stereo.geometry.normalize.from_homogeneous`` gives Euclidean ``(N, 3)``.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import conditioning_frame
from stereo.geometry.checks import as_matrix, as_point_pairs
from stereo.geometry.projection import translation

# Two rays are parallel to working precision when the sine of their angle is below this.
_PARALLEL_TOL = 1e-14

METHODS = ("linear", "midpoint")

# Reweighted solves after the first (see triangulate_many); more change nothing measurable.
_REWEIGHTINGS = 1


def _unit_rows_last_nonnegative(X: np.ndarray) -> np.ndarray:
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    return np.where(X[:, 3:] < 0, -X, X)


def _check_views(Ps, uvs, masks) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    Ps = list(Ps)
    uvs = list(uvs)
    if len(Ps) < 2:
        raise InputError(f"Ps: at least 2 cameras are needed, got {len(Ps)}")
    if len(uvs) != len(Ps):
        raise InputError(
            f"Ps and uvs: expected one point array per camera, got {len(Ps)} cameras and {len(uvs)} arrays"
        )
    Ps = [as_matrix(P, (3, 4), f"Ps[{k}]") for k, P in enumerate(Ps)]
    uvs = [np.asarray(uv, dtype=float) for uv in uvs]
    for k, uv in enumerate(uvs):
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise InputError(f"uvs[{k}]: expected an (N, 2) array, got shape {uv.shape}")
        if len(uv) != len(uvs[0]):
            raise InputError(f"uvs: expected the same number of points in every view, got {[len(u) for u in uvs]}")
    n = len(uvs[0])
    if masks is None:
        seen = np.ones((len(Ps), n), dtype=bool)
    else:
        masks = list(masks)
        if len(masks) != len(Ps):
            raise InputError(f"masks: expected one mask per camera, got {len(masks)} for {len(Ps)} cameras")
        seen = np.array([np.asarray(m) for m in masks])
        if seen.dtype != bool or seen.shape != (len(Ps), n):
            raise InputError(f"masks: expected {len(Ps)} boolean arrays of shape ({n},), got {seen.dtype} {seen.shape}")
    for k, uv in enumerate(uvs):
        bad = seen[k] & ~np.all(np.isfinite(uv), axis=1)
        if np.any(bad):
            raise InputError(
                f"uvs[{k}]: {int(np.count_nonzero(bad))} points marked as seen have NaN or infinite coordinates"
            )
    views = seen.sum(axis=0)
    if np.any(views < 2):
        raise InputError(
            f"masks: {int(np.count_nonzero(views < 2))} of {n} points are seen in fewer than 2 views; "
            "a point needs 2 rays to be triangulated"
        )
    return Ps, uvs, seen


def triangulate_many(Ps, uvs, masks=None) -> np.ndarray:
    """Linear least-squares triangulation over every view a point is seen in.

    The homogeneous DLT of 000 section 4.3 extended to ``V`` views: each view
    ``k`` seeing point ``j`` contributes the rows ``u P3 - P1`` and
    ``v P3 - P2`` (from ``w (u, v, 1)^T = P_k X`` with ``w`` eliminated), each
    scaled to unit norm; the rows of views not seeing the point are zero. ``X``
    is the right singular vector of the smallest singular value of the
    ``2V x 4`` system, all points solved at once by a batched SVD.

    Two refinements keep it accurate in any projective frame:

    * conditioning: the system is solved in the frame where the stacked
      cameras (images centred on their points, camera rows of unit norm) have
      orthonormal columns. In UTM coordinates the rows are nearly parallel
      and the answer loses most of its digits (measured, exact matches: 9e-3 m
      errors unconditioned, 2e-9 m conditioned), and without it the
      reweighted answer would depend more on the frame;
    * one reweighting (Hartley and Sturm's iterative linear method): each row's
      residual is ``w`` times the image error, so after a first solve the rows
      are divided by the depths ``w = P3 X`` (and scaled to pixels) and the
      system solved again. The residual is then close to the reprojection error
      in pixels (measured, 0.5 px noise, two views: RMS 0.353 px, against 0.34
      to 0.73 px with unit rows only, depending on the frame; 0.5 / sqrt(2) =
      0.354 px is the optimum). More reweightings change nothing measurable.

    Parameters
    ----------
    Ps : sequence of V (3, 4) arrays
        Cameras, ``V >= 2``.
    uvs : sequence of V (N, 2) arrays
        Image points, row ``j`` of each the same space point; entries of views
        that do not see a point are ignored (they may be NaN).
    masks : sequence of V (N,) bool arrays, optional
        ``masks[k][j]`` says whether view ``k`` sees point ``j``; by default
        every view sees every point. Each point must be seen in >= 2 views.

    Returns
    -------
    X : (N, 4) array
        Homogeneous points, unit rows, last coordinate ``>= 0``.

    Raises
    ------
    InputError
        Bad shapes, NaN or infinite entries where seen, a point seen in
        fewer than 2 views.
    DegenerateError
        All cameras share one centre.
    """
    Ps, uvs, seen = _check_views(Ps, uvs, masks)
    n = len(uvs[0])
    if n == 0:
        return np.zeros((0, 4))
    used = [k for k in range(len(Ps)) if np.any(seen[k])]
    balanced = [_balanced_camera(Ps[k], uvs[k][seen[k]].mean(axis=0)) for k in used]
    S = conditioning_frame([b[0] for b in balanced])
    cams = np.array([b[0] @ S for b in balanced])  # (V, 3, 4)
    px_per_unit = np.array([1.0 / b[2] for b in balanced])  # (V, 2)
    vis = seen[used]  # (V, N)
    uv = np.array([(uvs[k] - b[1]) * b[2] for k, b in zip(used, balanced)])  # (V, N, 2)
    uv = np.where(vis[:, :, None], uv, 0.0)
    # Rows u P3 - P1 and v P3 - P2 of each view and point.
    rows = uv[..., None] * cams[:, None, 2:3, :] - cams[:, None, :2, :]  # (V, N, 2, 4)
    row_norm = np.linalg.norm(rows, axis=3)
    weights = np.where(vis[:, :, None] & (row_norm > 0), 1.0 / np.where(row_norm > 0, row_norm, 1.0), 0.0)
    Y = _weighted_null_vectors(rows, weights)
    for _ in range(_REWEIGHTINGS):
        # A row's residual is depth * (error in balanced units): weight by px_per_unit / depth for pixels.
        depth = np.einsum("vj,nj->vn", cams[:, 2, :], Y)  # (V, N)
        ok = vis & (np.abs(depth) > 1e-12 * np.abs(depth).max())
        reweighted = px_per_unit[:, None, :] / np.where(ok, depth, 1.0)[:, :, None]
        weights = np.where(ok[:, :, None], reweighted, weights)
        Y = _weighted_null_vectors(rows, weights)
    return _unit_rows_last_nonnegative(Y @ S.T)


def _weighted_null_vectors(rows: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per point, the unit ``Y`` minimising the weighted rows' residuals, ``(N, 4)``.

    ``rows`` is ``(V, N, 2, 4)``, ``weights`` ``(V, N, 2)``; one batched SVD of
    the ``(N, 2V, 4)`` systems.
    """
    V, n = rows.shape[:2]
    A = (rows * weights[..., None]).transpose(1, 0, 2, 3).reshape(n, 2 * V, 4)
    return np.linalg.svd(A)[2][:, -1, :]


def _balanced_camera(P: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A P, centre, scale)`` for the image affinity ``A: u -> (u - centre) * scale``
    that gives the rows of ``A P`` unit norm.

    An image translation or axis scaling only scales the unit-norm DLT rows, so
    it changes nothing in the solution; it balances the camera for
    :func:`~stereo.geometry.cameras.conditioning_frame`.
    """
    T = translation(-centre[0], -centre[1])
    P = T @ P
    norms = np.linalg.norm(P, axis=1)
    if not np.all(norms > 0):
        raise DegenerateError("Ps: a camera has a zero row after centring the image; it cannot project points")
    return P / norms[:, None], centre, norms[2] / norms[:2]


def _rays(P: np.ndarray, uv: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``(3,)`` and unit directions ``(N, 3)`` of the rays of ``uv`` through ``P = (M | p4)``."""
    M, p4 = P[:, :3], P[:, 3]
    if np.linalg.cond(M) > 1e12:
        raise DegenerateError(
            f"{name}: the camera's left 3x3 block is singular (a camera with its centre at infinity); "
            "rays need a finite camera centre"
        )
    centre = -np.linalg.solve(M, p4)
    d = np.linalg.solve(M, np.column_stack([uv, np.ones(len(uv))]).T).T
    return centre, d / np.linalg.norm(d, axis=1, keepdims=True)


def _closest_approach(P1, P2, uv1, uv2):
    """Closest points of the two rays of each match, relative to the first centre.

    Returns ``(c1, d1, b, a1, a2, parallel)``: the first centre ``(3,)``, its
    unit ray directions ``(N, 3)``, the second centre minus the first ``(3,)``,
    the closest points of ray 1 and of ray 2 minus ``c1`` ``(N, 3)`` and the
    mask of rays parallel to working precision ``(N,)``.
    Working relative to ``c1`` keeps digits when the coordinates are large (UTM).
    """
    c1, d1 = _rays(P1, uv1, "P1")
    c2, d2 = _rays(P2, uv2, "P2")
    b = c2 - c1  # (3,)
    n = np.cross(d1, d2)  # (N, 3)
    nn = np.einsum("ij,ij->i", n, n)
    parallel = np.sqrt(nn) <= _PARALLEL_TOL
    safe = np.where(parallel, 1.0, nn)
    lam = np.einsum("ij,ij->i", np.cross(b, d2), n) / safe
    mu = np.einsum("ij,ij->i", np.cross(b, d1), n) / safe
    a1 = lam[:, None] * d1
    a2 = b + mu[:, None] * d2
    return c1, d1, b, a1, a2, parallel


def triangulate(P1, P2, uv1, uv2, method: str = "linear") -> np.ndarray:
    """Space points of the matches ``uv1[j] <-> uv2[j]`` seen by cameras ``P1`` and ``P2``.

    Methods
    -------
    ``"linear"``
        The homogeneous DLT of 000 section 4.3 (see :func:`triangulate_many`);
        valid in any projective frame, e.g. the cameras of
        :func:`stereo.geometry.cameras.cameras_from_fundamental`.
    ``"midpoint"``
        002 section 2.4: the point midway between the two rays where they pass
        closest. It needs cameras with finite centres (``P = (M | p4)``, ``M``
        non-singular; ray centre ``-M^-1 p4``, direction ``M^-1 u``) and is
        meaningful only in a Euclidean frame (true or absolute cameras), since
        "midway" is not a projective notion. Rays parallel to working precision
        give their common point at infinity.

    Parameters
    ----------
    P1, P2 : (3, 4) arrays
    uv1, uv2 : (N, 2) arrays
        Matched image points.
    method : {"linear", "midpoint"}

    Returns
    -------
    X : (N, 4) array
        Homogeneous points, unit rows, last coordinate ``>= 0``.

    Raises
    ------
    InputError
        Unknown method, bad shapes, NaN or infinite entries.
    DegenerateError
        The two cameras share a centre, or (``"midpoint"``) a camera's centre
        is at infinity.
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    P1 = as_matrix(P1, (3, 4), "P1")
    P2 = as_matrix(P2, (3, 4), "P2")
    uv1, uv2 = as_point_pairs(uv1, uv2, 0)
    if method == "linear":
        return triangulate_many([P1, P2], [uv1, uv2])
    if len(uv1) == 0:
        return np.zeros((0, 4))
    c1, d1, _, a1, a2, parallel = _closest_approach(P1, P2, uv1, uv2)
    finite = np.hstack([c1 + 0.5 * (a1 + a2), np.ones((len(uv1), 1))])
    infinite = np.hstack([d1, np.zeros((len(uv1), 1))])
    return _unit_rows_last_nonnegative(np.where(parallel[:, None], infinite, finite))


def ray_distance(P1, P2, uv1, uv2) -> np.ndarray:
    """Closest distance between the two rays of each match, ``(N,)``.

    The length of the common perpendicular of the rays through ``uv1[j]`` and
    ``uv2[j]`` (the gap the midpoint of 002 section 2.4 splits in two), in the
    units of the cameras' space. It is a distance only for cameras in a
    Euclidean frame (true or absolute cameras, e.g. ``P_i H``), and needs
    finite camera centres. Parallel rays give the distance between the two
    parallel lines.

    Parameters
    ----------
    P1, P2 : (3, 4) arrays
    uv1, uv2 : (N, 2) arrays

    Returns
    -------
    d : (N,) array

    Raises
    ------
    InputError
        Bad shapes, NaN or infinite entries.
    DegenerateError
        A camera whose centre is at infinity.
    """
    P1 = as_matrix(P1, (3, 4), "P1")
    P2 = as_matrix(P2, (3, 4), "P2")
    uv1, uv2 = as_point_pairs(uv1, uv2, 0)
    if len(uv1) == 0:
        return np.zeros(0)
    _, d1, b, a1, a2, parallel = _closest_approach(P1, P2, uv1, uv2)
    # Parallel rays have no unique closest points: the distance of the second
    # centre from the first ray's line is the distance between the lines.
    line_gap = np.linalg.norm(np.cross(b[None, :], d1), axis=1)
    return np.where(parallel, line_gap, np.linalg.norm(a2 - a1, axis=1))
