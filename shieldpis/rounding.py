"""highway-env's dot products and scalar powers, rounded as highway-env rounds them.

highway-env takes its projections with ``np.dot`` of 1-d arrays: ``StraightLane.local_coordinates``, the
norms, edge normals, corner projections, velocity projection and centre test of the collision check
(``utils.are_polygons_intersecting``, ``np.linalg.norm``), the velocity difference of ``IDMVehicle.desired_gap``
and the feature products of ``LinearVehicle``. numpy hands those to its BLAS's ``ddot``, and the BLAS's kernel
for the CPU decides the rounding: OpenBLAS's on a CPU with fused multiply-add accumulates as

    ((0 + a_0 b_0) + a_1 b_1) + a_2 b_2   with every "+ a_k b_k" one fused multiply-add (k >= 1),

which differs from the plain expression in the last bit for about a third of arguments. Those bits decide
ties: two boxes stacked on one spot have opposite edge normals at equal distances, and which of them the
collision's translation takes (a 1.5 m difference a frame later) is settled by the last bit of the corner
projections. So the numpy models take these products as :func:`dot`, numpy's own: a ``(1, n) @ (n, 1)``
matrix product, which numpy computes with the same ``dot`` function as ``np.dot`` of 1-d arrays. The
compiled kernel cannot call it; it computes either rounding and is told at load which one numpy's is
(``_ckernel`` checks it, ``shieldpis doctor`` reports it). :func:`pow_scalar` is the other such rounding:
highway-env squares Python floats with the C library's ``pow``.
"""

from __future__ import annotations

import math

import numpy as np


def dot(a, b) -> np.ndarray:
    """``np.dot`` of the vectors with components ``a = (a_0, .., a_n-1)`` and ``b``, elementwise over the
    broadcast shape of all components: ``(...)`` from ``n`` arrays ``(...)`` each."""
    n = len(a)
    shape = np.broadcast(*a, *b).shape
    left, right = np.empty(shape + (1, n)), np.empty(shape + (n, 1))  # contiguous rows and columns
    for k in range(n):
        left[..., 0, k] = a[k]
        right[..., k, 0] = b[k]
    with np.errstate(all="ignore"):  # np.dot of 1-d arrays raises no floating-point warnings either
        return np.matmul(left, right)[..., 0, 0]


def _scalar_pow(x: float, y: float) -> float:
    try:
        return math.pow(x, y)
    except (OverflowError, ValueError):  # where the C library's pow gives inf or NaN, so does numpy's scalar power
        with np.errstate(all="ignore"):
            return float(np.float64(x) ** y)


_POW = np.frompyfunc(_scalar_pow, 2, 1)


def pow_scalar(x, y) -> np.ndarray:
    """``x ** y`` elementwise as a Python float or a numpy float64 scalar computes it: the C library's ``pow``,
    which is not always correctly rounded (``v ** 2`` differs from ``v * v`` in the last bit for about 0.1 % of
    speeds here), where numpy's array power squares. highway-env raises scalars so in ``LinearVehicle``'s
    steering feature (``not_zero(speed) ** 2``) and in ``RoadObject.diagonal`` (``LENGTH**2 + WIDTH**2``)."""
    return np.asarray(_POW(x, y), dtype=np.float64)

