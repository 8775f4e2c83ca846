"""anfc-jax: differentiable, batched simulation of an adaptive neuro-fuzzy hybrid
position/force controller for a 3-DoF arm on a surface of unknown stiffness and friction.

The flat public API; see README.md and docs/ARCHITECTURE.md. Importing it turns on XLA:CPU
multi-output fusion for the process unless `ANFC_XLA_FUSION=0` (see `anfc_jax.xla_flags`);
a malformed environment switch is an error here (`anfc_jax.switches`).
"""

from anfc_jax import xla_flags

xla_flags.configure_at_import()

# ruff: noqa: E402 (the flag goes into XLA_FLAGS before anything can start a JAX backend)

from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import (
    ArmParams,
    bias_forces,
    cartesian_bias,
    cartesian_mass_matrix,
    coriolis_matrix,
    forward_kinematics,
    gravity,
    inverse_kinematics,
    jacobian,
    joint_friction,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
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
    Memberships,
    PidForceGains,
    SlotineLiGains,
    StiffnessEstimator,
    register,
    resolve,
)
from anfc_jax.loop import rollout
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.paths import ForceProfile, PathSpec
from anfc_jax.scenario import PAPER_CASES, Scenario, paper_scenario, stack_scenarios
from anfc_jax.sensors import SensorModel
from anfc_jax.sim import Trajectory, simulate, simulate_batch
from anfc_jax.surface import SurfaceParams, normal_force, stiffness_estimate, stribeck_friction

__version__ = "0.1.0"

__all__ = [
    "ANFC",
    "CTM",
    "METRIC_NAMES",
    "PAPER_CASES",
    "WORLD_CASES",
    "ActuatorModel",
    "ArmParams",
    "Command",
    "Controller",
    "ControllerKind",
    "CtmGains",
    "CtmIGains",
    "ForceProfile",
    "AnfcGains",
    "ImpedanceGains",
    "Memberships",
    "PathSpec",
    "PidForceGains",
    "Scenario",
    "SensorModel",
    "SlotineLiGains",
    "StiffnessEstimator",
    "SurfaceParams",
    "Trajectory",
    "bias_forces",
    "cartesian_bias",
    "cartesian_mass_matrix",
    "coriolis_matrix",
    "forward_kinematics",
    "gravity",
    "inverse_kinematics",
    "jacobian",
    "joint_friction",
    "kinetic_energy",
    "mass_matrix",
    "named_scenario",
    "normal_force",
    "paper_scenario",
    "potential_energy",
    "register",
    "resolve",
    "rollout",
    "simulate",
    "simulate_batch",
    "stack_scenarios",
    "stiffness_estimate",
    "stribeck_friction",
]
