"""Points and lines in space from three cameras and their images (001 section 10).

Both reconstructions are linear and vectorised over the features: a batched
SVD per point (the direct linear method over three views) and per line (the
three back-projected planes).
"""

from __future__ import annotations

import numpy as np

from stereo.errors import InputError
from stereo.geometry.checks import as_matrix, as_points
from stereo.geometry.lines import as_lines
from stereo.geometry.normalize import normalizing_transform, to_homogeneous


def _cameras(P1, P2, P3) -> list[np.ndarray]:
    return [as_matrix(P, (3, 4), f"P{k + 1}") for k, P in enumerate((P1, P2, P3))]


def reconstruct_points(P1, P2, P3, uv1, uv2, uv3) -> np.ndarray:
    """Points in space seen at ``uv1``, ``uv2``, ``uv3`` (each (N, 2)).

    Linear triangulation: ``u (p^3 . X) - p^1 . X = 0`` and
    ``v (p^3 . X) - p^2 . X = 0`` for each camera, solved by SVD, in each
    image's normalised coordinates (the cameras transformed with them).

    Returns
    -------
    (N, 4) array
        Homogeneous points of unit norm, in the cameras' projective frame.
    """
    cams = _cameras(P1, P2, P3)
    uvs = [as_points(u, f"uv{k + 1}") for k, u in enumerate((uv1, uv2, uv3))]
    if len({len(u) for u in uvs}) != 1:
        raise InputError(f"uv1, uv2, uv3: expected the same number of points, got {[len(u) for u in uvs]}")
    rows = []
    for P, uv in zip(cams, uvs):
        H = normalizing_transform(uv) if len(uv) > 1 else np.eye(3)
        Pn = H @ P
        Pn = Pn / np.linalg.norm(Pn)
        x = to_homogeneous(uv) @ H.T
        rows.append(x[:, 0:1] * Pn[2] - Pn[0])
        rows.append(x[:, 1:2] * Pn[2] - Pn[1])
    A = np.stack(rows, axis=1)  # (N, 6, 4)
    # Columns of equal weight: with P1 = (I | 0) in pixels the fourth coordinate
    # of space is scaled very differently from the first three (exact points
    # reproject to 1e-11 px with this, 6e-10 px without).
    col = np.linalg.norm(A, axis=(0, 1))
    X = np.linalg.svd(A / col)[2][:, -1, :] / col
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def reconstruct_lines(P1, P2, P3, l1, l2, l3) -> np.ndarray:
    """Lines in space seen as ``l1``, ``l2``, ``l3`` (001 section 10).

    The three planes ``P_k^T l_k`` (scaled to unit norm) are the columns of
    ``X = U D V^T``; the third and fourth columns of ``U`` are two points on
    their common line.

    Parameters
    ----------
    P1, P2, P3 : 3x4 arrays
    l1, l2, l3 : (L, 3) homogeneous lines or (L, 2, 2) end points

    Returns
    -------
    (L, 2, 4) array
        Two homogeneous points (unit norm) on each space line.
    """
    cams = _cameras(P1, P2, P3)
    lines = [as_lines(m, f"l{k + 1}") for k, m in enumerate((l1, l2, l3))]
    if len({len(m) for m in lines}) != 1:
        raise InputError(f"l1, l2, l3: expected the same number of lines, got {[len(m) for m in lines]}")
    planes = np.stack([m @ P for P, m in zip(cams, lines)], axis=2)  # (L, 4, 3)
    planes = planes / np.linalg.norm(planes, axis=1, keepdims=True)
    U = np.linalg.svd(planes)[0]  # (L, 4, 4)
    return np.swapaxes(U[:, :, 2:], 1, 2)
