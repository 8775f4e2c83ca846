"""Controllers: each a `Controller(init, step)` pair of pure functions."""

from anfc_jax.controllers.anfc import ANFC, AnfcState, Gains, Memberships, StiffnessEstimator
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference
from anfc_jax.controllers.ctm import CTM, CtmGains

CONTROLLERS = {"anfc": ANFC, "ctm": CTM}

__all__ = [
    "ANFC",
    "CONTROLLERS",
    "CTM",
    "AnfcState",
    "Command",
    "Controller",
    "CtmGains",
    "Gains",
    "Measurement",
    "Memberships",
    "Reference",
    "StiffnessEstimator",
]
