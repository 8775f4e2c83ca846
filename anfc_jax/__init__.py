"""anfc-jax: differentiable, batched simulation of an adaptive neuro-fuzzy hybrid
position/force controller for a 3-DoF arm on a surface of unknown stiffness and friction.

The public API (`import anfc_jax as anfc`), by group:
- running: `simulate`, `simulate_batch`, `rollout`, `LoopSpec`, `Checkpoint`, `Trajectory`,
  `METRIC_NAMES`;
- scenarios: `Scenario`, `paper_scenario`, `named_scenario`, `stack_scenarios`, `PAPER_CASES`,
  `WORLD_CASES`, `ArmParams`, `SurfaceParams`, `SensorModel`, `ActuatorModel`, `PathSpec`,
  `ForceProfile`;
- controllers: `ANFC`, `CTM`, `AnfcGains`, `CtmGains`, `CtmIGains`, `ImpedanceGains`,
  `PidForceGains`, `SlotineLiGains`, `Memberships`, `StiffnessEstimator`, `ControllerKind`,
  `register`, `resolve`, `get`, `available`;
- writing a controller: `Controller`, `Command`, `Measurement`, `Reference`, `SurfaceFrame`,
  `StepContext`, `TipKinematics`, `pytree_dataclass`.

The arm's and the surface's physics live in their modules, `anfc_jax.arm` (kinematics,
dynamics: `anfc_jax.arm.jacobian`, `anfc_jax.arm.gravity`, ...) and `anfc_jax.surface` (contact,
friction); see docs/ARCHITECTURE.md. Importing the package turns on XLA:CPU multi-output
fusion for the process unless `ANFC_XLA_FUSION=0` (see `anfc_jax.xla_flags`); a malformed
environment switch is an error here (`anfc_jax.switches`).
"""

from anfc_jax import xla_flags

xla_flags.configure_at_import()

# ruff: noqa: E402 (the flag goes into XLA_FLAGS before anything can start a JAX backend)

from anfc_jax import arm as arm  # the physics, by module: `anfc.arm.jacobian`, ...
from anfc_jax import surface as surface
from anfc_jax._pytree import pytree_dataclass
from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import ArmParams
from anfc_jax.catalogue import WORLD_CASES, named_scenario
from anfc_jax.controllers import (
    ANFC,
    CTM,
    AnfcGains,
    Command,
    Controller,
    ControllerKind,
    CtmGains,
    CtmIGains,
    ImpedanceGains,
    Measurement,
    Memberships,
    PidForceGains,
    Reference,
    SlotineLiGains,
    StepContext,
    StiffnessEstimator,
    SurfaceFrame,
    TipKinematics,
    available,
    get,
    register,
    resolve,
)
from anfc_jax.loop import Checkpoint, LoopSpec, rollout
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.paths import ForceProfile, PathSpec
from anfc_jax.scenario import PAPER_CASES, Scenario, paper_scenario, stack_scenarios
from anfc_jax.sensors import SensorModel
from anfc_jax.sim import Trajectory, simulate, simulate_batch
from anfc_jax.surface import SurfaceParams

__version__ = "0.1.0"

__all__ = [
    # running
    "simulate", "simulate_batch", "rollout", "LoopSpec", "Checkpoint", "Trajectory",
    "METRIC_NAMES",
    # scenarios
    "Scenario", "paper_scenario", "named_scenario", "stack_scenarios", "PAPER_CASES",
    "WORLD_CASES", "ArmParams", "SurfaceParams", "SensorModel", "ActuatorModel", "PathSpec",
    "ForceProfile",
    # controllers
    "ANFC", "CTM", "AnfcGains", "CtmGains", "CtmIGains", "ImpedanceGains", "PidForceGains",
    "SlotineLiGains", "Memberships", "StiffnessEstimator", "ControllerKind", "register",
    "resolve", "get", "available",
    # writing a controller
    "Controller", "Command", "Measurement", "Reference", "SurfaceFrame", "StepContext",
    "TipKinematics", "pytree_dataclass",
]  # fmt: skip
