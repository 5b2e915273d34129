"""Elementary rotations and Euler-angle products shared by the mocap readers and the skeleton.

Convention used throughout :mod:`sgprob.mocap`: an *order* is a string of axis letters listed
**outermost first**, so ``euler_matrix("zxy", (a, b, c)) = Rz(a) · Rx(b) · Ry(c)`` (column
vectors; the right-most factor is applied to a vector first). This is scipy's *intrinsic*
convention (``Rotation.from_euler("ZXY", ...)``).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

AXES = "xyz"


def axis_index(letter: str) -> int:
    """``'x'|'y'|'z'`` (any case) -> 0, 1, 2."""
    return AXES.index(letter.lower())


def euler_matrix(order: str, angles) -> np.ndarray:
    """Product of elementary rotations, outermost first: ``R_{order[0]}(angles[0]) · ...``.

    ``angles`` is ``(..., len(order))`` radians; returns ``(..., 3, 3)``. An empty order
    gives the identity.
    """
    angles = np.asarray(angles, dtype=float)
    if not order:
        return np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    flat = np.array(angles.reshape(-1, len(order)))  # scipy rejects read-only buffers
    R = Rotation.from_euler(order.upper(), flat).as_matrix()
    return R.reshape(angles.shape[:-1] + (3, 3))


def euler_angles(order: str, R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_matrix` for a full three-axis order: ``(..., 3, 3) -> (..., 3)``.

    Angles are those returned by scipy (first and last in (-π, π], middle one in
    [-π/2, π/2] for Tait-Bryan orders); at gimbal lock scipy picks one valid solution.
    """
    R = np.asarray(R, dtype=float)
    flat = np.array(R.reshape(-1, 3, 3))
    with warnings.catch_warnings():
        # At gimbal lock scipy warns and still returns a valid decomposition.
        warnings.simplefilter("ignore", UserWarning)
        ang = Rotation.from_matrix(flat).as_euler(order.upper())
    return ang.reshape(R.shape[:-2] + (3,))
