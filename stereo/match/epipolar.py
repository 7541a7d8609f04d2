"""Epipolar correlation search with the left-right check (002 sections 2.3 and 3).

Once ``M_I`` is compatible with ``Q`` (``M_I^T Q`` skew-symmetric), ``M_I`` is
the homography of a plane and maps the first image's epipole ``e`` to the
second's. In the frame of the second image warped back by ``M_I^-1`` every
epipolar line is then the line through ``u`` and ``e``: the match of ``u`` is
``u + t d(u)``, ``d`` the unit direction towards ``e`` and ``t`` the residual
parallax of ``u`` off the plane; 002 section 3's search "along ``Q u``
starting at ``M_I u``" is a 1-D search over ``t`` starting at 0.

This module owns that 1-D search for whole images at once: for every
candidate ``t`` the second image is resampled through ``M_I`` with
``cv2.remap`` and the normalised cross-correlation of every pixel's window is
formed from box-filtered products, coarse to fine over the pyramid; then the
same search from the second image back to the first, on the first image's
grid widened to where the matches reach past its edges
(:func:`backward_frame`), and the round-trip test;
then, at the finest level, the rejected pixels searched again from their
accepted neighbours' parallax (:func:`retry_rejected`); last, each match's
sub-pixel offset across its line, so that ``Q`` can be estimated again from
matches that measure both directions.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from stereo.config import MatchingConfig
from stereo.geometry.projection import apply_homography, translation
from stereo.match.census import census, hamming_cost
from stereo.match.correlate import parabola_offset
from stereo.match.sgm import SemiGlobal, aggregate, discontinuity_zone, semi_global_settings
from stereo.progress import tell

# The planes (x, y, w) of homogeneous image positions or steps, w None when
# they are not homogeneous (:func:`epipolar_lines`).
XYW = tuple[np.ndarray, np.ndarray, np.ndarray | None]

REJECT_OUTSIDE, REJECT_TEXTURE, REJECT_SCORE, REJECT_LR = 1, 2, 3, 4
REJECT_REASONS = {
    REJECT_OUTSIDE: "outside_second_image",
    REJECT_TEXTURE: "no_texture",
    REJECT_SCORE: "low_score",
    REJECT_LR: "left_right_failure",
}


def direction_field(shape: tuple[int, int], epipole: np.ndarray) -> np.ndarray:
    """``(h, w, 2)`` unit directions from each pixel towards the homogeneous
    ``epipole`` (an epipole at infinity gives parallel directions)."""
    h, w = shape
    ex, ey, ew = epipole
    # The differences in float64 along one row and one column (they cancel
    # near a finite epipole), the planes in float32: 20 times faster.
    du = np.broadcast_to((ex - ew * np.arange(w, dtype=np.float64)).astype(np.float32)[None, :], (h, w))
    dv = np.broadcast_to((ey - ew * np.arange(h, dtype=np.float64)).astype(np.float32)[:, None], (h, w))
    norm = np.hypot(du, dv)
    field = np.empty((h, w, 2), np.float32)
    np.divide(du, norm, out=field[..., 0])
    np.divide(dv, norm, out=field[..., 1])
    return field


def _box(a: np.ndarray, size: int, out: np.ndarray | None = None) -> np.ndarray:
    return cv2.boxFilter(a, cv2.CV_32F, (size, size), dst=out, borderType=cv2.BORDER_REFLECT)


@dataclass
class _Reference:
    """Box-filtered statistics of the reference image for one window size."""

    image: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    size: int

    @classmethod
    def of(cls, image: np.ndarray, size: int) -> _Reference:
        mean = _box(image, size)
        var = np.maximum(_box(image * image, size) - mean * mean, 0.0)
        return cls(image, mean, np.sqrt(var), size)


def _scores_at(ref: _Reference, target: np.ndarray, target_mask: np.ndarray, H: np.ndarray | None, qu: np.ndarray,
               qv: np.ndarray) -> np.ndarray:
    """NCC of every window of ``ref`` with ``target`` sampled at ``H(qu, qv)``."""
    pu, pv = apply_homography(H, qu, qv)
    b, m = _resampled(target, target_mask, pu, pv)
    return _ncc(ref, b, _inside(m, ref.size))


def _resampled(target: np.ndarray, target_mask: np.ndarray, pu: np.ndarray, pv: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """``target`` and its mask sampled at ``(pu, pv)``."""
    pu = pu.astype(np.float32, copy=False)
    pv = pv.astype(np.float32, copy=False)
    b = cv2.remap(target, pu, pv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.remap(target_mask, pu, pv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return b, m


def _inside(m: np.ndarray, size: int, out: np.ndarray | None = None) -> np.ndarray:
    """1 where the ``size``-px window around a pixel lies wholly inside the
    0/1 mask ``m``, else 0 (uint8). An erosion of the mask as bytes: the
    same answer as a box filter's mean of 1 (reflected edges add only
    pixels of the window itself), a quarter of the memory traffic."""
    if m.dtype != np.uint8:
        m = (m > 0).astype(np.uint8)
    return cv2.erode(m, np.ones((size, size), np.uint8), dst=out, borderType=cv2.BORDER_REFLECT)


def _ncc(ref: _Reference, b: np.ndarray, inside: np.ndarray, out: np.ndarray | None = None,
         scratch: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """NCC of every window of ``ref`` with ``b``, -1 where the window is not
    ``inside`` the target (uint8 0/1, :func:`_inside`), into ``out`` if
    given. The products and differences are formed in place, in four
    planes of ``b``'s shape (``scratch`` if given, else new ones)."""
    size = ref.size
    mean_b, tmp, var_b, cov = scratch if scratch is not None else (None, None, None, None)
    mean_b = _box(b, size, mean_b)
    tmp = np.multiply(b, b, out=tmp)
    var_b = _box(tmp, size, var_b)
    np.multiply(mean_b, mean_b, out=tmp)
    var_b -= tmp
    np.maximum(var_b, 0.0, out=var_b)
    np.multiply(ref.image, b, out=tmp)
    cov = _box(tmp, size, cov)
    np.multiply(ref.mean, mean_b, out=tmp)
    cov -= tmp
    np.sqrt(var_b, out=var_b)
    var_b *= ref.std
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.divide(cov, var_b, out=out)
    ok = np.isfinite(score)
    ok &= inside.view(bool)
    np.copyto(score, np.float32(-1.0), where=np.logical_not(ok, out=ok))
    return score


@dataclass
class _SmallWindowCost:
    """The cost planes of the second choice at discontinuities: ``1 - NCC``
    of ``reference``'s small windows, or the census cost of its ``codes``."""

    reference: _Reference | None
    codes: np.ndarray | None
    size: int

    @classmethod
    def of(cls, image: np.ndarray, semi_global: SemiGlobal) -> _SmallWindowCost:
        size = semi_global.window
        if semi_global.cost == "census":
            return cls(None, census(image, size), size)
        return cls(_Reference.of(image, size), None, size)

    def __call__(self, b: np.ndarray, m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The costs of the windows against ``b``, whose mask is ``m`` (uint8 0/1), into ``out`` if given."""
        if self.codes is not None:
            return hamming_cost(self.codes, b, m, self.size, out)
        score = _ncc(self.reference, b, _inside(m, self.size), out)
        return np.subtract(np.float32(1.0), score, out=score)


def epipolar_lines(H: np.ndarray | None, u: np.ndarray, v: np.ndarray, du: np.ndarray, dv: np.ndarray
                   ) -> tuple[XYW, XYW]:
    """The homogeneous image through ``H`` of ``(u, v) + t (du, dv)`` (arrays
    of one shape) as ``base + t step``, so that each ``t`` costs two
    multiply-adds and a division instead of a homography (``None``: the
    identity)."""
    if H is None:
        return (u, v, None), (du, dv, None)
    base = tuple(np.float32(H[i, 0]) * u + np.float32(H[i, 1]) * v + np.float32(H[i, 2]) for i in range(3))
    step = tuple(np.float32(H[i, 0]) * du + np.float32(H[i, 1]) * dv for i in range(3))
    return base, step


def along_lines(base: XYW, step: XYW, t: np.ndarray, out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions of ``base + t step`` (:func:`epipolar_lines`), in the
    first two of the three planes ``out`` if given (the third is scratch)."""
    if out is None:
        out = (None, None, None)
    x = np.multiply(t, step[0], out=out[0])
    x += base[0]
    y = np.multiply(t, step[1], out=out[1])
    y += base[1]
    if base[2] is None:
        return x, y
    w = np.multiply(t, step[2], out=out[2])
    w += base[2]
    return np.divide(x, w, out=x), np.divide(y, w, out=y)


# At the finest level a searched window counts where its central
# SEARCH_CORE x SEARCH_CORE pixels lie inside the target; beyond the
# target's edge it sees the target mirrored (as the reference's windows see
# theirs), which correlates with nothing and lowers the score as the window
# leaves the image. Whole windows inside cost a band of half a window along
# every edge of the overlap, where the DEMs of the easy corpus scenes lost
# most of what they missed (scripts/bench_corpus.py). Of 3, 5 and 7, the
# smaller cores reach a little farther, but their matches within two pixels
# of the edge, less precise, moved the GCPs of the small sample pairs and
# with them the orientation (sample_pairs/quick by tiles against whole,
# sample_pairs/hills; scripts/bench_run.py). Coarser levels, which only
# predict, keep whole windows. A tile's cut edges are not the image's:
# match_region seals them (stereo.match.dense).
SEARCH_CORE = 7


def _candidates(ref: _Reference, small: _SmallWindowCost | None, target: np.ndarray, target_mask: np.ndarray,
                H: np.ndarray | None, d: np.ndarray, t0: np.ndarray, radius: int, core: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`search_level`'s candidates ``t0 + k``: the NCC planes (K, h, w)
    of ``ref``'s windows, whether each window lies inside the target (K, h,
    w; uint8 0/1; with ``core``, whether its central ``core`` px do, the
    target mirrored beyond its edges, :data:`SEARCH_CORE`) and the ``small``
    windows' cost planes (None without)."""
    h, w = t0.shape
    u, v = np.arange(w, dtype=np.float32)[None, :], np.arange(h, dtype=np.float32)[:, None]
    base, step = epipolar_lines(H, u, v, d[..., 0], d[..., 1])
    scores = np.empty((2 * radius + 1, h, w), np.float32)
    inside = np.empty((2 * radius + 1, h, w), np.uint8)
    costs = None if small is None else np.empty((2 * radius + 1, h, w), np.float32)
    mask = (target_mask > 0).astype(np.uint8)
    m = np.empty((h, w), np.uint8)
    # The planes every candidate writes again, allocated once for all of them.
    t, b, *planes = (np.empty((h, w), np.float32) for _ in range(9))
    for i, k in enumerate(range(-radius, radius + 1)):
        np.add(t0, np.float32(k), out=t)
        pu, pv = along_lines(base, step, t, planes[:3])
        if core is None:
            cv2.remap(target, pu, pv, cv2.INTER_LINEAR, dst=b, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        else:
            cv2.remap(target, pu, pv, cv2.INTER_LINEAR, dst=b, borderMode=cv2.BORDER_REFLECT)
        cv2.remap(mask, pu, pv, cv2.INTER_NEAREST, dst=m, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        _ncc(ref, b, _inside(m, ref.size if core is None else min(core, ref.size), inside[i]), scores[i], planes[3:7])
        if small is not None:
            small(b, m, costs[i])
    return scores, inside, costs


def search_level(
    reference: np.ndarray,
    target: np.ndarray,
    target_mask: np.ndarray,
    H: np.ndarray | None,
    d: np.ndarray,
    t0: np.ndarray,
    radius: int,
    window: int,
    min_texture: float,
    semi_global: SemiGlobal | None = None,
    core: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """1-D search of every pixel of ``reference`` along ``d`` in ``target``
    (seen through ``H``), over ``t0 + k`` for integer ``|k| <= radius``.

    With ``semi_global``, where the answer jumps by more than its ``jump_px``
    within a window (:func:`stereo.match.sgm.discontinuity_zone`), the
    candidates are chosen again with its smaller windows and semi-global
    aggregation (:func:`semi_global_choice`).

    Returns ``t`` with a sub-pixel parabola fit (h, w), the score of the
    ``window``-px window at the chosen candidate, whether the peak is interior
    to the search range, whether the chosen window was inside the target
    (with ``core``, its central ``core`` px, :func:`_candidates`), whether
    the reference window is textured (its grey values, normalised to [0, 1],
    have a standard deviation above ``min_texture``),
    and the curvature of the window's score at the chosen candidate
    (``2 s_k - s_{k-1} - s_{k+1}``, per px squared; 0 at the range's ends),
    which with the score gives the match's precision (:func:`precision_along`).
    """
    ref = _Reference.of(reference, window)
    small = None if semi_global is None else _SmallWindowCost.of(reference, semi_global)
    scores, inside, costs = _candidates(ref, small, target, target_mask, H, d, t0, radius, core)
    valids = inside.view(bool)
    best, offset, centre, curvature = _peak_fit(scores)
    textured = ref.std > min_texture
    valid = _pick(valids, best)
    if semi_global is not None:
        zone = discontinuity_zone(t0 + (best.astype(np.intp) - radius) + offset, textured & valid, window,
                                  semi_global.jump_px)
        zr, zc = np.nonzero(zone)
        if len(zr):
            chosen, offset[zr, zc] = semi_global_choice(costs, t0, zr, zc, semi_global)
            # The window's scores around the new choice, at the zone's pixels only.
            best[zr, zc] = chosen
            centre[zr, zc] = scores[chosen, zr, zc]
            left = scores[np.maximum(chosen - 1, 0), zr, zc]
            right = scores[np.minimum(chosen + 1, 2 * radius), zr, zc]
            curvature[zr, zc] = 2.0 * centre[zr, zc] - left - right
            valid[zr, zc] = valids[chosen, zr, zc]
    interior = (best > 0) & (best < 2 * radius)
    t = t0 + (best.astype(np.intp) - radius) + offset
    np.copyto(curvature, 0.0, where=~interior)
    return t.astype(np.float32), centre, interior, valid, textured, curvature


def parallax_laplacian(t: np.ndarray, reach: int = 3) -> np.ndarray:
    """The Laplacian of a parallax field (px per px squared) from the values
    ``reach`` px away along the rows and columns, ``(t(u + r) + t(u - r) +
    t(v + r) + t(v - r) - 4 t) / r**2``; a reach of a few pixels reads the
    field's curvature through its own noise."""
    kernel = np.zeros((2 * reach + 1, 2 * reach + 1), np.float32)
    kernel[reach, 0] = kernel[reach, -1] = kernel[0, reach] = kernel[-1, reach] = 1.0 / reach**2
    kernel[reach, reach] = -4.0 / reach**2
    return cv2.filter2D(t.astype(np.float32), cv2.CV_32F, kernel, borderType=cv2.BORDER_REFLECT)


# The bias of a flat window on a curved parallax field, per unit of the
# field's Laplacian (px squared, :func:`parallax_laplacian` over 3 px), and
# the scale of the whole precision: the first chosen among a few values for
# the best rank correlation of the precision with the matches' real errors
# along the true epipolar lines, the second so that 68.3 % of those errors
# (a Gaussian's share) lie within it, over the calibration scenes of
# scripts/bench_error.py, which prints both per scene with --fit (figures in
# BENCHMARKS.md).
CURVATURE_BIAS_PX2 = 2.0
PRECISION_SCALE = 1.8


def precision_along(score: np.ndarray, curvature: np.ndarray, laplacian: np.ndarray, window: int) -> np.ndarray:
    """The 1-sigma precision (px) of each parallax along its epipolar line,
    from what the search measured: the score ``rho`` and ``curvature`` ``c``
    of the correlation peak, and the Laplacian of the parallax field.

    Noise: for a window of ``n = window**2`` pixels with grey-value noise of
    standard deviation ``sigma_n`` in both images, ``1 - rho`` is about
    ``sigma_n**2 / sigma_s**2`` (``sigma_s`` the window's own contrast) and the
    curvature about ``sum(g**2) / (n sigma_s**2)`` (``g`` the grey-value
    gradient along the line); a least-squares match then errs by ``2 sigma_n**2
    / sum(g**2) = 2 (1 - rho) / (n c)`` (variance), the mean of the two
    searches (:func:`both_ways`) by half that.

    Shape: a flat window on a surface whose parallax is curved measures the
    window's mean parallax, not the centre's: off by about the Laplacian times
    the window's second moment, :data:`CURVATURE_BIAS_PX2` per unit of the
    field's own (smoothed) Laplacian. On relief this term, not the noise, is
    most of the error. The two add in quadrature, times
    :data:`PRECISION_SCALE`. (The two searches' disagreement, the round trip,
    ranks the real errors worse than either and is left out.)
    """
    rho = np.clip(score, -1.0, 1.0 - 1e-4)
    noise = (1.0 - rho) / (window * window * np.maximum(curvature, 1e-3))
    shape = np.square(CURVATURE_BIAS_PX2 * laplacian)
    return (PRECISION_SCALE * np.sqrt(noise + shape)).astype(np.float32)


def _peak_fit(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Index of the largest of ``scores`` along the first axis (uint8 for
    fewer than 256 planes, else intp), the sub-pixel offset of the
    parabola's vertex there (0 at the range's ends), the largest score, and
    its second difference ``2 s_k - s_{k-1} - s_{k+1}`` (the neighbours
    clipped to the range)."""
    scores = np.ascontiguousarray(scores)
    K = scores.shape[0]
    # A running maximum over the planes (argmax along the first axis copies
    # the whole stack to make that axis contiguous). The index of the largest
    # only grows, so for fewer than 256 planes it is a running maximum of
    # bytes too, in OpenCV's comparisons: numpy's masked copies are several
    # times slower where the scores' order changes from pixel to pixel.
    centre = scores[0].copy()
    if K < 256:
        best = np.zeros(scores.shape[1:], np.uint8)
        larger = np.empty_like(best)
        for k in range(1, K):
            cv2.compare(scores[k], centre, cv2.CMP_GT, dst=larger)
            cv2.max(best, cv2.bitwise_and(larger, k, dst=larger), dst=best)
            np.maximum(centre, scores[k], out=centre)
    else:
        best = np.zeros(scores.shape[1:], np.intp)
        for k in range(1, K):
            np.copyto(best, k, where=scores[k] > centre)
            np.maximum(centre, scores[k], out=centre)
    left = _pick(scores, np.maximum(best, 1) - 1)
    right = _pick(scores, np.minimum(best + 1, K - 1))
    offset = parabola_offset(left, centre, right).astype(np.float32, copy=False)
    np.copyto(offset, 0.0, where=(best == 0) | (best == K - 1))
    bend = 2.0 * centre
    bend -= left
    bend -= right
    return best, offset, centre, bend


def _pick(planes: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``planes[k[p], p]`` at every position ``p`` of ``k``, for a C-ordered
    stack ``planes`` (K, ...): one gather by flat index, half the time of
    ``np.take_along_axis``."""
    index = k.astype(np.intp)
    index *= k.size
    index += np.arange(k.size).reshape(k.shape)
    return planes.reshape(-1).take(index)


def semi_global_choice(
    costs: np.ndarray, t0: np.ndarray, rows: np.ndarray, cols: np.ndarray, semi_global: SemiGlobal
) -> tuple[np.ndarray, np.ndarray]:
    """The candidates ``t0 + k`` chosen again at the zone's pixels ``rows``,
    ``cols`` by their cost planes ``costs`` (census or ``1 - NCC`` costs of
    windows of ``semi_global.window`` px), aggregated semi-globally over the
    level (:mod:`stereo.match.sgm`).

    Levels of more than ``semi_global.bin_above_px`` pixels are aggregated
    on 2 x 2 bins of the costs. Besides a quarter of the work, the bins
    smooth the census costs of large levels, whose single pixels are noisy:
    unbinned, the smooth ``hills`` get a clearly worse height NMAD
    (``scripts/bench_run.py``; figures in BENCHMARKS.md).

    Returns the chosen ``k + radius`` and the sub-pixel offsets (the vertex
    of the parabola through the aggregated costs) there.
    """
    h, w = t0.shape
    if 0 < semi_global.bin_above_px < h * w:
        # Aggregated on 2 x 2 bins, a quarter of the work; the costs summed
        # are then read back at each pixel by bilinear interpolation.
        half = (w // 2, h // 2)
        hh, ww = 2 * half[1], 2 * half[0]
        binned = np.empty((len(costs), half[1], half[0]), np.float32)
        for c, b in zip(costs, binned, strict=True):
            cv2.resize(c[:hh, :ww], half, dst=b, interpolation=cv2.INTER_AREA)
        t0_binned = cv2.resize(t0[:hh, :ww], half, interpolation=cv2.INTER_AREA)
        S = aggregate(binned, t0_binned, semi_global.p1, semi_global.p2)
        u, v = (cols - 0.5) / 2, (rows - 0.5) / 2
        aggregated = np.stack([_bilinear_at(np.ascontiguousarray(S[:, k, :]), u, v) for k in range(len(costs))])
    else:
        aggregated = aggregate(costs, t0, semi_global.p1, semi_global.p2)[rows, :, cols].T  # (K, N)
    best, offset, _, _ = _peak_fit(-aggregated)
    return best.astype(np.intp), offset


def _bilinear_at(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``image`` at the positions ``(u, v)`` (N,), bilinear, edges replicated."""
    n = len(u)
    width = 1024  # cv2.remap takes maps of fewer than 32767 rows
    rows = -(-n // width)
    mu = np.zeros(rows * width, np.float32)
    mv = np.zeros(rows * width, np.float32)
    mu[:n], mv[:n] = u, v
    out = cv2.remap(image, mu.reshape(rows, width), mv.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n]


def offset_across(
    reference: np.ndarray, target: np.ndarray, target_mask: np.ndarray, H: np.ndarray, d: np.ndarray,
    t: np.ndarray, window: int,
) -> np.ndarray:
    """The sub-pixel offset ``p`` of every match ``u + t d`` across its
    epipolar line, along ``n`` (``d`` turned by +90 degrees): the vertex of
    the parabola through the scores at ``u + t d + p n`` for ``p`` = -1, 0,
    +1 px (0 where the middle score is not the largest).

    A search along the epipolar lines of a ``Q`` that is a little wrong finds
    matches that are as wrong across the lines, and matches that carry no
    measurement across the lines cannot correct ``Q`` when it is estimated
    again from them (002 section 3); these offsets can. They are meant for
    that fit over many matches: one offset scatters by about 0.1 px, and the
    parabola pulls shifts towards 0 by about 15 % (the test against an exact
    shift), so ``Q`` is corrected most, not all, of the way.
    """
    h, w = reference.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    ref = _Reference.of(reference, window)
    qu = u + t * d[..., 0]
    qv = v + t * d[..., 1]
    left, centre, right = (
        _scores_at(ref, target, target_mask, H, qu - k * d[..., 1], qv + k * d[..., 0]) for k in (-1.0, 0.0, 1.0)
    )
    peak = (centre >= left) & (centre >= right)
    return np.where(peak, parabola_offset(left, centre, right), 0.0).astype(np.float32)


def smooth_fill(t: np.ndarray, good: np.ndarray, size: int = 5) -> np.ndarray:
    """Median-filter the good values of a parallax field and fill the rest
    from the nearest good pixel, so that the next finer level starts from a
    dense, blunder-free prediction."""
    if not good.any():
        return np.zeros_like(t)
    _, (ri, ci) = ndimage.distance_transform_edt(~good, return_indices=True)
    filled = t[ri, ci]
    return cv2.medianBlur(filled.astype(np.float32), size if size <= 5 else 5)


# The retries' predictions (:func:`retry_rejected`), in turn: the lowest and
# the highest accepted parallax within RETRY_NEIGHBOURHOOD px of a pixel,
# then the nearest accepted one, then each search's field from the other's
# matches (:func:`crossed_field`). Rejected pixels are mostly ones whose
# prediction fell in the wrong basin beside an occlusion, a wall or the
# image's edge, where the coarse windows blended two surfaces: the ground
# beside a wall takes the lowest parallax around it, a roof the highest
# (the side of the step the prediction missed). The neighbourhood was
# chosen among 15, 31 and 61 px on corpus scenes (scripts/bench_corpus.py).
# The two searches go wrong in different places, so one's matches often
# hold the basin the other missed (a hole wider than the neighbourhood, a
# street between tall buildings), and a first image's match that is right
# but failed the round trip gets a second image's search from it. First in
# turn, it matches more of the corpus's towns, but beside occlusions, where
# both searches fatten a near surface alike, it also passes more wrong
# matches (tests/match/test_sgm.py's step, the motorcycle of
# scripts/bench_match.py); last, it adds to what the neighbours could not.
RETRY_HYPOTHESES = ("lowest", "highest", "nearest", "crossed")
RETRY_NEIGHBOURHOOD = 31
# A retry searches this far (px) around its prediction, a neighbour's
# parallax: as far as the first search gains nothing more on those scenes,
# and 2 px loses some. The retries run only where more than
# RETRY_MIN_SHARE of the pixels the second image covers (half a window
# inside its edges) were rejected: each costs about as much as the finest
# level's first search, for a few pixels on pairs that match almost whole
# (sample_pairs/hills).
RETRY_RADIUS = 3
RETRY_MIN_SHARE = 0.03


def hypothesis_field(t: np.ndarray, good: np.ndarray, which: str, size: int = RETRY_NEIGHBOURHOOD) -> np.ndarray:
    """A prediction of the parallax at every pixel from the ``good`` pixels
    of ``t``: their ``"lowest"`` or ``"highest"`` value within the ``size``-px
    square around it (the nearest where the square holds none), or the
    ``"nearest"`` (:func:`smooth_fill`)."""
    if which == "nearest":
        return smooth_fill(t, good)
    if which not in ("lowest", "highest"):
        raise ValueError(f"hypothesis_field: which must be 'lowest', 'highest' or 'nearest', got {which!r}")
    big = np.float32(1e30)
    square = np.ones((size, size), np.uint8)
    if which == "lowest":
        extreme = cv2.erode(np.where(good, t, big).astype(np.float32), square, borderValue=float(big))
    else:
        extreme = cv2.dilate(np.where(good, t, -big).astype(np.float32), square, borderValue=-float(big))
    none = np.abs(extreme) >= big / 2
    if none.any():  # the nearest, a distance transform of the level, only where a square holds no good pixel
        extreme[none] = smooth_fill(t, good)[none]
    return extreme


def _landings(t: np.ndarray, good: np.ndarray, d: np.ndarray, offset: tuple[int, int]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the ``good`` matches ``u + t(u) d(u)`` land on a grid whose
    pixel (0, 0) is ``offset`` (x, y) on ``t``'s: columns, rows (float) and
    their ``t``."""
    rows, cols = np.nonzero(good)
    tu = t[rows, cols]
    return cols + tu * d[rows, cols, 0] - offset[0], rows + tu * d[rows, cols, 1] - offset[1], tu


def crossed_field(t: np.ndarray, good: np.ndarray, d: np.ndarray, shape: tuple[int, int],
                  offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """A prediction of the other search's parallax field from the ``good``
    matches of ``t`` (direction field ``d``): pixel ``u`` matches ``w = u +
    t(u) d(u)``, so the other field at ``w`` is ``-t(u)`` (its direction at
    ``w`` points along the same epipolar line), on the grid of ``shape``
    whose pixel (0, 0) is ``offset`` (x, y) on ``t``'s; between the matches
    it lands on, the nearest (:func:`smooth_fill`)."""
    wu, wv, tu = _landings(t, good, d, offset)
    wu, wv = np.rint(wu).astype(np.intp), np.rint(wv).astype(np.intp)
    h, w = shape
    inside = (wu >= 0) & (wu < w) & (wv >= 0) & (wv < h)
    field = np.zeros(shape, np.float32)
    landed = np.zeros(shape, bool)
    field[wv[inside], wu[inside]] = -tu[inside]
    landed[wv[inside], wu[inside]] = True
    return smooth_fill(field, landed)


def landed_on(t: np.ndarray, good: np.ndarray, d: np.ndarray, shape: tuple[int, int],
              offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The pixels of the grid of ``shape`` (pixel (0, 0) at ``offset`` on
    ``t``'s) that the round trips of the ``good`` matches of ``t`` read
    (:func:`round_trip` interpolates the other field between the pixels
    around each match, one where it falls on a pixel)."""
    wu, wv, _ = _landings(t, good, d, offset)
    h, w = shape
    out = np.zeros(shape, bool)
    for c in (np.floor(wu), np.ceil(wu)):
        for r in (np.floor(wv), np.ceil(wv)):
            inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
            out[r[inside].astype(np.intp), c[inside].astype(np.intp)] = True
    return out


def upsample_field(t: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A parallax field of level ``l + 1`` on the grid of level ``l``, in
    level-``l`` pixels: pixel ``i`` of level ``l`` is at ``i / 2`` one level up."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    up = cv2.remap(t, u / 2, v / 2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return 2.0 * up


def round_trip(t: np.ndarray, s: np.ndarray, d: np.ndarray, frame: BackwardFrame | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Distance between ``u`` and its round trip ``w + s(w) d(w)`` with
    ``w = u + t(u) d(u)`` (the left-right check of 002 section 3), and the
    backward parallax ``s(w)`` there (NaN where ``w`` leaves the field).
    ``s`` and its direction field lie on ``frame`` (default: the first
    image's own grid, with ``d``)."""
    h, w = t.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    wu = u + t * d[..., 0]
    wv = v + t * d[..., 1]
    d_s = d if frame is None else frame.direction
    su, sv = (wu, wv) if frame is None else (wu + np.float32(frame.left), wv + np.float32(frame.top))
    s_w = cv2.remap(s, su, sv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    du = cv2.remap(d_s[..., 0], su, sv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dv = cv2.remap(d_s[..., 1], su, sv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    err = np.hypot(wu + s_w * du - u, wv + s_w * dv - v)
    return np.where(np.isfinite(err), err, np.inf), s_w


# The backward search's frame reaches at most this share of the first
# image's larger side past each of its edges: how far the parallax takes the
# matches out, on the corpus's steepest scenes, is up to a third of the image.
MAX_BACKWARD_MARGIN = 0.25


@dataclass(frozen=True)
class BackwardFrame:
    """The grid of the second image's search at one level: the first image's
    grid widened by ``left``, ``top``, ``right``, ``bottom`` pixels, so that
    the matches ``u + t d`` that the parallax takes past the first image's
    edges can be checked both ways too; ``direction`` is its direction field.
    Its pixel ``(x, y)`` is the first image's ``(x - left, y - top)``."""

    left: int
    top: int
    right: int
    bottom: int
    direction: np.ndarray

    @property
    def to_first(self) -> np.ndarray:
        """The homography from this grid to the first image's."""
        return translation(-self.left, -self.top)

    @property
    def shape(self) -> tuple[int, int]:
        return self.direction.shape[:2]

    def crop(self, field: np.ndarray) -> np.ndarray:
        """``field`` on this grid cut to the first image's."""
        h, w = self.shape
        return np.ascontiguousarray(field[self.top:h - self.bottom, self.left:w - self.right])


def backward_frame(t: np.ndarray, d: np.ndarray, reach: int, epipole: np.ndarray,
                   margin: float = MAX_BACKWARD_MARGIN) -> BackwardFrame:
    """The :class:`BackwardFrame` of a level whose matches are searched at
    ``u + (t + k) d`` for ``|k| <= reach`` (``t`` the prediction, ``d`` the
    direction field, on the first image's grid; ``reach`` the search's
    radius and half its window): as far past each edge as those matches
    reach, up to ``margin`` (a share) of the larger side. Without it, a match
    taken past the edge could never pass the left-right check, and the
    pixels within the parallax's reach of the edges were mostly rejected
    (and, at the coarse levels, predicted from the nearest accepted pixels
    further in, often in the wrong basin): a band tens of pixels wide on the
    corpus's steep scenes, where the GCPs near the edges then kept their
    clicks (scripts/bench_corpus.py)."""
    h, w = t.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    spread = np.abs(d) * np.float32(reach)
    reach_u, reach_v = u + t * d[..., 0], v + t * d[..., 1]
    cap = int(np.ceil(margin * max(h, w)))

    def past(amount: float) -> int:
        return int(min(cap, max(0.0, np.ceil(amount))))

    left = past(-float(np.min(reach_u - spread[..., 0])))
    right = past(float(np.max(reach_u + spread[..., 0])) - (w - 1))
    top = past(-float(np.min(reach_v - spread[..., 1])))
    bottom = past(float(np.max(reach_v + spread[..., 1])) - (h - 1))
    shape = (h + top + bottom, w + left + right)
    return BackwardFrame(left, top, right, bottom, direction_field(shape, translation(left, top) @ epipole))


def reframe(s: np.ndarray, old: BackwardFrame | None, new: BackwardFrame, scale: int) -> np.ndarray:
    """The backward field ``s`` of the frame ``old`` (None: the first image's
    own grid) on the frame ``new`` of the level ``scale`` (1 or 2) times
    finer, in its pixels; beyond ``old`` the nearest value."""
    h, w = new.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    left, top = (0, 0) if old is None else (old.left, old.top)
    mu = (u - np.float32(new.left)) / np.float32(scale) + np.float32(left)
    mv = (v - np.float32(new.top)) / np.float32(scale) + np.float32(top)
    out = cv2.remap(s.astype(np.float32), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.float32(scale) * out


def both_ways(t: np.ndarray, s_back: np.ndarray, consistent: np.ndarray) -> np.ndarray:
    """The parallax of each ``consistent`` match as the mean of its two
    measurements: ``t`` from the first image, and ``-s_back`` from the
    second's search at the match ``w = u + t d`` (``w`` matches ``w + s(w)
    d``, so, where the parallax changes slowly, ``u`` matches ``u - s(w)
    d``); ``t`` elsewhere.

    The two searches place their windows in either image (the second's
    square in its own frame, warped by ``M_I``, and following its own
    prediction), so their errors are only partly shared away from steps,
    where the mean errs less than ``t`` alone and lowers the height NMAD of
    ``hills`` and the Pleiades pair (``scripts/bench_run.py``; figures in
    BENCHMARKS.md). Beside steps both fields blur alike (as on ``urban``),
    and the mean gains nothing there. A constant sub-pixel shift's bias towards whole
    pixels is the same in both directions and stays.
    """
    return np.where(consistent, 0.5 * (t - s_back), t).astype(np.float32)


def warp_to_first(image2: np.ndarray, mask2: np.ndarray, M: np.ndarray, shape: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The second image and its mask resampled on the first image's grid
    through ``M`` (first to second): ``W(u) = I2(M u)``.

    The positions ``M u`` are computed here and sampled by ``cv2.remap``, as
    every search samples: ``cv2.warpPerspective`` computes them block by
    block in its own threads, and its last bits then depend on how many of
    OpenCV's threads it gets, which differs when the other search runs at
    the same time (the two-thread test of tests/match/test_matcher.py found
    runs that differed)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    pu, pv = apply_homography(M, u.astype(np.float64), v.astype(np.float64))
    return _resampled(image2, mask2.astype(np.float32), pu, pv)


# Images larger than this (pixels) run the two searches of every level one
# after the other: at once they hold both searches' cost volumes, which
# raises the matcher's peak memory by more than half on the largest images
# (scripts/bench_match.py's speed and memory figures, in BENCHMARKS.md).
CONCURRENT_MAX_PIXELS = 2**21


@dataclass(frozen=True)
class ParallaxFields:
    """Result of the dense epipolar search on the level-0 grid of the first image.

    ``parallax`` (``t``): along ``direction`` (px); ``across`` (``p``): the
    offset across the epipolar line (px, along ``direction`` turned by +90
    degrees; :func:`offset_across`); ``score``: NCC; ``precision``: the 1-sigma
    precision of ``t`` (px, :func:`precision_along`); ``reason``: 0 where the
    match is accepted, else one of the ``REJECT_*`` codes; ``direction``
    (``d``): the direction field; ``second_parallax`` (``s``): the second
    image's own search, on the first image's grid through ``M_I``
    (:func:`warp_to_first`; cut to it from the :func:`backward_frame` it
    was searched on): its pixel ``w`` matches ``w + s(w) d(w)``.
    """

    parallax: np.ndarray
    across: np.ndarray
    score: np.ndarray
    reason: np.ndarray
    direction: np.ndarray
    second_parallax: np.ndarray
    precision: np.ndarray
    retried: np.ndarray


def match_fields(
    pyr1: list[np.ndarray],
    masks1: list[np.ndarray],
    pyr2: list[np.ndarray],
    masks2: list[np.ndarray],
    M_I: np.ndarray,
    epipole1: np.ndarray,
    t_coarse: np.ndarray,
    matching: MatchingConfig,
    coarse_radius: int | None = None,
    backward_margin: float = MAX_BACKWARD_MARGIN,
) -> ParallaxFields:
    """Coarse-to-fine dense epipolar matching with the left-right check.

    ``t_coarse`` is the predicted parallax on the coarsest level's grid (in
    its pixels), searched over ``+-coarse_radius`` (default
    ``matching.search_radius``), every finer level over
    ``+-matching.search_radius`` around twice the smoothed field of the level
    above. The
    window is ``matching.window`` px at level 0 and at least 5 px at coarse
    levels; at every level, discontinuities get a second choice as
    ``matching.discontinuity_*`` configures it (:func:`search_level`,
    :func:`stereo.match.sgm.semi_global_settings`). The parallaxes that pass
    the left-right check at level 0 are the mean of both searches'
    (:func:`both_ways`); ``matching.min_score``, ``lr_tolerance`` and
    ``min_texture`` decide the rejections. The second image's search runs
    on the first image's grid widened by up to ``backward_margin`` of its
    larger side past each edge (:func:`backward_frame`; 0: on its grid).

    The two searches of a level run in two threads where the first image
    has at most :data:`CONCURRENT_MAX_PIXELS`: numpy and OpenCV release the
    GIL in their array work, so on two cores the dense stage of a pair the
    size of ``sample_pairs/hills`` is clearly faster than one search after the
    other (``scripts/bench_match.py``; figures in BENCHMARKS.md).
    """
    with ThreadPoolExecutor(max_workers=2 if pyr1[0].size <= CONCURRENT_MAX_PIXELS else 1) as pool:
        return _match_fields(pool, pyr1, masks1, pyr2, masks2, M_I, epipole1, t_coarse, matching,
                             coarse_radius or matching.search_radius, backward_margin)


def _match_fields(pool: ThreadPoolExecutor, pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray],
                  masks2: list[np.ndarray], M_I: np.ndarray, epipole1: np.ndarray, t_coarse: np.ndarray,
                  matching: MatchingConfig, coarse_radius: int, backward_margin: float) -> ParallaxFields:
    """:func:`match_fields` with the thread ``pool`` for the two searches."""
    window, min_score = matching.window, matching.min_score
    lr_tolerance, min_texture = matching.lr_tolerance, matching.min_texture
    semi_global = semi_global_settings(matching)
    levels = len(pyr1)
    t = t_coarse.astype(np.float32)
    s, frame = -t, None
    for level in range(levels - 1, -1, -1):
        tell(f"level {levels - level} of {levels}")
        S = np.diag([0.5**level, 0.5**level, 1.0])
        M = S @ M_I @ np.linalg.inv(S)
        e = S @ epipole1
        shape = pyr1[level].shape
        d = direction_field(shape, e)
        coarsest = level == levels - 1
        if not coarsest:
            t = upsample_field(t, shape)
        win = window if level == 0 else max(5, window - 2 * level)
        radius = coarse_radius if coarsest else matching.search_radius
        # The second image's search runs on the first image's grid widened to
        # where this level's matches reach (backward_frame).
        new_frame = backward_frame(t, d, radius + win // 2, e, backward_margin)
        s, frame = reframe(s, frame, new_frame, 1 if coarsest else 2), new_frame
        mask2 = masks2[level].astype(np.float32)
        core = SEARCH_CORE if level == 0 else None
        forward = pool.submit(search_level, pyr1[level], pyr2[level], mask2, M, d, t, radius, win, min_texture,
                              semi_global, core)
        warped, wmask = warp_to_first(pyr2[level], masks2[level], M @ frame.to_first, frame.shape)
        backward = pool.submit(search_level, warped, pyr1[level], masks1[level].astype(np.float32), frame.to_first,
                               frame.direction, s, radius, win, min_texture, semi_global, core)
        t, score, interior, valid, textured, curvature = forward.result()
        s, score_b, interior_b, valid_b, textured_b, _ = backward.result()
        if level > 0:
            lr, _ = round_trip(t, s, d, frame)
            good = valid & textured & interior & (score >= min_score) & (lr <= max(lr_tolerance, 1.0))
            good_b = valid_b & textured_b & interior_b & (score_b >= min_score) & (wmask > 0)
            t = smooth_fill(t, good)
            s = smooth_fill(s, good_b)
    lr, s_back = round_trip(t, s, d, frame)
    t = both_ways(t, s_back, lr <= lr_tolerance)
    retried = np.zeros(t.shape, bool)
    if matching.retries:
        good = valid & textured & interior & (score >= min_score) & (lr <= lr_tolerance) & (masks1[0] > 0)
        # The share rejected is counted half a window inside the part the
        # second image covers: along its edges windows reach past it and
        # score lower (SEARCH_CORE), on every pair alike.
        inner = cv2.erode((valid & textured & (masks1[0] > 0)).astype(np.uint8), np.ones((win, win), np.uint8)) > 0
        if np.count_nonzero(good & inner) < (1.0 - RETRY_MIN_SHARE) * np.count_nonzero(inner):
            good_b = valid_b & textured_b & interior_b & (score_b >= min_score) & (wmask > 0)

            def search(t0: np.ndarray, s0: np.ndarray):
                forward = pool.submit(search_level, pyr1[0], pyr2[0], mask2, M, d, t0, RETRY_RADIUS, win, min_texture,
                                      semi_global, SEARCH_CORE)
                backward = pool.submit(search_level, warped, pyr1[0], masks1[0].astype(np.float32), frame.to_first,
                                       frame.direction, s0, RETRY_RADIUS, win, min_texture, semi_global, SEARCH_CORE)
                return forward.result(), backward.result()

            answered = valid & textured & interior & (score >= min_score) & (masks1[0] > 0)
            again, s = retry_rejected(search, _Answer(t, score, curvature, lr, good), s, score_b, good_b, d, frame,
                                      answered, textured & (masks1[0] > 0), matching)
            t, score, curvature, lr = again.t, again.score, again.curvature, again.lr
            retried = again.good & ~good
            interior |= retried
            valid |= retried
    precision = precision_along(score, curvature, parallax_laplacian(t), window)
    reason = np.zeros(t.shape, np.uint8)
    reason[lr > lr_tolerance] = REJECT_LR
    reason[(score < min_score) | ~interior] = REJECT_SCORE
    reason[~textured] = REJECT_TEXTURE
    reason[~valid | ~masks1[0]] = REJECT_OUTSIDE
    p = offset_across(pyr1[0], pyr2[0], masks2[0].astype(np.float32), M, d, t, window)
    return ParallaxFields(parallax=t, across=p, score=score, reason=reason, direction=d, second_parallax=frame.crop(s),
                          precision=precision, retried=retried)


@dataclass(frozen=True)
class _Answer:
    """The finest level's answer that :func:`retry_rejected` adds to: the
    parallax ``t`` (the mean of both searches where they agree), ``score``,
    ``curvature``, round trip ``lr`` and the accepted pixels ``good``."""

    t: np.ndarray
    score: np.ndarray
    curvature: np.ndarray
    lr: np.ndarray
    good: np.ndarray


def retry_rejected(search, answer: _Answer, s: np.ndarray, score_b: np.ndarray, good_b: np.ndarray, d: np.ndarray,
                   frame: BackwardFrame | None, answered: np.ndarray, searchable: np.ndarray, matching: MatchingConfig
                   ) -> tuple[_Answer, np.ndarray]:
    """The finest level's ``searchable`` pixels (textured, in the first
    image) that were rejected, searched again
    ``matching.retries`` times from the predictions of
    :data:`RETRY_HYPOTHESES` in turn (:func:`hypothesis_field`; the second
    image's field from the opposite extreme, its parallax running the other
    way; ``"crossed"``: each field from the other's matches), both ways and
    with the same checks; a pixel that passes them takes the new match, and
    accepted pixels keep theirs, so a retry only adds. The second image's
    field takes a retry's match where it had none, or where it scores higher
    and no accepted match's round trip reads it: a first image's match that
    is right fails the round trip where the second's search went wrong at
    its end.

    ``search(t0, s0)`` runs both searches of the level from the predictions
    ``t0`` and ``s0`` and returns their :func:`search_level` answers;
    ``answer`` is the level's answer so far, ``s``, ``score_b`` and
    ``good_b`` the second image's field, its scores and its good pixels (on
    ``frame``, None: the first image's grid), ``d`` the first image's
    direction field, and ``answered`` the first image's pixels whose match
    passed every check but perhaps the round trip. Returns the answer with
    the pixels the retries added, and the second image's field with its own.
    """
    t, score, curvature, lr, good = (np.array(a) for a in (answer.t, answer.score, answer.curvature, answer.lr,
                                                             answer.good))
    s, score_b, good_b = s.copy(), score_b.copy(), good_b.copy()
    opposite = {"lowest": "highest", "highest": "lowest", "nearest": "nearest"}
    min_score, lr_tolerance = matching.min_score, matching.lr_tolerance
    d_s, shape_s = (d, t.shape) if frame is None else (frame.direction, frame.shape)
    to_s = (0, 0) if frame is None else (-frame.left, -frame.top)

    def trip(t_: np.ndarray, s_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return round_trip(t_, s_, d, frame)

    for i in range(matching.retries):
        if not (searchable & ~good).any():
            break
        which = RETRY_HYPOTHESES[i % len(RETRY_HYPOTHESES)]
        if which == "crossed":
            t0 = crossed_field(s, good_b, d_s, t.shape, (-to_s[0], -to_s[1]))
            s0 = crossed_field(t, answered, d, shape_s, to_s)
            # Only where the other's matches land: none land where one image's view is hidden from the other's.
            reach_t = landed_on(s, good_b, d_s, t.shape, (-to_s[0], -to_s[1]))
            reach_s = landed_on(t, answered, d, shape_s, to_s)
        else:
            t0, s0 = hypothesis_field(t, good, which), hypothesis_field(s, good_b, opposite[which])
            reach_t = reach_s = True
        (nt, nscore, ninterior, nvalid, _, ncurvature), (ns, nscore_b, ninterior_b, nvalid_b, ntextured_b, _) = \
            search(t0, s0)
        free = ~good_b | ((nscore_b > score_b) & ~landed_on(t, good, d, shape_s, to_s))
        new_b = free & reach_s & nvalid_b & ntextured_b & ninterior_b & (nscore_b >= min_score)
        s = np.where(new_b, ns, s)
        score_b = np.where(new_b, nscore_b, score_b)
        good_b |= new_b
        # The first image's earlier answers whose round trip closes now.
        olr, os_back = trip(t, s)
        closed = ~good & searchable & answered & (olr <= lr_tolerance)
        t = np.where(closed, both_ways(t, os_back, closed), t)
        lr = np.where(closed, olr, lr)
        good |= closed
        nlr, ns_back = trip(nt, s)
        new = ~good & searchable & reach_t & nvalid & ninterior & (nscore >= min_score) & (nlr <= lr_tolerance)
        t = np.where(new, both_ways(nt, ns_back, new), t)
        score = np.where(new, nscore, score)
        curvature = np.where(new, ncurvature, curvature)
        lr = np.where(new, nlr, lr)
        good |= new
        answered = answered | new
    return _Answer(t, score, curvature, lr, good), s


def grid_points(shape: tuple[int, int], step: int, origin: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (N,) of the grid points (level-0 pixels ``step // 2
    + k step``) in fields of ``shape`` whose pixel (0, 0) is at level-0
    position ``origin`` (integers), so that tiles share one grid."""
    h, w = shape
    first_col = (step // 2 - int(origin[0])) % step
    first_row = (step // 2 - int(origin[1])) % step
    rows, cols = np.mgrid[first_row:h:step, first_col:w:step]
    return rows.ravel(), cols.ravel()


def fields_to_matches(fields: ParallaxFields, M_I: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                      origin: tuple[float, float] = (0.0, 0.0)
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels ``rows``, ``cols`` (N,) of the fields (the grid points,
    :func:`grid_points`, and any others) as points of the first image with
    their matches in the second: ``uv1``, ``uv2`` (N, 2) on the searched epipolar
    lines, ``across`` (N, 2) the matches moved by the offsets across the
    lines, ``score`` (N,), ``reason`` (N,) and ``precision`` (N,), the
    1-sigma precision of ``uv2`` along its line in pixels of the second image
    (the field's, in the first image's, times the length ``M_I`` gives a
    one-pixel step along the line there)."""
    t = fields.parallax[rows, cols].astype(float)
    p = fields.across[rows, cols].astype(float)
    d = fields.direction[rows, cols].astype(float)
    u = cols + t * d[:, 0] + origin[0]
    v = rows + t * d[:, 1] + origin[1]
    uv2 = np.column_stack(apply_homography(M_I, u, v))
    across = np.column_stack(apply_homography(M_I, u - p * d[:, 1], v + p * d[:, 0]))
    stepped = np.column_stack(apply_homography(M_I, u + d[:, 0], v + d[:, 1]))
    precision = fields.precision[rows, cols].astype(float) * np.linalg.norm(stepped - uv2, axis=1)
    uv1 = np.column_stack([cols + origin[0], rows + origin[1]]).astype(float)
    return uv1, uv2, across, fields.score[rows, cols].astype(float), fields.reason[rows, cols], precision
