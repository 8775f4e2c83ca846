"""Controllers: each a `Controller(init, step)` pair of pure functions, registered by kind."""

from anfc_jax.controllers import anfc as _anfc
from anfc_jax.controllers import ctm as _ctm
from anfc_jax.controllers import ctm_i as _ctm_i
from anfc_jax.controllers import impedance as _impedance
from anfc_jax.controllers import pid_force as _pid_force
from anfc_jax.controllers import registry
from anfc_jax.controllers import slotine_li as _slotine_li
from anfc_jax.controllers.anfc import ANFC, AnfcState, Gains, Memberships, StiffnessEstimator
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference
from anfc_jax.controllers.ctm import CTM, CtmGains
from anfc_jax.controllers.ctm_i import CTM_I, CtmIGains
from anfc_jax.controllers.impedance import IMPEDANCE, ImpedanceGains
from anfc_jax.controllers.pid_force import PID_FORCE, PidForceGains
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.controllers.slotine_li import SLOTINE_LI, SlotineLiGains

for _module in (_anfc, _ctm, _pid_force, _ctm_i, _impedance, _slotine_li):
    registry.register(_module.KIND)
registry.load_packaged_presets()  # anfc_jax/presets/KIND.PRESET.json (e.g. the tuned gains)

CONTROLLERS = {name: registry.get(name).controller for name in registry.names()}

__all__ = [
    "ANFC",
    "CONTROLLERS",
    "CTM",
    "CTM_I",
    "AnfcState",
    "Command",
    "Controller",
    "ControllerKind",
    "CtmGains",
    "CtmIGains",
    "Gains",
    "IMPEDANCE",
    "ImpedanceGains",
    "Measurement",
    "Memberships",
    "PID_FORCE",
    "PidForceGains",
    "Reference",
    "SLOTINE_LI",
    "SlotineLiGains",
    "StiffnessEstimator",
]
