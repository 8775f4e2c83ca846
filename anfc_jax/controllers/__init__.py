"""Controllers: each a `ControllerKind` value (gains, presets, its `Controller(init, step,
prepare)`), registered by name; `resolve` turns a name, an import string or an entry point into
the kind (see `anfc_jax.controllers.registry`); a plug-in that fails is a `ControllerError`
naming it (`anfc_jax.controllers.errors`). The interface, and the rule a step's result follows,
is `anfc_jax.controllers.base`. A gains class is a `pytree_dataclass` (a frozen dataclass whose
fields are array leaves). `ANFC`, `CTM`, ... are the built-in kinds."""

from anfc_jax._pytree import pytree_dataclass
from anfc_jax.controllers import anfc as _anfc
from anfc_jax.controllers import ctm as _ctm
from anfc_jax.controllers import ctm_i as _ctm_i
from anfc_jax.controllers import impedance as _impedance
from anfc_jax.controllers import pid_force as _pid_force
from anfc_jax.controllers import registry
from anfc_jax.controllers import slotine_li as _slotine_li
from anfc_jax.controllers.anfc import ANFC, AnfcGains, AnfcState, Memberships, StiffnessEstimator
from anfc_jax.controllers.base import (
    Command,
    Controller,
    Measurement,
    Reference,
    StepContext,
    SurfaceFrame,
    TipKinematics,
    step_once,
)
from anfc_jax.controllers.ctm import CTM, CtmGains
from anfc_jax.controllers.ctm_i import CTM_I, CtmIGains
from anfc_jax.controllers.errors import ControllerError
from anfc_jax.controllers.impedance import IMPEDANCE, ImpedanceGains
from anfc_jax.controllers.pid_force import PID_FORCE, PidForceGains
from anfc_jax.controllers.registry import ControllerKind, available, get, names, register, resolve
from anfc_jax.controllers.slotine_li import SLOTINE_LI, SlotineLiGains

for _module in (_anfc, _ctm, _pid_force, _ctm_i, _impedance, _slotine_li):
    registry.register(_module.KIND)
registry.load_packaged_presets()  # anfc_jax/presets/KIND.PRESET.json (e.g. the tuned gains)

__all__ = [
    "ANFC",
    "CTM",
    "CTM_I",
    "AnfcGains",
    "AnfcState",
    "Command",
    "Controller",
    "ControllerError",
    "ControllerKind",
    "CtmGains",
    "CtmIGains",
    "IMPEDANCE",
    "ImpedanceGains",
    "Measurement",
    "Memberships",
    "PID_FORCE",
    "PidForceGains",
    "Reference",
    "SLOTINE_LI",
    "SlotineLiGains",
    "StepContext",
    "StiffnessEstimator",
    "SurfaceFrame",
    "TipKinematics",
    "available",
    "get",
    "names",
    "pytree_dataclass",
    "register",
    "resolve",
    "step_once",
]
