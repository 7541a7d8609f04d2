"""Closed-form truth shared by the geometry tests."""

from __future__ import annotations

import numpy as np

from stereo.geometry.normalize import skew


def true_fundamental(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """``Q = [e2]_x P2 P1^+`` with ``e2 = P2 C1`` (``C1`` the centre of
    ``P1``), unit Frobenius norm.

    Computed with the world origin moved to the first camera's centre, so that
    UTM-sized coordinates lose no digits (``Q`` does not depend on the frame).
    """
    G = np.eye(4)
    G[:3, 3] = -np.linalg.solve(P1[:, :3], P1[:, 3])
    P1, P2 = P1 @ G, P2 @ G
    C1 = np.linalg.svd(P1)[2][-1]
    Q = skew(P2 @ C1) @ P2 @ np.linalg.pinv(P1)
    return Q / np.linalg.norm(Q)
