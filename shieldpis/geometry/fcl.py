"""python-fcl oriented boxes: an independent second kernel for the box checks.

Boxes are 3-D ``fcl.Box(length, width, BOX_HEIGHT)`` rotated about z by the heading. The height is large
compared with the footprint: with a thin box FCL's signed distance saturates at the height (EPA picks the z
direction), so a tall box keeps 2-D answers 2-D. Every query uses fresh request/result objects (a reused
``CollisionResult`` keeps a stale ``is_collision``).
"""

from __future__ import annotations

import math

import fcl
import numpy as np

BOX_HEIGHT = 100.0  # [m] z-extent of the boxes; far taller than any footprint


def _object(box) -> fcl.CollisionObject:
    x, y, h, length, width = (float(v) for v in box)
    q = np.array([math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)])  # fcl quaternions are (w, x, y, z)
    return fcl.CollisionObject(fcl.Box(length, width, BOX_HEIGHT), fcl.Transform(q, np.array([x, y, 0.0])))


def collide(a, b) -> bool:
    """Do boxes ``a`` and ``b`` (x, y, heading, length, width) collide, according to FCL?"""
    return fcl.collide(_object(a), _object(b), fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def distance(a, b) -> float:
    """FCL distance between two boxes; negative (a penetration depth) when they overlap."""
    request = fcl.DistanceRequest(enable_signed_distance=True)
    return float(fcl.distance(_object(a), _object(b), request, fcl.DistanceResult()))


def trajectories_collide(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Per-sample FCL collision of two box trajectories ``(T, 5)``: ``(T,)`` bool."""
    return np.array([collide(a, b) for a, b in zip(boxes_a, boxes_b)], dtype=bool)
