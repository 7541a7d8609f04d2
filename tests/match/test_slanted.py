"""Slanted, same-surface windows against an exact parallax field with a step."""

from __future__ import annotations

import cv2
import numpy as np

from stereo.match import dense, slanted
from stereo.match.slanted import slanted_parallax

from .synthetic import texture

SIZE = 96
STEP_COL = 48


def _truth() -> np.ndarray:
    """A sloping surface (0.3 px of parallax per column) beside a tilted
    higher one, with a 6 px jump between them at column ``STEP_COL``."""
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    return np.where(u < STEP_COL, 2.0 + 0.03 * u, 9.0 - 0.02 * v).astype(np.float32)


def _pair(truth: np.ndarray):
    """The second image a texture (blurred as by a lens); the first one
    sampled from it so that its pixel ``(u, v)`` matches ``(u + truth, v)``
    exactly (lines along rows)."""
    target = cv2.GaussianBlur(texture(SIZE + 32, seed=3)[:SIZE, : SIZE + 32], (0, 0), 1.0)
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    reference = cv2.remap(target, u + truth, v, cv2.INTER_CUBIC)
    d = np.zeros((SIZE, SIZE, 2), np.float32)
    d[..., 0] = 1.0
    return reference, target, d


def _near_the_step() -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.mgrid[8 : SIZE - 8 : 2, STEP_COL - 4 : STEP_COL + 4]
    return rows.ravel(), cols.ravel()


def _refine_noisy(truth: np.ndarray):
    reference, target, d = _pair(truth)
    rng = np.random.default_rng(0)
    noisy = (truth + rng.uniform(-0.4, 0.4, truth.shape)).astype(np.float32)
    rows, cols = _near_the_step()
    valid = np.ones(truth.shape, bool)
    mask = np.ones(target.shape, np.float32)
    t = slanted_parallax(reference, valid, target, mask, np.eye(3), d, noisy, rows, cols, 9)
    return noisy[rows, cols], t, truth[rows, cols]


def test_windows_beside_a_jump_find_the_parallax():
    """Within 4 px of a 6 px jump, parallaxes off by up to 0.4 px (as the
    census windows leave them) come back to a few hundredths of a pixel: the
    floor of a 9 px window's parabola, 0.045 px on this texture with exact
    parallaxes given."""
    truth = _truth()
    before, after, exact = _refine_noisy(truth)
    err_before, err_after = np.abs(before - exact), np.abs(after - exact)
    assert np.median(err_before) > 0.15
    assert np.median(err_after) < 0.1
    assert np.median(err_after) < 0.5 * np.median(err_before)
    assert np.percentile(err_after, 95) < 0.3


def test_without_the_same_surface_support_the_jump_pulls_the_window(monkeypatch):
    """What the support is for: with every pixel of the window in it (one
    plane fitted across the jump, no two surfaces), the values it changes
    are off by a pixel."""
    monkeypatch.setattr(slanted, "SUPPORT_PX", 100.0)
    monkeypatch.setattr(slanted, "TWO_SURFACES_PX", np.inf)
    truth = _truth()
    before, after, exact = _refine_noisy(truth)
    changed = after != before
    assert changed.any()
    assert np.median(np.abs(after[changed] - exact[changed])) > 0.5


def _refine_blurred(sigma: float):
    """The step blurred along the lines over about ``sigma`` px either side,
    as the census choice leaves it, refined within 3 px of it."""
    truth = _truth()
    reference, target, d = _pair(truth)
    blurred = cv2.GaussianBlur(truth, (0, 0), sigmaX=sigma, sigmaY=0.01)
    rows, cols = np.mgrid[8 : SIZE - 8 : 2, STEP_COL - 3 : STEP_COL + 3]
    rows, cols = rows.ravel(), cols.ravel()
    valid = np.ones(truth.shape, bool)
    mask = np.ones(target.shape, np.float32)
    t = slanted_parallax(reference, valid, target, mask, np.eye(3), d, blurred, rows, cols, 9)
    return np.abs(blurred[rows, cols] - truth[rows, cols]), np.abs(t - truth[rows, cols])


def test_two_surfaces_undo_a_blurred_step(monkeypatch):
    """Beside a step blurred by 1.5 px, the pixels err by 0.7 px (median);
    the planes of the two plateaus bring them to 0.2 px, where one plane
    through the values near each centre's own follows the blur (0.64 px)."""
    before, two = _refine_blurred(1.5)
    monkeypatch.setattr(slanted, "TWO_SURFACES_PX", np.inf)
    _, one = _refine_blurred(1.5)
    assert np.median(before) > 0.6
    assert np.median(two) < 0.3
    assert np.median(two) < 0.5 * np.median(one)


def _both_images_beside_a_blurred_step(shift_back: float = 0.0):
    """The forward field and the second image's (on the first image's grid,
    the second image there being ``target`` itself: lines along rows, M_I the
    identity) blurred by 1 px across the step, measured by
    :func:`slanted.slanted_measure` and then with the second image's too."""
    truth = _truth()
    reference, target, d = _pair(truth)
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    # The second image's pixel w shows the first's u with w = u + truth(u):
    # w = 1.03 u + 2 on the left surface, u + 9 - 0.02 v on the right one.
    s_true = np.where(u < 1.03 * STEP_COL + 1.5, -(2 + 0.03 * (u - 2) / 1.03), -(9 - 0.02 * v)).astype(np.float32)
    blurred = cv2.GaussianBlur(truth, (0, 0), sigmaX=1.0, sigmaY=0.01)
    s_blurred = cv2.GaussianBlur(s_true, (0, 0), sigmaX=1.0, sigmaY=0.01) + np.float32(shift_back)
    rows, cols = np.mgrid[8 : SIZE - 8 : 2, STEP_COL - 3 : STEP_COL + 3]
    rows, cols = rows.ravel(), cols.ravel()
    valid = np.ones(truth.shape, bool)
    forward = slanted.slanted_measure(reference, valid, target, np.ones(target.shape, np.float32), np.eye(3), d,
                                      blurred, rows, cols, 9)
    warped = np.ascontiguousarray(target[:, :SIZE])
    both = slanted.with_backward(forward, rows, cols, d, warped, np.ones(warped.shape, np.float32), reference,
                                 np.ones(reference.shape, bool), s_blurred, 9)
    return forward, both, truth[rows, cols]


def test_the_second_images_measurement_joins_the_first_beside_a_step():
    """Where both images' slanted windows have two planes, their mean errs
    less than the first's alone (0.063 against 0.107 px here); a second
    image's field that disagrees by more than BACK_AGREE_PX is left out."""
    forward, both, exact = _both_images_beside_a_blurred_step()
    two = forward.two_planes
    assert two.sum() > 100
    assert np.array_equal(both[~two], forward.t[~two])
    assert np.mean(both[two] != forward.t[two]) > 0.3
    err_forward, err_both = np.median(np.abs(forward.t - exact)[two]), np.median(np.abs(both - exact)[two])
    assert err_both < 0.8 * err_forward
    forward, both, _ = _both_images_beside_a_blurred_step(shift_back=3.0 * slanted.BACK_AGREE_PX)
    assert np.array_equal(both, forward.t)


def test_no_correlation_keeps_the_parallax_given():
    truth = _truth()
    reference, _, d = _pair(truth)
    unrelated = cv2.GaussianBlur(np.random.default_rng(1).random((SIZE, SIZE + 32), np.float32), (0, 0), 1.0)
    rows, cols = _near_the_step()
    valid = np.ones(truth.shape, bool)
    mask = np.ones(unrelated.shape, np.float32)
    t = slanted_parallax(reference, valid, unrelated, mask, np.eye(3), d, truth, rows, cols, 9)
    assert np.mean(t == truth[rows, cols]) > 0.95


def test_a_support_that_leaves_the_second_image_keeps_the_parallax_given():
    truth = _truth()
    reference, target, d = _pair(truth)
    rows, cols = _near_the_step()
    valid = np.ones(truth.shape, bool)
    mask = np.ones(target.shape, np.float32)
    mask[:, STEP_COL : STEP_COL + 6] = 0.0  # where the left surface's windows land
    noisy = (truth + 0.3).astype(np.float32)
    t = slanted_parallax(reference, valid, target, mask, np.eye(3), d, noisy, rows, cols, 9)
    left = cols < STEP_COL
    assert np.all(t[left] == noisy[rows[left], cols[left]])


def test_the_zone_is_near_steps_not_on_slopes():
    truth = _truth()  # a 6 px jump at STEP_COL; slopes of 0.03 and 0.02 px per pixel
    valid = np.ones(truth.shape, bool)
    zone = slanted.step_zone(truth, valid, 9)
    cols = np.arange(SIZE)
    near = np.abs(cols - (STEP_COL - 0.5)) < slanted.STEP_REACH_PX + 1  # within the reach of the jump's two pixels
    assert np.all(zone[:, near])
    assert not np.any(zone[:, ~near])
    valid[:, STEP_COL:] = False  # a step to rejected pixels is no step
    assert not np.any(slanted.step_zone(truth, valid, 9))


def _bending() -> np.ndarray:
    """A surface that bends within a window: up to 0.8 px of parallax off
    the window's own plane across 11 px."""
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    return (4.0 + 2.0 * np.sin(u / 5.0) * np.cos(v / 7.0)).astype(np.float32)


def _measure_bending(sigma: float, field_noise: float = 0.25):
    truth = _bending()
    reference, target, d = _pair(truth)
    rng = np.random.default_rng(2)
    noisy = (truth + rng.uniform(-field_noise, field_noise, truth.shape)).astype(np.float32)
    rows, cols = np.mgrid[10 : SIZE - 10 : 2, 10 : SIZE - 10 : 2]
    rows, cols = rows.ravel(), cols.ravel()
    valid = np.ones(truth.shape, bool)
    mask = np.ones(target.shape, np.float32)
    t, _ = slanted.shaped_measure(reference, valid, target, mask, np.eye(3), d, noisy, rows, cols, 11, sigma, 0.6)
    return t, noisy[rows, cols], truth[rows, cols]


def test_windows_along_the_field_measure_a_bending_surface():
    """Where the surface bends within the window, windows sampled along the
    smoothed field come far closer to the truth than the field they start
    from, and than windows that follow one plane each: the slanted stage's
    plane, fitted to the same field, leaves the bend's part off the plane."""
    shaped, before, exact = _measure_bending(2.0)
    err_before, err_shaped = np.abs(before - exact), np.abs(shaped - exact)
    truth = _bending()
    reference, target, d = _pair(truth)
    rng = np.random.default_rng(2)
    noisy = (truth + rng.uniform(-0.25, 0.25, truth.shape)).astype(np.float32)
    rows, cols = np.mgrid[10 : SIZE - 10 : 2, 10 : SIZE - 10 : 2]
    planes = slanted_parallax(reference, np.ones(truth.shape, bool), target, np.ones(target.shape, np.float32),
                              np.eye(3), d, noisy, rows.ravel(), cols.ravel(), 11)
    err_planes = np.abs(planes - exact)
    assert np.median(err_shaped) < 0.07
    assert np.median(err_shaped) < 0.4 * np.median(err_before)
    assert np.median(err_shaped) < 0.6 * np.median(err_planes)


def test_the_smoothing_trades_the_fields_noise_against_the_bends():
    """A smoothing much wider than the bends loses them; none at all keeps
    the field's noise in the windows' shapes: both measure worse than the
    default's sigma."""
    errors = {sigma: np.median(np.abs(t - exact)) for sigma in (0.3, 1.0, 12.0)
              for t, _, exact in [_measure_bending(sigma, field_noise=0.4)]}
    assert errors[1.0] < 0.5 * errors[0.3] and errors[1.0] < 0.5 * errors[12.0]


def test_windows_along_the_field_keep_the_parallax_given_without_correlation():
    truth = _bending()
    reference, _, d = _pair(truth)
    unrelated = cv2.GaussianBlur(np.random.default_rng(1).random((SIZE, SIZE + 32), np.float32), (0, 0), 1.0)
    rows, cols = np.mgrid[10 : SIZE - 10 : 4, 10 : SIZE - 10 : 4]
    t, taken = slanted.shaped_measure(reference, np.ones(truth.shape, bool), unrelated,
                                      np.ones(unrelated.shape, np.float32), np.eye(3), d, truth, rows.ravel(),
                                      cols.ravel(), 11, 3.0, 0.6)
    assert np.mean(t == truth[rows.ravel(), cols.ravel()]) > 0.95
    assert np.array_equal(t == truth[rows.ravel(), cols.ravel()], ~taken)


def test_on_flat_ground_the_square_window_decides():
    """Where the ground is flat the shape is the field's noise alone: the
    square window at the centre's parallax correlates better nearly
    everywhere, and the few shaped answers taken are no worse than the
    field was."""
    truth = np.full((SIZE, SIZE), 4.0, np.float32)
    reference, target, d = _pair(truth)
    noisy = (truth + np.random.default_rng(4).normal(0.0, 0.15, truth.shape)).astype(np.float32)
    rows, cols = (a.ravel() for a in np.mgrid[10 : SIZE - 10 : 2, 10 : SIZE - 10 : 2])
    t, taken = slanted.shaped_measure(reference, np.ones(truth.shape, bool), target, np.ones(target.shape, np.float32),
                                      np.eye(3), d, noisy, rows, cols, 11, 1.0, 0.6)
    assert np.mean(taken) < 0.5
    assert np.median(np.abs(t - 4.0)[taken]) <= np.median(np.abs(noisy[rows, cols] - 4.0))


def test_bending_is_the_rms_off_the_windows_plane():
    """The box-filter bending equals a least-squares plane's RMS residual
    over each window of the smoothed field, is nil on a plane and exceeds
    the dense stage's threshold on a surface that bends within a window."""
    truth = _bending()
    valid = np.ones(truth.shape, bool)
    valid[::7, ::5] = False
    b = slanted.bending(truth, valid, 1.0, 9)
    f = slanted.smoothed_field(truth, valid, 1.0).astype(np.float64)
    off = np.arange(-4, 5)
    dv, du = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    design = np.column_stack([np.ones(81), du, dv])
    for r, c in [(20, 30), (41, 17), (60, 60)]:
        z = f[r + dv, c + du]
        residual = z - design @ np.linalg.lstsq(design, z, rcond=None)[0]
        assert abs(b[r, c] - np.sqrt(np.mean(residual**2))) < 1e-4
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    plane = (3.0 + 0.4 * u - 0.25 * v).astype(np.float32)
    assert np.max(slanted.bending(plane, np.ones(plane.shape, bool), 1.0, 9)[8:-8, 8:-8]) < 1e-3
    assert np.median(b[8:-8, 8:-8]) > dense.BEND_PX


def test_smoothed_field_averages_the_good_pixels_only():
    t = np.full((40, 40), 3.0, np.float32)
    good = np.zeros(t.shape, bool)
    good[:, :20] = True
    t[:, 20:] = 100.0  # bad pixels' values must not leak in
    t[:, 10] = 5.0  # one good column off by 2
    out = slanted.smoothed_field(t, good, 1.5)
    assert np.allclose(out[:, :4], 3.0, atol=1e-4)  # beyond the Gaussian's reach from the odd column
    assert 3.4 < out[5, 10] < 3.6 and 3.1 < out[5, 8] < out[5, 9] < out[5, 10]  # spread out, not kept
    assert np.allclose(out[:, 17:22], 3.0, atol=1e-4)  # the bad pixels beside the good part take its value
    assert np.allclose(out[:, 35:], 100.0)  # no good pixel near: its own value
