"""Synthetic cameras: general oblique 3x4 projective cameras and the rig of
two or three of them that ``stereo synth`` renders.

Owns the construction of one camera (:func:`look_camera`: ``K R (I | -C)``
with unequal focal scales, skew and an offset principal point, its image
centre looking at a target), the local measures of a camera over a
horizontal plane (:func:`plane_jacobian`, :func:`ground_sample_distance`,
:func:`footprint`), and :func:`design_rig`, which places the views so that
the off-nadir angle, the base-to-height ratio, the ground sample distance at
the image centre and the overlap are those asked for.

Rig geometry. All views fly at the height ``H`` above the reference plane and
look ``theta`` off nadir; the left view looks along the horizontal direction
``g``. The right camera is displaced by the base ``B = (B/H) H`` along a
direction at angle ``phi`` from ``g`` and its target by ``s`` along the same
direction. Keeping the right view's off-nadir angle equal to the left's forces
``cos(phi) = (B - s) / (2 H tan(theta))``; ``s`` (from 0, converging views,
to ``B``, parallel ones) sets the overlap, found by bisection over a plane.
The third view is the mirror image of the right one about ``g``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo.errors import ConfigError
from stereo.geometry.checks import as_matrix
from stereo.geometry.projection import homogeneous_image, project

# Focal length of the left view in pixels, per pixel of image side: a field
# of view of about 28 degrees, enough for visible perspective.
FOCAL_PER_PIXEL = 2.0


def camera_centre(P) -> np.ndarray:
    """The centre ``C = -M^-1 p4`` of a finite camera ``P = (M | p4)``, (3,)."""
    P = as_matrix(P, (3, 4), "P")
    return -np.linalg.solve(P[:, :3], P[:, 3])


def _jacobian_entries(P, X) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(du/dx, du/dy, dv/dx, dv/dy)`` at fixed ``z``, each ``(N,)``."""
    x = homogeneous_image(P, X)
    w = x[:, 2]
    u, v = x[:, 0] / w, x[:, 1] / w
    return ((P[0, 0] - u * P[2, 0]) / w, (P[0, 1] - u * P[2, 1]) / w,
            (P[1, 0] - v * P[2, 0]) / w, (P[1, 1] - v * P[2, 1]) / w)


def plane_jacobian(P, X) -> np.ndarray:
    """``d(u, v) / d(x, y)`` on the horizontal plane through each point, ``(N, 2, 2)``.

    With ``w = p3 . X``: ``du/dx = (p1x - u p3x) / w`` and so on.
    """
    a, b, c, d = _jacobian_entries(P, X)
    return np.stack([np.stack([a, b], axis=-1), np.stack([c, d], axis=-1)], axis=-2)


def ground_sample_distance(P, X) -> np.ndarray:
    """Square root of the ground area of one pixel on the horizontal plane
    through each point ``X`` ``(N, 3)``, metres ``(N,)``."""
    a, b, c, d = _jacobian_entries(P, X)
    return 1.0 / np.sqrt(np.abs(a * d - b * c))


def footprint(P, X) -> np.ndarray:
    """Longest ground extent of one pixel on the horizontal plane through each
    point, metres ``(N,)``: ``1 / sigma_min`` of the Jacobian, computed as
    ``sigma_max / |det|`` with ``sigma_max^2 = (T + sqrt(T^2 - 4 det^2)) / 2``,
    ``T`` the squared Frobenius norm (stable when the pixel is elongated)."""
    a, b, c, d = _jacobian_entries(P, X)
    det = np.abs(a * d - b * c)
    t = a * a + b * b + c * c + d * d
    sigma_max = np.sqrt(0.5 * (t + np.sqrt(np.maximum(t * t - 4 * det * det, 0.0))))
    return sigma_max / det


def base_to_height(P_a, P_b, z_ref: float) -> float:
    """Distance between the camera centres over their mean height above ``z_ref``."""
    a, b = camera_centre(P_a), camera_centre(P_b)
    return float(np.linalg.norm(a - b) / (0.5 * (a[2] + b[2]) - z_ref))


def flying_height(size: int, gsd: float, off_nadir_deg: float, focal_per_pixel: float = FOCAL_PER_PIXEL) -> float:
    """Height ``H`` of the rig's cameras above the reference plane, metres:
    the left view's focal length (``focal_per_pixel`` per pixel of side)
    times the GSD asked at its image centre, reduced for the obliquity
    (the centre ray is ``1 / cos(theta)`` long and the ground it meets is
    tilted to it)."""
    theta = math.radians(off_nadir_deg)
    return focal_per_pixel * size * gsd * math.sqrt(math.cos(theta)) * math.cos(theta)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The least rotation taking unit vector ``a`` to unit vector ``b``
    (Rodrigues: ``I + [v]x + [v]x^2 / (1 + a.b)``, ``v = a x b``)."""
    v = np.cross(a, b)
    c = float(a @ b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def look_camera(centre, target, focal: float, size: tuple[int, int], x_ref, roll: float = 0.0,
                aspect: float = 1.0, skew: float = 0.0, pp_offset=(0.0, 0.0)) -> np.ndarray:
    """``P = K R (I | -C)`` whose image centre pixel sees ``target``.

    Parameters
    ----------
    centre, target : (3,) arrays
        Camera centre and the world point seen at the image centre.
    focal : float
        Geometric mean of the focal scales in pixels (``fx fy = focal^2``).
    size : (width, height)
        Image size in pixels; the centre is ``((W - 1) / 2, (H - 1) / 2)``.
    x_ref : (3,) array
        World direction that the image's +u axis follows before ``roll``.
    roll : float
        Rotation about the optical axis, radians.
    aspect : float
        ``fy / fx``.
    skew : float
        ``K[0, 1]`` as a fraction of ``focal``.
    pp_offset : (2,)
        Principal point minus image centre, pixels.
    """
    centre = np.asarray(centre, dtype=float)
    target = np.asarray(target, dtype=float)
    image_centre = np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])
    fx, fy = focal / math.sqrt(aspect), focal * math.sqrt(aspect)
    K = np.array([[fx, skew * focal, image_centre[0] + pp_offset[0]],
                  [0.0, fy, image_centre[1] + pp_offset[1]],
                  [0.0, 0.0, 1.0]])
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.asarray(x_ref, dtype=float) - (np.asarray(x_ref, dtype=float) @ z) * z
    x /= np.linalg.norm(x)
    R0 = np.vstack([x, np.cross(z, x), z])
    c, s = math.cos(roll), math.sin(roll)
    R1 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R0
    # Turn the optical axis so that the ray of the image centre (not of the
    # principal point) passes through the target.
    ray = np.linalg.solve(K, np.append(image_centre, 1.0))
    R = _rotation_taking(np.array([0.0, 0.0, 1.0]), ray / np.linalg.norm(ray)) @ R1
    return K @ R @ np.hstack([np.eye(3), -centre[:, None]])


@dataclass(frozen=True)
class ViewSpec:
    """What makes one view of the rig differ from the left one."""

    focal: float
    roll: float
    aspect: float
    skew: float
    pp_offset: tuple[float, float]


@dataclass(frozen=True)
class Rig:
    """The cameras of a synthetic pair and how they were placed.

    Attributes
    ----------
    cameras : {view: (3, 4) array}
    targets : {view: (3,) array}
        World point at each image centre.
    height : float
        Flying height above the reference plane, metres.
    base : float
        Left-right base, metres.
    shift : float
        Left-right target separation along the base, metres.
    """

    cameras: dict
    targets: dict
    height: float
    base: float
    shift: float


def _cameras_for_shift(shift: float, *, origin, z_ref, height, theta, base, look, views, size, gsd, x_ref,
                       specs) -> tuple[dict, dict]:
    """Cameras of the rig for one target separation ``shift`` (see the module docstring)."""
    tan = math.tan(theta)
    cos_phi = (base - shift) / (2 * height * tan)
    phi = math.acos(min(1.0, max(-1.0, cos_phi)))
    g = np.array([math.cos(look), math.sin(look), 0.0])
    ground = np.array([origin[0], origin[1], z_ref])
    directions = {"left": None, "right": phi, "third": -phi}
    # Left target placed so that the centre of the left and right targets is the origin.
    b_right = np.array([math.cos(look + phi), math.sin(look + phi), 0.0])
    left_target = ground - 0.5 * shift * b_right
    left_centre = left_target - height * tan * g + np.array([0.0, 0.0, height])
    cameras, targets = {}, {}
    for name in views:
        if directions[name] is None:
            centre, target = left_centre, left_target
        else:
            b = np.array([math.cos(look + directions[name]), math.sin(look + directions[name]), 0.0])
            centre, target = left_centre + base * b, left_target + shift * b
        spec = specs[name]
        focal = spec.focal
        # The focal scale that gives the asked ground sample distance at the
        # image centre (a fixed point: the scale changes the centre ray slightly).
        for _ in range(3):
            P = look_camera(centre, target, focal, size, x_ref, spec.roll, spec.aspect, spec.skew, spec.pp_offset)
            focal *= float(ground_sample_distance(P, target[None])[0]) / gsd[name]
        cameras[name] = look_camera(centre, target, focal, size, x_ref, spec.roll, spec.aspect, spec.skew,
                                    spec.pp_offset)
        targets[name] = target
    return cameras, targets


def planar_overlap(P_a, P_b, size: tuple[int, int], z: float, samples: int = 48) -> float:
    """Fraction of image ``a`` whose ground point on the plane ``z`` lies
    inside image ``b`` (both of ``size``), on a ``samples``^2 lattice."""
    w, h = size
    u, v = np.meshgrid(np.linspace(0, w - 1, samples), np.linspace(0, h - 1, samples))
    # Intersect the pixel rays with the plane: the plane's homography is P's columns x, y and z z + 1.
    Hp = np.column_stack([P_a[:, 0], P_a[:, 1], P_a[:, 2] * z + P_a[:, 3]])
    xy1 = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)]) @ np.linalg.inv(Hp).T
    X = np.column_stack([xy1[:, 0] / xy1[:, 2], xy1[:, 1] / xy1[:, 2], np.full(u.size, z)])
    uv = project(P_b, X)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    return float(inside.mean())


def design_rig(rng: np.random.Generator, *, origin, z_ref: float, size: int, views: int, off_nadir_deg: float,
               roll_diff_deg: float, scale: float, gsd: float, base_height: float, overlap: float,
               focal_per_pixel: float = FOCAL_PER_PIXEL) -> Rig:
    """Cameras for ``stereo synth`` (see the module docstring).

    The left view has ground sample distance ``gsd`` at its image centre, the
    right one ``scale`` times coarser, the third ``sqrt(scale)`` times. The
    left roll is random within +-20 degrees, the right one ``roll_diff_deg``
    more, the third ``roll_diff_deg / 2`` less. Aspect ratios (+-4 %), skews
    (+-1.5 % of the focal length) and principal point offsets (+-4 % of the
    side) are random. ``overlap`` is the fraction of the finer of the left
    and right images (the left one when ``scale >= 1``) that the other covers
    on the plane ``z_ref``. ``focal_per_pixel`` sets the left focal length
    per pixel of side, hence the flying height (longer: flatter perspective,
    as from a satellite). Raises :class:`ConfigError` when the off-nadir angle is
    too small for the base-to-height ratio or the overlap cannot be reached.
    """
    theta = math.radians(off_nadir_deg)
    if not 2 * math.tan(theta) >= base_height:
        raise ConfigError(
            f"base-to-height ratio {base_height} needs an off-nadir angle of at least "
            f"{math.degrees(math.atan(base_height / 2)):.1f} degrees, got {off_nadir_deg}"
        )
    names = ("left", "right", "third")[:views]
    focal0 = focal_per_pixel * size
    gsds = {"left": gsd, "right": gsd * scale, "third": gsd * math.sqrt(scale)}
    height = flying_height(size, gsd, off_nadir_deg, focal_per_pixel)
    base = base_height * height
    look = rng.uniform(0.0, 2 * math.pi)
    x_ref = np.array([math.sin(look), -math.cos(look), 0.0])  # right of the left view's look direction
    roll0 = math.radians(rng.uniform(-20.0, 20.0))
    roll_diff = math.radians(roll_diff_deg)
    rolls = {"left": roll0, "right": roll0 + roll_diff, "third": roll0 - roll_diff / 2}
    specs = {
        name: ViewSpec(
            focal=focal0 * gsd / gsds[name],
            roll=rolls[name],
            aspect=float(rng.uniform(0.96, 1.04)),
            skew=float(rng.uniform(-0.015, 0.015)),
            pp_offset=tuple(float(o) for o in rng.uniform(-0.04, 0.04, 2) * size),
        )
        for name in ("left", "right", "third")
    }
    kwargs = dict(origin=origin, z_ref=z_ref, height=height, theta=theta, base=base, look=look, views=names,
                  size=(size, size), gsd=gsds, x_ref=x_ref, specs=specs)
    lo = max(0.0, base - 2 * height * math.tan(theta))
    hi = base

    # The overlap asked for is that of the finer image (the one of smaller
    # footprint): the coarser one can cover all of it, not the reverse.
    finer, coarser = ("left", "right") if scale >= 1 else ("right", "left")

    def overlap_at(shift: float) -> float:
        cams, _ = _cameras_for_shift(shift, **kwargs)
        return planar_overlap(cams[finer], cams[coarser], (size, size), z_ref)

    if not overlap_at(lo) >= overlap >= overlap_at(hi):
        raise ConfigError(
            f"overlap {overlap:.2f} cannot be reached with these angles (from {overlap_at(hi):.2f} to "
            f"{overlap_at(lo):.2f})"
        )
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if overlap_at(mid) > overlap:
            lo = mid
        else:
            hi = mid
    shift = 0.5 * (lo + hi)
    cameras, targets = _cameras_for_shift(shift, **kwargs)
    return Rig(cameras, targets, height, base, shift)
