"""Controllers: each a `Controller(init, step)` pair of pure functions, registered by kind."""

from anfc_jax.controllers import anfc as _anfc
from anfc_jax.controllers import ctm as _ctm
from anfc_jax.controllers import registry
from anfc_jax.controllers.anfc import ANFC, AnfcState, Gains, Memberships, StiffnessEstimator
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference
from anfc_jax.controllers.ctm import CTM, CtmGains
from anfc_jax.controllers.registry import ControllerKind

for _module in (_anfc, _ctm):
    registry.register(_module.KIND)
registry.load_packaged_presets()  # anfc_jax/presets/KIND.PRESET.json (e.g. the tuned gains)

CONTROLLERS = {name: registry.get(name).controller for name in registry.names()}

__all__ = [
    "ANFC",
    "CONTROLLERS",
    "CTM",
    "AnfcState",
    "Command",
    "Controller",
    "ControllerKind",
    "CtmGains",
    "Gains",
    "Measurement",
    "Memberships",
    "Reference",
    "StiffnessEstimator",
]
