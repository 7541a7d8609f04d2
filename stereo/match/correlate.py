"""Window sampling through a homography, and normalised cross-correlation.

A window around ``u`` in the first image is compared with the area of the
second image that ``M_I`` maps it to (002 section 1.2: "areas in one image are
transformed via M_I before comparing them"), so that rotation, scale and
obliqueness between the views are undone before area correlation. Every
function works on whole batches: ``N`` points, ``K`` candidate positions per
point, ``P`` window pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

_REMAP_ROWS = 32000  # cv2.remap takes maps of fewer than 32767 rows: sample in blocks of rows


def window_offsets(half: int) -> np.ndarray:
    """``(P, 2)`` offsets ``(du, dv)`` of a ``(2 half + 1)``-square window."""
    r = np.arange(-half, half + 1, dtype=float)
    du, dv = np.meshgrid(r, r)
    return np.column_stack([du.ravel(), dv.ravel()])


def sample(image: np.ndarray, u: np.ndarray, v: np.ndarray, cubic: bool = False) -> np.ndarray:
    """Values of ``image`` at positions ``(u, v)`` of shape ``(..., P)``;
    NaN where a sample is outside the image (or within a pixel of its edge,
    where the interpolation reaches outside)."""
    shape = u.shape
    u2 = np.ascontiguousarray(u, dtype=np.float32).reshape(-1, shape[-1])
    v2 = np.ascontiguousarray(v, dtype=np.float32).reshape(-1, shape[-1])
    out = np.empty(u2.shape, np.float32)
    flags = cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR
    for r in range(0, len(u2), _REMAP_ROWS):
        out[r : r + _REMAP_ROWS] = cv2.remap(
            image, u2[r : r + _REMAP_ROWS], v2[r : r + _REMAP_ROWS], flags,
            borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan,
        )
    return out.reshape(shape)


def windows_at(
    image: np.ndarray, centres: np.ndarray, half: int, H: np.ndarray | None = None, cubic: bool = False,
    keep_nan: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Windows of ``image`` seen through ``H``: for centres ``c`` of shape
    ``(..., 2)`` in the first image's frame, the values at ``H (c + offset)``,
    shape ``(..., P)`` (0 outside the image, or NaN with ``keep_nan``), and
    whether every sample of a window is inside."""
    off = window_offsets(half).astype(np.float32)
    H = np.eye(3) if H is None else np.asarray(H, float)
    cu = centres[..., 0, None].astype(np.float32)
    cv = centres[..., 1, None].astype(np.float32)
    # H (c + o) row by row: the centre's part once per centre, the offset's
    # part once per window pixel, broadcast together in float32.
    rows = [
        (H[i, 0] * cu + H[i, 1] * cv + np.float32(H[i, 2])) + (H[i, 0] * off[:, 0] + H[i, 1] * off[:, 1])
        for i in range(3)
    ]
    values = sample(image, rows[0] / rows[2], rows[1] / rows[2], cubic)
    inside = ~np.isnan(values).any(axis=-1)
    return (values if keep_nan else np.nan_to_num(values, copy=False)), inside


def zero_mean_unit(windows: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Windows ``(..., P)`` with mean 0 and norm 1, and their standard deviation."""
    centred = windows - windows.mean(axis=-1, keepdims=True)
    norm = np.sqrt((centred**2).sum(axis=-1, keepdims=True))
    std = norm[..., 0] / np.sqrt(windows.shape[-1])
    return centred / np.maximum(norm, eps), std


def ncc_over_shifts(
    reference: np.ndarray, image: np.ndarray, centres: np.ndarray, half: int, radius: int, H: np.ndarray | None = None
) -> np.ndarray:
    """Normalised cross-correlation of ``reference`` windows ``(N, P)`` (side
    ``2 half + 1``) with the windows of ``image`` seen through ``H`` centred
    at ``centres + (du, dv)`` for every integer shift ``|du|, |dv| <=
    radius``: ``(N, K)`` scores, row-major over ``(dv, du)``, -1 where a
    window reaches outside the image.

    One patch of side ``2 (half + radius) + 1`` is sampled per centre and its
    windows are read off it, the same samples as sampling every shifted
    window through ``H``, a fraction of the work.
    """
    side, size = 2 * radius + 1, 2 * half + 1
    values, _ = windows_at(image, centres, half + radius, H, keep_nan=True)
    patch = values.reshape(len(centres), side + size - 1, side + size - 1)
    inside = ~np.isnan(patch)
    patch = np.nan_to_num(patch)
    view = np.lib.stride_tricks.sliding_window_view  # (N, side, side, size, size), no copy

    def window_sums(a: np.ndarray) -> np.ndarray:
        return view(a, (size, size), axis=(1, 2)).sum(axis=(-1, -2))

    a, _ = zero_mean_unit(reference)
    num = np.einsum("nijkl,nkl->nij", view(patch, (size, size), axis=(1, 2)), a.reshape(-1, size, size))
    n = size * size
    mean = window_sums(patch) / n
    norm = np.sqrt(np.maximum(window_sums(patch * patch) - n * mean * mean, 0.0))
    ok = window_sums(inside.astype(np.float32)) == n
    return np.where(ok, num / np.maximum(norm, 1e-6), -1.0).reshape(len(centres), side * side)


def parabola_offset(left: np.ndarray, centre: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Sub-pixel offset in (-0.5, 0.5) of the vertex of the parabola through
    three equally spaced scores, the middle one the largest."""
    denom = left - 2.0 * centre + right
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = 0.5 * (left - right) / denom
    # In place where the vertex is not a maximum: a masked copy, a fraction of np.where's time on large arrays.
    np.copyto(offset, 0.0, where=np.logical_not(denom < 0))
    return np.clip(offset, -0.5, 0.5, out=offset)
