"""Reproduce Table 1 of 001 (Hartley, "Lines and Points in Three Views and the
Trifocal Tensor", section 13): projective reconstruction from 15 lines in three
640 x 484 views with gaussian noise of 0.1 to 4 px on the line end points.

The paper's scene (two houses photographed three times, edges matched by hand)
is not available; this builds an equivalent one: 15 edges of two gabled houses
(edges that appear as lines in the images, as the paper chose them, not joins
of arbitrary vertices; occlusion is not modelled), all inside the three
640 x 484 images, seen by three cameras with the epipoles the paper reports:
the first camera's centre at (8249, 2006) in the second image and at
(-17876, 23000) in the third. The paper gives no distances; here the first
camera stands 18 m before the houses and the others 4 m and 5 m from it
(BASELINES), a step between hand-held photographs. The epipolar errors scale
roughly inversely with these baselines.

Each trial adds noise to the end points, estimates the tensor (adaptive
weights, recomputation method: 001 section 12 steps 1-8), retrieves the cameras
and, in the second set of columns, refines them by Levenberg-Marquardt
(section 11.1); the lines are reconstructed from the three planes (section 10).
Columns, as in the paper:

* residual: RMS perpendicular distance (px) of the images of the reconstructed
  lines from the measured noisy end points, over all end points of all images;
* epipolar error 1, 2: ``180 / pi * min(|p - p'|, |p + p'|)`` for the unit
  homogeneous epipoles ``p`` (true) and ``p'`` (estimated) of the first camera's
  centre in the second and third images, in pixel coordinates centred on the
  image centre (approximately the angle, in degrees, between the directions
  to the far epipoles).

The column "floor" is the expected residual of an optimal fit,
``sigma * sqrt(12 / 90)`` (90 end-point distances, 78 degrees of freedom);
``--optimum`` also runs that fit (001 section 11.2) to confirm it. The paper's
residuals up to 2 px (0.17-0.18 sigma) are half of it, below what any estimate
can reach under the definition above, while its 3 and 4 px rows (0.33 and
0.34 sigma) sit at it.

Usage: ``python scripts/trifocal_table1.py [--trials 100] [--seed 0] [--optimum]``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from stereo.errors import StereoError
from stereo.geometry.normalize import normalizing_transform
from stereo.geometry.trifocal import trifocal_from_matches
from stereo.geometry.trifocal_cameras import cameras_from_trifocal, refine_cameras
from stereo.geometry.trifocal_reconstruction import reconstruct_lines

#: Table 1 of 001 (section 13), copied from the paper's text: noise (px) ->
#: (residual error, epipolar error 1, epipolar error 2). The paper's last row,
#: 17 real lines (3.10e-01, 2.55e-01, 7.27e-01), has no synthetic counterpart.
PAPER_TABLE1 = {
    0.1: (1.82e-02, 4.55e-01, 4.27e-01),
    0.25: (4.50e-02, 1.15e00, 1.07e00),
    0.5: (8.89e-02, 2.31e00, 2.14e00),
    1.0: (1.74e-01, 4.50e00, 4.26e00),
    2.0: (3.38e-01, 7.29e00, 7.44e00),
    3.0: (9.96e-01, 8.10e01, 2.56e01),
    4.0: (1.36e00, 2.15e01, 2.84e01),
}

#: Image size of 001 section 13, (width, height) in pixels.
IMAGE_SIZE = (640, 484)
#: The epipoles of 001 section 13: the first camera's centre seen in the second
#: and third images, (u, v) in pixels.
PAPER_EPIPOLES = ((8249.0, 2006.0), (-17876.0, 23000.0))

# The scene, in metres: x to the right, y away from the cameras, z up.
HOUSE_FRONT = {"corner": (0.0, 0.0), "width": 8.0, "depth": 6.0, "wall": 4.0, "ridge": 6.5, "turn": 0.0,
               "gable_front": True}
HOUSE_BACK = {
    "corner": (11.0, 7.0), "width": 7.0, "depth": 8.0, "wall": 3.5, "ridge": 6.0,
    "turn": np.deg2rad(20.0), "gable_front": False,
}
#: First camera: centre and the point it looks at; the others are placed
#: BASELINES metres from it along the directions the paper's epipoles imply.
CAMERA_CENTRE = np.array([9.5, -18.0, 2.0])
CAMERA_TARGET = np.array([9.0, 6.0, 3.0])
BASELINES = (4.0, 5.0)
FOCAL = 600.0  # pixels: a 56 degree horizontal field of view
ROLLS = (0.0, np.deg2rad(3.0), np.deg2rad(-4.0))


def house_vertices(corner, width, depth, wall, ridge, turn, gable_front) -> dict[str, np.ndarray]:
    """Named corners of a gabled house: ground g*, eaves e*, ridge r* (front 0, back 1)."""
    local = {
        "g00": (0, 0, 0), "g10": (width, 0, 0), "g01": (0, depth, 0), "g11": (width, depth, 0),
        "e00": (0, 0, wall), "e10": (width, 0, wall), "e01": (0, depth, wall), "e11": (width, depth, wall),
    }
    if gable_front:  # ridge runs away from the cameras
        local |= {"r0": (width / 2, 0, ridge), "r1": (width / 2, depth, ridge)}
    else:  # ridge runs across
        local |= {"r0": (0, depth / 2, ridge), "r1": (width, depth / 2, ridge)}
    c, s = np.cos(turn), np.sin(turn)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([corner[0], corner[1], 0.0])
    return {k: origin + R @ np.array(v, dtype=float) for k, v in local.items()}


#: The 15 edges, as pairs of named corners, visible from the cameras.
FRONT_EDGES = [
    ("g00", "g10"), ("g00", "e00"), ("g10", "e10"), ("e00", "r0"), ("e10", "r0"),
    ("g10", "g11"), ("g11", "e11"), ("e10", "e11"), ("r0", "r1"), ("e00", "e10"),
]
BACK_EDGES = [("g00", "g10"), ("e00", "e10"), ("r0", "r1"), ("g10", "e10"), ("e10", "r1")]


def scene_lines() -> np.ndarray:
    """The 15 space lines as end points, (15, 2, 3) in metres."""
    front = house_vertices(**HOUSE_FRONT)
    back = house_vertices(**HOUSE_BACK)
    ends = [(front[a], front[b]) for a, b in FRONT_EDGES] + [(back[a], back[b]) for a, b in BACK_EDGES]
    return np.array(ends)


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.vstack([x, y, z])


def scene_cameras() -> list[np.ndarray]:
    """Three 3x4 cameras ``K R (I | -C)`` with the paper's epipoles.

    The second and third centres lie ``BASELINES`` metres from the first along
    ``R_j^T K^-1 e_j`` for the paper's epipoles ``e_j``; as each camera looks at
    the target, ``R_j`` depends on its centre, so the two are solved for by
    fixed-point iteration (the baselines being small, it converges at once).
    """
    K = np.array([[FOCAL, 0.0, (IMAGE_SIZE[0] - 1) / 2], [0.0, FOCAL, (IMAGE_SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cams = [K @ _look_at(CAMERA_CENTRE, CAMERA_TARGET, ROLLS[0]) @ np.hstack([np.eye(3), -CAMERA_CENTRE[:, None]])]
    for epipole, baseline, roll in zip(PAPER_EPIPOLES, BASELINES, ROLLS[1:]):
        direction = np.linalg.solve(K, [epipole[0], epipole[1], 1.0])
        centre = CAMERA_CENTRE.copy()
        for _ in range(50):
            R = _look_at(centre, CAMERA_TARGET, roll)
            offset = R.T @ direction
            centre = CAMERA_CENTRE - baseline * offset / np.linalg.norm(offset)
        cams.append(K @ R @ np.hstack([np.eye(3), -centre[:, None]]))
    return cams


def project_segments(P: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(L, 2, 3) space end points -> (L, 2, 2) image end points."""
    x = np.concatenate([ends, np.ones(ends.shape[:2] + (1,))], axis=2) @ P.T
    return x[..., :2] / x[..., 2:]


def epipole_error(p_true: np.ndarray, p_est: np.ndarray) -> float:
    """001 section 13: ``180 / pi * min(|p - p'|, |p + p'|)`` of unit vectors."""
    p, q = p_true / np.linalg.norm(p_true), p_est / np.linalg.norm(p_est)
    return float(np.degrees(min(np.linalg.norm(p - q), np.linalg.norm(p + q))))


def _centred_epipole(P: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The image of ``centre`` (4-vector) by ``P`` in image-centred pixels."""
    shift = np.array([[1.0, 0.0, -(IMAGE_SIZE[0] - 1) / 2], [0.0, 1.0, -(IMAGE_SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    return shift @ P @ centre


def line_residual(cameras, space_lines: np.ndarray, segs) -> float:
    """RMS distance (px) of the images of the space lines (L, 2, 4) from the
    end points of ``segs`` (three (L, 2, 2) arrays)."""
    d = []
    for P, seg in zip(cameras, segs):
        x = space_lines @ P.T  # (L, 2, 3) two image points of each line
        line = np.cross(x[:, 0], x[:, 1])
        line /= np.hypot(line[:, 0], line[:, 1])[:, None]
        d.append(np.einsum("li,lei->le", line[:, :2], seg) + line[:, 2:3])
    return float(np.sqrt(np.mean(np.square(d))))


def optimal_lines(cameras, segs) -> float:
    """The optimal solution of 001 section 11.2 for lines, as a yardstick.

    Varies the 24 entries of ``P2``, ``P3`` and each line's images ``l2``, ``l3``
    (the paper's parametrisation; ``l1`` follows by eq. (2)) to minimise the
    end-point distances in all three images, in each image's normalised
    coordinates. Returns the RMS distance (px). The fit has 90 distances and
    15 * 4 + 18 = 78 degrees of freedom, so its expected RMS is
    ``sigma * sqrt(12 / 90) = 0.37 sigma`` whatever the method.
    """
    H = [normalizing_transform(s.reshape(-1, 2)) for s in segs]
    scale = np.array([h[0, 0] for h in H])
    ends = [np.concatenate([s, np.ones(s.shape[:2] + (1,))], axis=2) @ h.T for s, h in zip(segs, H)]
    G = np.eye(4)
    G[:3, :3] = np.linalg.inv(H[0])
    cams = [h @ P @ G for h, P in zip(H, cameras)]
    n = len(segs[0])

    def unit(l):
        return l / np.hypot(l[:, 0], l[:, 1])[:, None]

    def residuals(p):
        P2, P3 = p[:12].reshape(3, 4), p[12:24].reshape(3, 4)
        l2, l3 = p[24:].reshape(2, n, 3)
        l1 = (l2 @ P2[:, :3]) * (l3 @ P3[:, 3])[:, None] - (l3 @ P3[:, :3]) * (l2 @ P2[:, 3])[:, None]
        return np.concatenate(
            [np.einsum("li,lei->le", unit(l), e).ravel() / c for l, e, c in zip((l1, l2, l3), ends, scale)]
        )

    l2, l3 = (unit(np.cross(e[:, 0], e[:, 1])) for e in ends[1:])
    p0 = np.concatenate([(cams[1] / np.linalg.norm(cams[1])).ravel(), (cams[2] / np.linalg.norm(cams[2])).ravel(),
                         l2.ravel(), l3.ravel()])
    sparsity = lil_matrix((6 * n, len(p0)), dtype=int)
    sparsity[:, :24] = 1
    for view, blocks in ((0, (0, 1)), (1, (0,)), (2, (1,))):
        for line in range(n):
            rows = slice(2 * (n * view + line), 2 * (n * view + line) + 2)
            for blk in blocks:
                start = 24 + 3 * (blk * n + line)
                sparsity[rows, start : start + 3] = 1
    fit = least_squares(residuals, p0, method="trf", jac_sparsity=sparsity)
    return float(np.sqrt(np.mean(fit.fun**2)))


def scene() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The three cameras and the exact (15, 2, 2) end points in each image."""
    cams = scene_cameras()
    return cams, [project_segments(P, scene_lines()) for P in cams]


def run_trial(rng: np.random.Generator, sigma: float, cams, segs, optimum: bool = False) -> dict[str, tuple]:
    """One noisy trial: ``{"linear": (residual, epi1, epi2), "lm": (...)}``,
    and ``"optimum": (residual,)`` of :func:`optimal_lines` if asked."""
    noisy = [s + rng.normal(0.0, sigma, s.shape) for s in segs]
    centre = np.linalg.svd(cams[0])[2][-1]
    true_epi = [_centred_epipole(P, centre) for P in cams[1:]]
    origin = np.array([0.0, 0.0, 0.0, 1.0])  # the centre of P1 = (I | 0)
    est = cameras_from_trifocal(trifocal_from_matches(lines=tuple(noisy)))
    out = {}
    for name in ("linear", "lm"):
        if name == "lm":
            est = refine_cameras(est, lines=tuple(noisy))
        space = reconstruct_lines(*est, *noisy)
        epi = [epipole_error(t, _centred_epipole(P, origin)) for t, P in zip(true_epi, est[1:])]
        out[name] = (line_residual(est, space, noisy), epi[0], epi[1])
    if optimum:
        out["optimum"] = (optimal_lines(est, noisy),)
    return out


def table(trials: int, noises, seed: int = 0, optimum: bool = False) -> dict[float, dict]:
    """Per noise level, the mean over ``trials`` of each method's figures, and
    ``"failed"``: the trials in which the estimation raised a StereoError."""
    cams, segs = scene()
    rng = np.random.default_rng(seed)
    result = {}
    for sigma in noises:
        rows: dict[str, list] = {}
        failed = 0
        for _ in range(trials):
            try:
                trial = run_trial(rng, sigma, cams, segs, optimum)
            except StereoError:
                failed += 1
                continue
            for k, v in trial.items():
                rows.setdefault(k, []).append(v)
        result[sigma] = {k: np.mean(v, axis=0) for k, v in rows.items()}
        result[sigma]["failed"] = failed
    return result


#: Expected RMS residual of an optimal fit, in units of sigma: 90 end-point
#: distances, 15 lines * 4 + 3 * 11 - 15 = 78 parameters (see optimal_lines).
OPTIMAL_RESIDUAL = np.sqrt((90 - 78) / 90)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=100, help="trials per noise level (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--optimum", action="store_true", help="also run the optimal fit of 001 section 11.2 (slow: seconds a trial)"
    )
    args = parser.parse_args(argv)
    res = table(args.trials, list(PAPER_TABLE1), args.seed, args.optimum)
    print(f"001 Table 1: 15 lines, {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} images, mean of {args.trials} trials a noise level")
    print("residual: RMS px from the noisy end points; epi 1, 2: epipolar errors (degrees) in images 2 and 3")
    print(f"floor: expected residual of an optimal fit, {OPTIMAL_RESIDUAL:.3f} sigma")
    print(
        f"{'':5} | {'paper (001 Table 1)':^26} | {'linear (steps 1-8)':^26} | {'+ LM (section 11.1)':^26} | "
        f"{'floor':>8}" + (f" {'11.2':>8}" if args.optimum else "") + " | failed"
    )
    print(f"{'noise':>5} |" + f" {'residual':>8} {'epi 1':>8} {'epi 2':>8} |" * 3
          + f" {'residual':>8}" * (1 + args.optimum) + " |")
    for sigma, paper in PAPER_TABLE1.items():
        r = res[sigma]
        cells = [paper, r.get("linear", [np.nan] * 3), r.get("lm", [np.nan] * 3)]
        line = f"{sigma:5.2f} |" + "".join(" " + " ".join(f"{v:8.2e}" for v in c) + " |" for c in cells)
        line += f" {OPTIMAL_RESIDUAL * sigma:8.2e}"
        if args.optimum:
            line += f" {r.get('optimum', [np.nan])[0]:8.2e}"
        print(line + f" | {r['failed']:6d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
