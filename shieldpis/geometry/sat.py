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


def _axes_and_corners(boxes: np.ndarray):
    """Unit edge normals ``(..., 2, 2)`` (along and across the heading) and corners ``(..., 4, 2)``."""
    x, y, h, length, width = (boxes[..., i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    axes = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # (..., 2, 2)
    hl, hw = length / 2, width / 2
    sign_l = np.array([-1.0, -1.0, 1.0, 1.0])
    sign_w = np.array([-1.0, 1.0, 1.0, -1.0])
    cx = x[..., None] + sign_l * (hl * c)[..., None] - sign_w * (hw * s)[..., None]
    cy = y[..., None] + sign_l * (hl * s)[..., None] + sign_w * (hw * c)[..., None]
    return axes, np.stack([cx, cy], -1)


def separation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SAT separation of boxes ``a (..., 5)`` and ``b (..., 5)`` (broadcast): > 0 disjoint, a lower bound
    on their distance [m]; < 0 overlapping."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    axes_a, corners_a = _axes_and_corners(a)
    axes_b, corners_b = _axes_and_corners(b)
    axes = np.concatenate([axes_a, axes_b], axis=-2)  # (..., 4, 2)
    proj_a = np.einsum("...kd,...cd->...kc", axes, corners_a)  # (..., 4 axes, 4 corners)
    proj_b = np.einsum("...kd,...cd->...kc", axes, corners_b)
    gap = np.maximum(proj_b.min(-1) - proj_a.max(-1), proj_a.min(-1) - proj_b.max(-1))  # (..., 4)
    return gap.max(-1)


def overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Do boxes ``a`` and ``b`` (``(..., 5)``, broadcast) overlap (interiors intersect)?"""
    return separation(a, b) < 0


def boxes_from_states(states: np.ndarray, length, width) -> np.ndarray:
    """Boxes ``(..., 5)`` from trajectory states ``(..., 4)`` [x, y, heading, speed] and sizes."""
    length = np.broadcast_to(np.asarray(length, dtype=float), states.shape[:-1])
    width = np.broadcast_to(np.asarray(width, dtype=float), states.shape[:-1])
    return np.stack([states[..., 0], states[..., 1], states[..., 2], length, width], axis=-1)
