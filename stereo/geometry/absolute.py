"""The absolute transform ``H`` from ground control points (002 section 2.5).

Owns the estimation of the 4x4 ``H`` taking a projective reconstruction to
world coordinates: the absolute cameras are ``P_i H`` and a reconstructed
point ``x`` maps to the world as ``H^-1 x``. Each ground control observation
is a world point seen in one image; a world point seen in two images is two
observations. 002 section 2.5 calls the method a generalisation of
Sutherland's camera calibration to several cameras.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.cameras import conditioning_frame
from stereo.geometry.checks import as_matrix, as_points
from stereo.geometry.normalize import normalizing_transform, to_homogeneous

MIN_OBSERVATIONS = 8

# The normalised linear system determines H (up to scale) when its 15th
# singular value is clear of 0 and the 16th, the residual, well below the 15th.
# Measured with 0.3 px noise and 12 ground control points spread over 100 m,
# in a slab of thickness t, the terrain 30 m high: s16/s15 = 0.02 to 0.03 for
# t = 5 m (largest error off the points' slab 0.4 to 1 m), 0.1 to 0.15 for 1 m
# (2 to 5 m), 0.2 to 0.3 for 0.5 m (4 to 10 m), 0.45 to 0.85 for 0.1 to 0.2 m
# (14 to 180 m); 0.003 to 0.03 with 30 m of relief, and 0.005 to 0.18 for the
# minimal 5 points seen in both images.
_RANK15_TOL = 1e-8
_GAP_MAX = 0.25

# Ground control whose spread off its best plane is at least this share of
# its spread in it has relief enough for H (the slab test above): when such
# points still leave the system undetermined, the cameras (Q) or some of the
# points are wrong, and the message says so: on a corpus scene of
# scripts/bench_corpus.py (m204) the OpenCV baseline's Q left H undetermined
# by GCPs of clear relief, which the true Q determines from the same clicks.
CLEAR_RELIEF = 0.05


def _as_indices(image_index, m: int, n_cams: int) -> np.ndarray:
    idx = np.asarray(image_index)
    if idx.shape != (m,):
        raise InputError(f"image_index: expected shape ({m},), one camera index per observation, got {idx.shape}")
    integral = np.issubdtype(idx.dtype, np.integer) or (
        np.issubdtype(idx.dtype, np.floating) and np.all(np.isfinite(idx)) and np.all(idx == np.round(idx))
    )
    if not integral:
        raise InputError(f"image_index: expected integer camera indices, got {idx.dtype} values")
    idx = idx.astype(int)
    out = (idx < 0) | (idx >= n_cams)
    if np.any(out):
        raise InputError(
            f"image_index: {int(np.count_nonzero(out))} observations name a camera outside 0..{n_cams - 1} "
            f"(e.g. {int(idx[out][0])})"
        )
    return idx


def _check_observations(cameras, world_xyz, image_index, uv):
    cams = [as_matrix(P, (3, 4), f"cameras[{k}]") for k, P in enumerate(cameras)]
    if len(cams) == 0:
        raise InputError("cameras: expected a sequence of 3x4 camera matrices, got none")
    X = as_points(world_xyz, "world_xyz", dim=3)
    uv = as_points(uv, "uv")
    if len(uv) != len(X):
        raise InputError(f"world_xyz and uv: expected one row per observation in each, got {len(X)} and {len(uv)}")
    idx = _as_indices(image_index, len(X), len(cams))
    return cams, X, idx, uv


def _check_constraints(X: np.ndarray, idx: np.ndarray) -> None:
    """Enough independent equations for the 15 degrees of freedom of ``H``.

    A world point seen in one image gives 2 equations; seen in two or more it
    gives 3 (its reconstructed position), not 4, since matched rays already meet.
    The observations in one image fix at most its absolute camera ``P_i H``,
    11 degrees of freedom. Both counts bound the rank of the linear system.
    """
    if len(X) < MIN_OBSERVATIONS:
        raise NotEnoughMatchesError(
            f"ground control: at least {MIN_OBSERVATIONS} observations (world point, image) are needed "
            f"to fix the 15 degrees of freedom of H, got {len(X)}"
        )
    if len(np.unique(idx)) < 2:
        raise DegenerateError(
            f"ground control: all {len(X)} observations are in image {int(idx[0])}; one camera cannot fix H, "
            "ground control points must be observed in at least two images"
        )
    _, point = np.unique(X, axis=0, return_inverse=True)
    pairs = np.unique(np.column_stack([point.ravel(), idx]), axis=0)  # distinct (point, image)
    by_point = int(np.minimum(2 * np.bincount(pairs[:, 0]), 3).sum())
    by_image = int(np.minimum(2 * np.bincount(pairs[:, 1]), 11).sum())
    constraints = min(by_point, by_image)
    if constraints < 15:
        raise NotEnoughMatchesError(
            f"ground control: {int(point.max()) + 1} distinct world points in {len(X)} observations give at most "
            f"{constraints} independent equations for the 15 degrees of freedom of H (a point seen in one "
            "image gives 2, in two or more 3, and one image at most 11, the degrees of freedom of its camera); "
            "e.g. 5 points seen in two images, or 8 points split evenly between two images, are needed"
        )


def _image_transforms(uv: np.ndarray, idx: np.ndarray, n_cams: int) -> list[np.ndarray | None]:
    """The similarity normalising each image's observations (002 section 2.5 in normalised units).

    An image with a single distinct observation gets a translation to it and
    the scale of all observations together.
    """
    pooled = normalizing_transform(uv)
    transforms: list[np.ndarray | None] = []
    for k in range(n_cams):
        pts = uv[idx == k]
        if len(pts) == 0:
            transforms.append(None)
            continue
        try:
            transforms.append(normalizing_transform(pts))
        except DegenerateError:
            T = pooled.copy()
            T[:2, 2] = -T[0, 0] * pts[0]
            transforms.append(T)
    return transforms


def _degeneracy_message(X: np.ndarray, sv: np.ndarray) -> str:
    spread = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    relief = spread[2] / spread[0]
    figures = (f"(the normalised linear system has singular values s15/s1 = {sv[14] / sv[0]:.2e}, "
               f"s16/s15 = {sv[15] / max(sv[14], 1e-300):.2f}; H needs s15 clear of 0 and s16 well below s15)")
    if relief >= CLEAR_RELIEF:
        return (f"ground control: the points do not determine H {figures}, although they have relief (their "
                f"spread off the best-fitting plane is {relief:.2f} of their spread in it): they do not fit one "
                "H with the cameras of Q, so Q is wrong (check the matches and the tie points) or some GCPs "
                "are (coordinates or clicks)")
    return (
        f"ground control: the points do not determine H {figures}: the ground control points are (nearly) "
        f"coplanar (their spread off the best-fitting plane is {relief:.2e} of their spread in it) or otherwise "
        "in a degenerate configuration; they need relief (points at clearly different elevations) and spread "
        "over the area"
    )


def _project(cams: np.ndarray, Hn: np.ndarray, Xh: np.ndarray) -> np.ndarray:
    """Image points ``(M, 2)`` of ``Xh`` (M, 4) through ``cams[i] @ Hn`` (cams (M, 3, 4))."""
    x = np.einsum("mij,jk,mk->mi", cams, Hn, Xh)
    return x[:, :2] / x[:, 2:]


def absolute_transform_from_gcps(cameras, world_xyz, image_index, uv, refine: bool = True) -> np.ndarray:
    """The 4x4 ``H`` with ``u ~ P_i H X`` for every ground control observation (002 section 2.5).

    Linear solution: with the unknown scale ``w`` eliminated, each observation
    ``w (u, v, 1)^T = P_i H X`` gives the two equations ``C u = A`` and
    ``C v = B`` of 002 section 2.5, linear in the 16 entries of ``H``; ``H`` is
    the null vector of the stacked system. It is solved in normalised frames:
    world points ``Xn = Tw X`` (similarity, mean distance ``sqrt(3)``, for UTM
    coordinates), each image's points ``un = T_i u`` (``sqrt(2)``), and the
    reconstruction frame whitened by ``S`` of
    :func:`~stereo.geometry.cameras.conditioning_frame`, so that
    ``un ~ (T_i P_i S) Hn Xn`` and ``H = S Hn Tw``.
    With ``refine`` the linear ``Hn`` then starts a Levenberg-Marquardt
    minimisation of the reprojection errors in pixels
    (``scipy.optimize.least_squares``).

    Whether the ground control determines ``H`` is judged on the normalised
    system (``H`` itself, in pixel and UTM units, may have a condition number
    near 1e16 and still be right): its 15th singular value must be clear of 0
    and the 16th well below the 15th, i.e. the null space one-dimensional.
    Coplanar ground control points leave a 4-dimensional null space
    (``H + a pi^T`` for the plane ``pi``) and are rejected.

    Parameters
    ----------
    cameras : sequence of (3, 4) arrays
        The projective cameras ``P_i`` (e.g. from
        :func:`~stereo.geometry.cameras.cameras_from_fundamental`).
    world_xyz : (M, 3) array
        World coordinates (easting, northing, elevation) of each observation.
    image_index : (M,) int array
        Index into ``cameras`` of the image each observation is in.
    uv : (M, 2) array
        Image point of each observation.
    refine : bool
        Minimise the reprojection error after the linear solution.

    Returns
    -------
    H : (4, 4) array
        Unit Frobenius norm.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 8 observations, or fewer than 15 independent equations
        (a distinct world point seen in one image gives 2, in two or more 3;
        one image gives at most 11).
    DegenerateError
        All observations in one image, or ground control points that cannot
        fix ``H`` (coplanar or nearly so: ``s15 / s1 <= 1e-8`` or
        ``s16 / s15 >= 0.25`` for the singular values ``s`` of the normalised system).
    InputError
        Bad shapes, NaN or infinite values, ``image_index`` not naming a camera.
    """
    cams, X, idx, uv = _check_observations(cameras, world_xyz, image_index, uv)
    _check_constraints(X, idx)
    Tw = normalizing_transform(X)
    Xn = to_homogeneous(X) @ Tw.T  # (M, 4)
    Ts = _image_transforms(uv, idx, len(cams))
    used = [k for k in range(len(cams)) if Ts[k] is not None]
    normed = {k: Ts[k] @ cams[k] for k in used}
    normed = {k: P / np.linalg.norm(P) for k, P in normed.items()}
    S = conditioning_frame([normed[k] for k in used])
    Pn = np.zeros((len(cams), 3, 4))
    for k in used:
        Pn[k] = normed[k] @ S
    scale = np.zeros(len(cams))  # normalised units per pixel
    for k in used:
        scale[k] = Ts[k][0, 0]
    un = np.einsum("mij,mj->mi", np.stack([Ts[k] for k in idx]), to_homogeneous(uv))[:, :2]
    cam_obs = Pn[idx]  # (M, 3, 4)

    # Row r of P H X is kron(p_r, X) . vec(H) with vec row-major.
    abc = np.einsum("mrj,ml->mrjl", cam_obs, Xn).reshape(len(X), 3, 16)
    A = np.concatenate([un[:, :1] * abc[:, 2] - abc[:, 0], un[:, 1:] * abc[:, 2] - abc[:, 1]])
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    if len(sv) < 16 or not (sv[14] > _RANK15_TOL * sv[0] and sv[15] < _GAP_MAX * sv[14]):
        raise DegenerateError(_degeneracy_message(X, np.pad(sv, (0, 16 - len(sv)))))
    Hn = vt[-1].reshape(4, 4)

    if refine:
        px = 1.0 / scale[idx]  # pixels per normalised unit, per observation

        def residuals(h):
            return ((_project(cam_obs, h.reshape(4, 4), Xn) - un) * px[:, None]).ravel()

        Hn = least_squares(residuals, Hn.ravel(), method="lm", x_scale="jac").x.reshape(4, 4)
    H = S @ Hn @ Tw
    return H / np.linalg.norm(H)


def absolute_residuals(cameras, H, world_xyz, image_index, uv) -> np.ndarray:
    """Reprojection error in pixels of each ground control observation, ``(M,)``.

    The distance between ``uv[m]`` and the projection of ``world_xyz[m]`` by the
    absolute camera ``P_i H``, ``i = image_index[m]`` (002 section 2.5). Points
    projecting to infinity get ``inf``.

    Parameters
    ----------
    cameras : sequence of (3, 4) arrays
    H : (4, 4) array
    world_xyz : (M, 3) array
    image_index : (M,) int array
    uv : (M, 2) array

    Returns
    -------
    err : (M,) array

    Raises
    ------
    InputError
        Bad shapes, NaN or infinite values, ``image_index`` not naming a camera.
    """
    cams, X, idx, uv = _check_observations(cameras, world_xyz, image_index, uv)
    H = as_matrix(H, (4, 4), "H")
    if len(X) == 0:
        return np.zeros(0)
    # Project from the centroid of the points so that UTM-sized coordinates keep their digits.
    c = X.mean(axis=0)
    G = np.eye(4)
    G[:3, 3] = c
    x = np.einsum("mij,mj->mi", np.stack([cams[k] @ H @ G for k in range(len(cams))])[idx], to_homogeneous(X - c))
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(x[:, :2] / x[:, 2:] - uv, axis=1)
    return np.where(np.isfinite(err), err, np.inf)
