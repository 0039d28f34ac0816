"""Shields: the pluggable API (:mod:`.base`); built in: ``none``, ``sem`` (the paper's SEM), ``fcl`` (oriented
boxes with python-fcl, continuous time) and ``qp`` (minimal-deviation QP with OSQP). The built-ins register
themselves the first time the registry is used (``make_shield``, ``registered_shields``), so that
``import shieldpis`` loads neither python-fcl nor OSQP."""

from shieldpis.shields.base import Certificate, Shield, ShieldResult, make_shield, register_shield, registered_shields

__all__ = ["Certificate", "Shield", "ShieldResult", "make_shield", "register_shield", "registered_shields"]
