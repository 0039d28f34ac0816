"""Shields: the pluggable API (:mod:`.base`), ``none`` and the paper's SEM (``sem``)."""

from shieldpis.shields import fcl as _fcl  # noqa: F401,E402  registers "fcl" (oriented boxes, python-fcl)
from shieldpis.shields import qp as _qp  # noqa: F401,E402  registers "qp" (minimal-deviation QP, OSQP)
from shieldpis.shields.base import Certificate, Shield, ShieldResult, make_shield, register_shield, registered_shields

__all__ = ["Certificate", "Shield", "ShieldResult", "make_shield", "register_shield", "registered_shields"]
