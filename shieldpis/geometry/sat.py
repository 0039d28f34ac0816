"""Separating-axis test for oriented rectangles, vectorised over any leading shape.

A box is ``(x, y, heading, length, width)`` in the last axis: centre, orientation and size, as highway-env's
``RoadObject.polygon``. For two boxes A and B and a unit axis n, with projections [a-, a+] and [b-, b+], the
gap along n is ``max(b- - a+, a- - b+)``. For rectangles the candidate axes are the two edge normals of each
box (4 axes), and

    separation(A, B) = max over the 4 axes of gap(n)

is (SAT) positive exactly when the boxes are disjoint, and then a **lower bound on their Euclidean
distance**: the projection on a unit axis is 1-Lipschitz, so no two points of A and B are closer than their
projections. When the boxes overlap it is minus the smallest penetration along those axes.

``overlap(A, B)`` is ``separation < 0``; boxes that only touch (separation exactly 0) do not overlap, and a
shield that asks for ``separation > safety_distance >= 0`` certifies neither. Floating-point error in the
corners is of order 1e-13 m at road coordinates (|x| < 1e3 m): :data:`TOUCH_TOL` bounds it, and the
independent FCL kernel is compared with SAT outside that band.
"""

from __future__ import annotations

import numpy as np

TOUCH_TOL = 1e-9  # [m] band around separation 0 within which two kernels may disagree on touching boxes


def separation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SAT separation of boxes ``a (..., 5)`` and ``b (..., 5)`` (broadcast): > 0 disjoint, a lower bound
    on their distance [m]; < 0 overlapping.

    On a unit axis n, a box with centre c, unit axes u, v and half sizes l, w projects to c.n +- r(n) with
    r(n) = l |u.n| + w |v.n|, so the gap along n is |(c_b - c_a).n| - r_a(n) - r_b(n); the candidate axes
    are u_a, v_a, u_b, v_b."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ca, sa, cb, sb = np.cos(a[..., 2]), np.sin(a[..., 2]), np.cos(b[..., 2]), np.sin(b[..., 2])
    la, wa, lb, wb = a[..., 3] / 2, a[..., 4] / 2, b[..., 3] / 2, b[..., 4] / 2
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    cos_d = np.abs(ca * cb + sa * sb)  # |u_a . u_b| = |v_a . v_b|
    sin_d = np.abs(sa * cb - ca * sb)  # |u_a . v_b| = |v_a . u_b|
    gaps = (
        np.abs(dx * ca + dy * sa) - la - (lb * cos_d + wb * sin_d),  # along u_a
        np.abs(-dx * sa + dy * ca) - wa - (lb * sin_d + wb * cos_d),  # along v_a
        np.abs(dx * cb + dy * sb) - lb - (la * cos_d + wa * sin_d),  # along u_b
        np.abs(-dx * sb + dy * cb) - wb - (la * sin_d + wa * cos_d),  # along v_b
    )
    return np.maximum(np.maximum(gaps[0], gaps[1]), np.maximum(gaps[2], gaps[3]))


def overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Do boxes ``a`` and ``b`` (``(..., 5)``, broadcast) overlap (interiors intersect)?"""
    return separation(a, b) < 0


def boxes_from_states(states: np.ndarray, length, width) -> np.ndarray:
    """Boxes ``(..., 5)`` from trajectory states ``(..., 4)`` [x, y, heading, speed] and sizes."""
    length = np.broadcast_to(np.asarray(length, dtype=float), states.shape[:-1])
    width = np.broadcast_to(np.asarray(width, dtype=float), states.shape[:-1])
    return np.stack([states[..., 0], states[..., 1], states[..., 2], length, width], axis=-1)
