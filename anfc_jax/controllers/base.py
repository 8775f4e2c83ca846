"""The controller interface: a NamedTuple of pure functions, like an optax GradientTransformation.

A controller is `Controller(init, step, prepare)`:

- ``init(model, gains) -> state``: the initial state; `model` is the nominal arm (`ArmParams`)
  the controller may know.
- ``prepare(gains, dt) -> constants``: gain-derived constants, computed once per run outside
  the time loop (default `no_constants`: None).
- ``step(state, meas, ref, gains, ctx) -> (Command, state)``: one control period. `ctx` is the
  `StepContext` the loop computes once per step: the period dt, the nominal arm, the tip
  kinematics of the measured angles and rates (`TipKinematics`) and `prepare`'s constants.

A step returns torques and, by name, whatever it wants recorded (`Command.record`: the ANFC's
sliding vector "s", stiffness estimate "k_hat", ...). The loop holds every result to one rule,
checked once by abstract evaluation before a run (`check_step`):

- the result is a pair `(Command, state)`; anything else (a plain tuple of torques, a bare
  array) is refused;
- `Command.tau` is a tuple of three arrays of the member's shape (a scalar; (B,) for a
  natively batched step); floating torques of another precision (float16, float64) are cast to
  the simulation's float dtype, integer or boolean torques are refused;
- the new state has the pytree structure, and each leaf the shape and dtype, of the state the
  step was given;

a refusal is a ValueError naming the controller and the leaf (`jax.tree_util.keystr`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.arm import ArmParams, kinematics, tip_position, tip_velocity

Array = jax.Array
Vec3 = tuple[Array, Array, Array]


class Measurement(NamedTuple):
    """What the sensors report at one step (possibly noisy).

    q: joint angles (rad); qd: joint rates (rad/s); f_e: normal force on the surface (N).
    """

    q: Vec3
    qd: Vec3
    f_e: Array


class SurfaceFrame(NamedTuple):
    """The controller's (nominal) surface frame at the measured tip, on a non-flat surface.

    normal, t1, t2: the nominal surface's unit outward normal and tangents at the measured tip
    ((t1, t2, normal) is (x1, x2, x3) on the flat surface); depth: the measured tip's nominal
    penetration along the normal (m); x_d, xd_d, xdd_d: the desired point, the path point
    (`Reference.x_d`) projected vertically onto the nominal surface, with its velocity and
    acceleration (m, m/s, m/s^2), 3 components each.
    """

    normal: Vec3
    t1: Vec3
    t2: Vec3
    depth: Array
    x_d: Vec3
    xd_d: Vec3
    xdd_d: Vec3


class Reference(NamedTuple):
    """The desired motion and force at one step.

    x_d, xd_d, xdd_d: desired tip position (m), velocity (m/s), acceleration (m/s^2) in the
    x1-x2 plane; f_d: desired normal force (N); frame: the nominal `SurfaceFrame` on a non-flat
    surface, None on the flat one (today's horizontal frame: x3 up, penetration -x3). Only
    controllers whose `ControllerKind.supports_surface_frame` is True are given a frame.
    """

    x_d: tuple[Array, Array]
    xd_d: tuple[Array, Array]
    xdd_d: tuple[Array, Array]
    f_d: Array
    frame: SurfaceFrame | None = None


class TipKinematics(NamedTuple):
    """The kinematics of the measured joint angles (`arm.Kinematics`), and the tip position x
    (m) and velocity xdot (m/s) computed from them on the nominal arm (the plant's own when the
    measurement is exact)."""

    kin: Any
    x: Vec3
    xdot: Vec3


class StepContext(NamedTuple):
    """What the loop hands `Controller.step` beside the measurement, the reference and the
    gains: dt the control period (s), model the nominal arm (`ArmParams`), tip the
    `TipKinematics` of the measurement, constants what `Controller.prepare` returned."""

    dt: Array
    model: ArmParams
    tip: TipKinematics
    constants: Any


class Command(NamedTuple):
    """A step's output: joint torques tau (N m, three arrays) and `record`, the controller's own
    diagnostics by name (arrays of the member's shape, or with trailing axes), which the
    recorder puts in the extras of `anfc_jax.sim.Trajectory` (a diagnostic named "s", a sliding
    vector in the hybrid coordinates, also gets its energy "V_s" and rate "V_s_dot" there:
    `anfc_jax.loop`).
    Unrecorded diagnostics cost nothing: the compiler drops what no output uses."""

    tau: Vec3
    record: Mapping[str, Array] = {}  # noqa: RUF012 (never mutated: a NamedTuple default)


def no_constants(gains: Any, dt: Array) -> None:
    """The default `Controller.prepare`: nothing to precompute."""
    return None


class Controller(NamedTuple):
    """A controller: `init(model, gains) -> state`, `step(state, meas, ref, gains, ctx) ->
    (Command, state)` and `prepare(gains, dt) -> constants` (module docstring).

    For a stacked batch the loop runs `step` once on the whole batch when the kind says it is
    elementwise (`ControllerKind.elementwise`: every scalar leaf a (B,) array, no reductions
    over it), else once per member through `vmap`.
    """

    init: Callable[[ArmParams, Any], Any]
    step: Callable[[Any, Measurement, Reference, Any, StepContext], tuple[Command, Any]]
    prepare: Callable[[Any, Array], Any] = no_constants


def tip_kinematics(model: ArmParams, meas: Measurement) -> TipKinematics:
    """The `TipKinematics` of a measurement on the nominal `model`."""
    kin = kinematics(model, *meas.q)
    return TipKinematics(kin, tip_position(kin), tip_velocity(model, kin, *meas.qd))


def step_once(ctrl: Controller, state: Any, meas: Measurement, ref: Reference, gains: Any,
              dt: Any, model: ArmParams) -> tuple[Command, Any]:  # fmt: skip
    """`ctrl.step` outside the loop: prepares the constants and the `StepContext` of `meas`."""
    ctx = StepContext(dt, model, tip_kinematics(model, meas), ctrl.prepare(gains, dt))
    return ctrl.step(state, meas, ref, gains, ctx)


def check_step(name: str, out: Any, state: Any, member_shape: tuple) -> None:
    """The rule of the module docstring for one step's (abstract) result `out` given `state`;
    ValueError naming controller `name` and the leaf. Casting is `conform_torques`'."""
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], Command)):
        got = type(out[0]).__name__ if isinstance(out, tuple) and out else type(out).__name__
        raise ValueError(
            f"controller {name!r}: step must return (Command, state), got {type(out).__name__}"
            f" starting with {got}: wrap the torques as Command(tau=(tau1, tau2, tau3))"
        )
    cmd, new = out
    tau = cmd.tau
    if not (isinstance(tau, tuple | list) and len(tau) == 3):
        got = (f"an array of shape {tuple(tau.shape)}" if hasattr(tau, "shape")
               else type(tau).__name__)  # fmt: skip
        raise ValueError(
            f"controller {name!r}: Command.tau must be a tuple of 3 arrays (one per joint), "
            f"got {got}"
        )
    for i, t in enumerate(tau):
        dtype = np.dtype(getattr(t, "dtype", np.asarray(t).dtype))
        if not np.issubdtype(dtype, np.floating):
            raise ValueError(
                f"controller {name!r}: Command.tau[{i}] has dtype {dtype}: allowed a floating "
                "dtype (cast to the simulation's float dtype)"
            )
        if tuple(np.shape(t)) != tuple(member_shape):
            raise ValueError(
                f"controller {name!r}: Command.tau[{i}] has shape {tuple(np.shape(t))}: "
                f"allowed {tuple(member_shape)} (one torque per member)"
            )
    old_leaves, old_tree = jax.tree_util.tree_flatten_with_path(state)
    new_leaves, new_tree = jax.tree_util.tree_flatten_with_path(new)
    if old_tree != new_tree:
        old_paths = [jax.tree_util.keystr(p) for p, _ in old_leaves]
        new_paths = [jax.tree_util.keystr(p) for p, _ in new_leaves]
        diff = [p for p in new_paths if p not in old_paths] + [
            p for p in old_paths if p not in new_paths
        ]
        where = f" (leaf {diff[0] or 'state'})" if diff else ""
        raise ValueError(
            f"controller {name!r}: step changed its state's structure{where}: allowed the "
            f"structure init gave, {old_tree}, got {new_tree}"
        )
    for (path, a), (_, b) in zip(old_leaves, new_leaves, strict=True):
        sa, sb = jnp.shape(a), jnp.shape(b)
        da, db = jnp.result_type(a), jnp.result_type(b)
        if sa != sb or da != db:
            raise ValueError(
                f"controller {name!r}: step changed state leaf "
                f"{jax.tree_util.keystr(path) or 'state'} from {da}{list(sa)} to {db}{list(sb)}: "
                "allowed the shape and dtype init gave"
            )


def conform_torques(cmd: Command, dtype: Any) -> Command:
    """`cmd` with its torques cast to the simulation's float dtype (a no-op when they are)."""
    return cmd._replace(tau=tuple(jnp.asarray(t, dtype) for t in cmd.tau))
