"""The closed loop as one `lax.scan` of named stages: contact, sense, control, actuate,
integrate, check, observe.

`rollout(sc, gains, key, dt, transient, spec)` is the pure loop (jit, vmap and grad it);
`simulate` and `simulate_batch` (`anfc_jax.sim`) are its checked, cached entry points. `spec`
is a `LoopSpec`, a frozen (hashable, static) value: the controller, the number of steps, the
integrator (`plant.SemiImplicitEuler`, `plant.RK4`), what reverse mode stores (`Checkpoint`),
noise, tiling, and the observers beside the in-scan metrics (`anfc_jax.metrics`): the
differentiable loss terms tuning uses (`LossTerms`, `LOSS_TERMS`) and the recorded series
(`Recorder`, `Trajectory`). Names are accepted where a spec is built (`integrator="rk4"`,
`controller="anfc"`), as configs and the command line give them.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from anfc_jax.arm import ArmParams
from anfc_jax.batching import tiled
from anfc_jax.chain import ChainState, Reading, make_chain, sense
from anfc_jax.controllers.base import (
    Command,
    Controller,
    Reference,
    StepContext,
    check_step,
    conform_torques,
)
from anfc_jax.controllers.registry import ControllerKind, resolve
from anfc_jax.frame import check_surface_frame, desired_point, framed, position_error_sq
from anfc_jax.metrics import MetricsAccumulator, finalize_metrics, init_metrics, update_metrics
from anfc_jax.paths import reference
from anfc_jax.plant import (
    RUNAWAY,
    Contact,
    Integrator,
    PlantState,
    SemiImplicitEuler,
    as_integrator,
    cartesian_energy,
    contact,
    initial_state,
    runaway_check,
)
from anfc_jax.scenario import Scenario, batch_size
from anfc_jax.surface import SurfaceParams

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

REMATS = ("none", "step", "segment", "nested")
# The differentiable loss terms of `rollout(..., loss_terms=True)`: mean squared position error
# (m^2), force error (N^2), joint torque (N^2 m^2) and contact gap (N^2) over the window.
LOSS_TERMS = (
    "mean_square_position_error",
    "mean_square_force_error",
    "mean_square_torque",
    "mean_square_contact_gap",
)
# Beside them, the smooth runaway measure a diverging plant's surrogate loss pulls on
# (``loss.divergence = "barrier"``, `anfc_jax.tune.loss`): the mean over all steps of
# rho = max((rate / limit)^2, (penetration / limit)^2, (|tau| / limit)^2) against `RUNAWAY`,
# rho < 1 while the plant lives, and 1 for every step from its divergence on.
RUNAWAY_MEASURE = "runaway_measure"


class Carry(NamedTuple):
    """The scan's carry: the plant, the controller's state, the metrics, the observers' carries
    (one per observer of the `LoopSpec`) and the sensor/actuator chain (None with ideal
    ones)."""

    plant: PlantState
    cstate: Any
    acc: MetricsAccumulator
    observed: tuple
    chain: ChainState | None


def loss_step(loss: tuple, counted: Array, pos_sq: Array, force_err: Array, tau: Vec3,
              height: Array, stiffness: Array) -> tuple:  # fmt: skip
    """Add one step to the `LOSS_TERMS` sums; `where`, not a product, so that a diverged step's
    non-finite values never reach them. The gap k_e max(0, height) is a smooth stand-in for
    contact loss (the normal force is exactly 0 off the surface)."""
    tau_sq = tau[0] ** 2 + tau[1] ** 2 + tau[2] ** 2
    gap = stiffness * jnp.maximum(height, 0.0)
    terms = (pos_sq, force_err * force_err, tau_sq, gap * gap)
    return tuple(e + jnp.where(counted, v, 0.0) for e, v in zip(loss, terms, strict=True))


def runaway_step(total: Array, alive: Array, qd: Vec3, height: Array, tau_max: Array) -> Array:
    """Add one step's rho (see `RUNAWAY_MEASURE`) to `total`: the step's value while `alive`,
    else 1. The inputs are zeroed first where not alive, so that a runaway state's huge or
    non-finite values reach neither the sum nor its gradient."""
    rate = functools.reduce(jnp.maximum, [jnp.abs(a) for a in qd])
    pen = jnp.maximum(-height, 0.0)
    terms = [
        (jnp.where(alive, v, 0.0) / RUNAWAY[name]) ** 2
        for v, name in ((rate, "joint_rate"), (pen, "penetration"), (tau_max, "torque"))
    ]
    return total + jnp.where(alive, functools.reduce(jnp.maximum, terms), 1.0)


def record_step(kind: ControllerKind, cmd: Command, con: Contact, reading: Reading,
                ref: Reference, arm_t: ArmParams, surf_t: SurfaceParams, alive: Array,
                bshape: tuple) -> dict[str, Array]:  # fmt: skip
    """One step of the recorded series (see `Trajectory`) and the controller's own diagnostics
    (`Command.record`), by name; NaN from a divergence on. A diagnostic "s" (a sliding vector
    in hybrid coordinates: tangents, then into the surface) also gets its energy
    V_s = 1/2 s^T M_x s on the true arm (J)."""

    def live(a):
        return jnp.where(alive.reshape(bshape + (1,) * (jnp.ndim(a) - len(bshape))), a, jnp.nan)

    def stack(xs):
        return jnp.stack(xs, axis=-1)

    out = {
        "x": live(stack(con.x)),
        "x_des": stack(desired_point(surf_t, ref)),
        "f_des": jnp.broadcast_to(ref.f_d, jnp.shape(con.f_e)),
        "f_e": live(con.f_e),
        "tau": live(stack(cmd.tau)),
        "x_meas": live(stack(reading.x)),
        "f_meas": live(reading.f_e),
        "f_s": live(stack(con.f_s)),
        "stiffness": surf_t.stiffness,
    }
    own = dict(cmd.record)
    clash = sorted(set(own) & (set(out) | {"V_s", "V_s_dot", "t"}))
    if clash:
        raise ValueError(f"controller {kind.name!r} records {clash}: generic series names")
    out.update({k: live(jnp.asarray(v)) for k, v in own.items()})
    if "s" in own:
        s = tuple(jnp.asarray(own["s"])[..., i] for i in range(3))
        s_cart = (s[0], s[1], -s[2])
        if con.local is not None:  # s along the true tangents and normal
            lc = con.local
            s_cart = tuple(s[0] * lc.t1[i] + s[1] * lc.t2[i] - s[2] * lc.normal[i]
                           for i in range(3))  # fmt: skip
        out["V_s"] = live(cartesian_energy(arm_t, con.kin, s_cart))
    return out


def first_command(kind: ControllerKind, ctrl: Controller, sc: Scenario, gains: Any, dt: Array,
                  cstate: Any, constants: Any, bshape: tuple, dtype: Any
                  ) -> Command:  # fmt: skip
    """The controller's step evaluated abstractly (`jax.eval_shape`) at the initial state,
    its result held to the rule of `controllers.base` (`check_step`: a ValueError naming the
    controller and the leaf), and zeros of its `Command` (torques in `dtype`): what the
    control-period hold starts from."""

    def probe(cstate, sc, gains, dt, constants):
        t = jnp.zeros((), dtype)
        arm_t, surf_t = sc.plant_at(t)
        plant = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, bshape) if bshape else a,
                                       initial_state(sc))  # fmt: skip
        con = contact(arm_t, surf_t, plant.q, plant.qd)
        meas, tip = sense(sc, plant, con, None, jnp.zeros((), jnp.int32), False)
        return ctrl.step(cstate, meas, reference(sc, t), gains,
                         StepContext(dt, sc.arm, tip, constants))  # fmt: skip

    out = jax.eval_shape(probe, cstate, sc, gains, dt, constants)
    check_step(kind.name, out, cstate, bshape)
    zeros = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), out[0])
    return conform_torques(zeros, dtype)


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """What reverse mode stores (the values are the same whatever it is).

    remat: "none" (every step's residuals: memory linear in the steps), "step"
      (`jax.checkpoint` on each step: only the carry per step, still linear), "segment"
      (`jax.checkpoint` on segments of `segment_steps` steps: the carry at segment boundaries
      plus one segment's residuals, O(T / S + S)) or "nested" (both: the carry at segment
      boundaries, and while a segment is differentiated only its steps' carries, each step
      recomputed in turn).
    segment_steps: steps per segment (>= 1).
    truncate: cut the plant, controller and chain state from the gradient at the start of
      every segment (truncated backpropagation through time).
    """

    remat: str = "segment"
    segment_steps: int = 100
    truncate: bool = False

    def __post_init__(self) -> None:
        if self.remat not in REMATS:
            raise ValueError(f"remat {self.remat!r} is unknown: allowed {', '.join(REMATS)}")
        if int(self.segment_steps) < 1:
            raise ValueError(
                f"segment_steps = {self.segment_steps} is out of range: allowed >= 1"
            )

    def scan(self, step: Any, carry0: Carry, n_steps: int) -> tuple[Carry, Any]:
        """`lax.scan` of `step` over n_steps, flat or in (checkpointed, truncated) segments."""
        remat, truncate = self.remat, self.truncate
        if remat in ("step", "nested"):
            step = jax.checkpoint(step)
        seg = int(self.segment_steps)
        if not ((remat in ("segment", "nested") or truncate) and n_steps > seg):
            return jax.lax.scan(step, carry0, jnp.arange(n_steps))

        def segment(carry, start, length):
            if truncate:  # truncated backpropagation: the plant, controller and chain state cut
                cut = jax.lax.stop_gradient
                carry = carry._replace(plant=cut(carry.plant), cstate=cut(carry.cstate),
                                       chain=cut(carry.chain))  # fmt: skip
            return jax.lax.scan(step, carry, start + jnp.arange(length))

        # an outer scan over (checkpointed) segments of an inner scan, then the remainder
        n_seg, tail = divmod(n_steps, seg)
        outer = functools.partial(segment, length=seg)
        if remat in ("segment", "nested"):
            outer = jax.checkpoint(outer)
        carry, records = jax.lax.scan(outer, carry0, jnp.arange(n_seg) * seg)
        if records is not None:  # (n_seg, seg, ...) -> (n_seg * seg, ...)
            records = jax.tree_util.tree_map(lambda r: r.reshape((-1,) + r.shape[2:]), records)
        if tail:
            carry, rest = segment(carry, n_seg * seg, tail)
            if records is not None:
                records = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), records,
                                                 rest)  # fmt: skip
        return carry, records


NO_CHECKPOINT = Checkpoint(remat="none")


class StepView(NamedTuple):
    """What an observer sees of one step: time t (s), the applied command `cmd` (its tau the
    torque the plant received), the contact at the step's start `con`, the sensors' `reading`,
    the reference, the plant and surface at t, the new plant state, the metrics after the step
    (`acc.alive`), the peak of the checked torque, the squared position error (m^2) and the
    force error (N); and the rollout's constants: the metrics window's start (s), the
    controller and the batch shape."""

    t: Array
    cmd: Command
    con: Contact
    reading: Reading
    ref: Reference
    arm_t: ArmParams
    surf_t: SurfaceParams
    plant: PlantState
    acc: MetricsAccumulator
    tau_checked: Array
    pos_sq: Array
    force_err: Array
    transient: Array
    kind: ControllerKind
    bshape: tuple


@dataclasses.dataclass(frozen=True)
class LossTerms:
    """The observer of the differentiable loss terms `LOSS_TERMS` and `RUNAWAY_MEASURE`
    (means over the metrics window; the error metrics themselves then carry no gradient: their
    sqrt has an infinite derivative at zero error)."""

    carries_gradient = True

    def init(self, dtype: Any) -> tuple:
        return (jnp.zeros((), dtype),) * (len(LOSS_TERMS) + 1)

    def observe(self, loss: tuple, v: StepView) -> tuple[tuple, None]:
        counted = v.acc.alive & (v.t >= v.transient)  # the metrics' window
        new = loss_step(loss[:-1], counted, v.pos_sq, v.force_err, v.cmd.tau, v.con.height(),
                        v.surf_t.stiffness)  # fmt: skip
        runaway = runaway_step(loss[-1], v.acc.alive, v.plant.qd, v.con.height(), v.tau_checked)
        return new + (runaway,), None

    def finish(self, loss: tuple, metrics: dict[str, Array], acc: MetricsAccumulator,
               n_steps: int) -> dict[str, Array]:  # fmt: skip
        n_window = jnp.maximum(acc.n_window, 1.0)
        for name, total in zip(LOSS_TERMS, loss[:-1], strict=True):
            metrics[name] = total / n_window
        metrics[RUNAWAY_MEASURE] = loss[-1] / n_steps
        return metrics


@dataclasses.dataclass(frozen=True)
class Recorder:
    """The observer of the recorded series (`record_step`): the rollout's records."""

    carries_gradient = False

    def init(self, dtype: Any) -> tuple:
        return ()

    def observe(self, state: tuple, v: StepView) -> tuple[tuple, dict[str, Array]]:
        return state, record_step(v.kind, v.cmd, v.con, v.reading, v.ref, v.arm_t, v.surf_t,
                                  v.acc.alive, v.bshape)  # fmt: skip

    def finish(self, state: tuple, metrics: dict[str, Array], acc: MetricsAccumulator,
               n_steps: int) -> dict[str, Array]:  # fmt: skip
        return metrics


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """The static part of a rollout, as one frozen (hashable) value.

    Attributes:
      controller: a `ControllerKind` (a name or what `controllers.resolve` accepts is
        resolved when the spec is built).
      n_steps: steps of dt (>= 1).
      integrator: a `plant.Integrator` (`SemiImplicitEuler()`, `RK4()`) or its name.
      noisy: whether the scenario's Gaussian sensor noise is drawn.
      record: record the series (`Recorder`): `rollout` then returns them.
      loss_terms: add the differentiable loss terms (`LossTerms`) to the metrics.
      checkpoint: what reverse mode stores (`Checkpoint`; default `NO_CHECKPOINT`).
      tile: a stacked batch of more members runs as tiles of that many (`batching.tiled`).
    """

    controller: ControllerKind
    n_steps: int
    integrator: Integrator = SemiImplicitEuler()
    noisy: bool = False
    record: bool = False
    loss_terms: bool = False
    checkpoint: Checkpoint = NO_CHECKPOINT
    tile: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller", resolve(self.controller))
        object.__setattr__(self, "integrator", as_integrator(self.integrator))
        if not isinstance(self.checkpoint, Checkpoint):
            raise ValueError(f"checkpoint = {self.checkpoint!r}: allowed a Checkpoint")
        if int(self.n_steps) < 1:
            raise ValueError(f"n_steps = {self.n_steps} is out of range: allowed >= 1")

    @property
    def observers(self) -> tuple:
        """The observers beside the metrics, in carry order."""
        return ((LossTerms(),) if self.loss_terms else ()) + ((Recorder(),) if self.record else ())


def rollout(sc: Scenario, gains: Any, key: Array, dt: Array, transient: Array, spec: LoopSpec
            ) -> tuple[dict[str, Array], dict[str, Array] | None]:  # fmt: skip
    """The closed loop of `spec` (a `LoopSpec`) over its n_steps (pure; jit/vmap/grad it).
    Returns (metrics, records); records is None unless `spec.record`.

    Each step (module docstring): the plant at t and its `plant.contact`; `chain.sense` and the
    controller's step (or the scenario's sensor/actuator chain, `chain.make_chain`, which
    also actuates); the integrator; `plant.runaway_check` (the state is frozen from a
    divergence on); the in-scan metrics and the observers (`LossTerms`, `Recorder`). Before
    the scan the controller's step is evaluated abstractly and held to the rule of
    `controllers.base` (`first_command`).

    A stacked scenario (leading batch axis B on every field) runs natively batched for a
    controller whose step is elementwise (`ControllerKind.elementwise`): every per-scenario
    scalar is then a (B,) array, every per-scenario vector (3, B) (the batch moved last), so
    the same elementwise code runs without `vmap` (which would re-trace the whole step through
    its batching rules); any other controller runs through `vmap`. `key` is then shared (shape
    (2,)) or one per scenario ((B, 2)). Outputs have the batch axis first either way. With
    `spec.tile`, a stacked batch of more members runs as a sequence of tiles of that many
    members (`lax.map`), each through the whole horizon, so that one tile's per-step
    intermediates stay in a CPU core's cache (`batching.default_tile`); the results are the
    same.
    """
    kind, n_steps = spec.controller, int(spec.n_steps)
    if spec.tile is not None and batch_size(sc) is not None and batch_size(sc) > spec.tile:
        return tiled(functools.partial(rollout, spec=dataclasses.replace(spec, tile=None)),
                     int(spec.tile), sc, gains, key, dt, transient)  # fmt: skip
    check_surface_frame(kind, sc.surface)
    bshape = () if batch_size(sc) is None else (batch_size(sc),)
    if bshape and not kind.elementwise:  # one member at a time, vmapped
        key_axis = 0 if jnp.ndim(key) == 2 else None
        fn = functools.partial(rollout, spec=spec)
        return jax.vmap(fn, in_axes=(0, None, key_axis, None, None))(sc, gains, key, dt, transient)
    ctrl = kind.controller
    if bshape:
        sc = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1) if a.ndim > 1 else a, sc)
    dtype = jnp.asarray(sc.radius).dtype
    if sc.surface.kind != "flat":  # the controller works in its nominal surface frame
        ctrl = framed(ctrl, sc.nominal_surface())

    def batched(tree: Any) -> Any:  # per-scenario scalars -> (B,); unbatched: as they are
        if not bshape:
            return tree
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, bshape), tree)

    observers = spec.observers
    cstate0 = batched(ctrl.init(sc.arm, gains))
    prepared = ctrl.prepare(gains, dt)  # gain-derived constants, once, outside the loop
    cmd0 = first_command(kind, ctrl, sc, gains, dt, cstate0, prepared, bshape, dtype)
    ctrl = ctrl._replace(step=_conformed(ctrl.step, dtype))  # torques in the float dtype
    chain_step, chain0 = None, None
    if not (sc.sensors.ideal and sc.actuators.ideal):  # real sensors and actuators
        chain_step, chain0 = make_chain(sc, ctrl, gains, dt, key, spec.noisy, spec.record,
                                        bshape, dtype, cmd0)  # fmt: skip
    carry0 = Carry(batched(initial_state(sc)), cstate0, batched(init_metrics(dtype)),
                   tuple(batched(o.init(dtype)) for o in observers), chain0)  # fmt: skip
    gradient_in_observers = any(o.carries_gradient for o in observers)

    def keep_if(keep, new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), new, old)

    def control(carry, con, ref, i):  # sense, control and (with a chain) actuate
        if chain_step is not None:  # the torque the plant receives, `tau`, may differ
            return chain_step(carry.chain, carry.cstate, carry.plant, con, ref, i)
        meas, tip = sense(sc, carry.plant, con, key, i, spec.noisy)
        cmd, cstate = ctrl.step(carry.cstate, meas, ref, gains,
                                StepContext(dt, sc.arm, tip, prepared))  # fmt: skip
        return cmd, cstate, cmd.tau, Reading(tip.x, meas.f_e), None

    def check(cmd, tau, plant, cstate, con):  # runaway on the command, the peak on the applied
        ok, tau_max = runaway_check(cmd.tau, plant.qd, con.height())
        tau_applied = tau_max
        if chain_step is not None:
            tau_applied = functools.reduce(jnp.maximum, [jnp.abs(a) for a in tau])
        if not kind.elementwise:  # a vmapped controller's state may go non-finite on its own
            leaves = jax.tree_util.tree_leaves((plant, cstate))
            ok = ok & functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a)) for a in leaves])
        return ok, tau_applied, tau_max

    def measure(acc, t, surf_t, con, ref, ok, tau_max):  # the metrics; the errors observed
        pos_sq, force_err = position_error_sq(surf_t, con, ref), con.f_e - ref.f_d
        pos_sq_m, force_err_m = pos_sq, force_err
        if gradient_in_observers:  # the loss terms carry the gradient, the metrics none
            pos_sq_m, force_err_m = jax.lax.stop_gradient((pos_sq, force_err))
        acc = update_metrics(acc, t, transient, jnp.sqrt(pos_sq_m), force_err_m, con.f_e > 0,
                             tau_max, ok)  # fmt: skip
        return acc, pos_sq, force_err

    def observe(observed, view):  # each observer's new carry; the records, if any
        new, records = [], None
        for o, c in zip(observers, observed, strict=True):
            c, out = o.observe(c, view)
            new.append(c)
            records = out if out is not None else records
        return tuple(new), records

    def step(carry: Carry, i: Array) -> tuple[Carry, dict[str, Array] | None]:
        t = i.astype(dtype) * dt
        arm_t, surf_t = sc.plant_at(t)  # the plant and surface as changed by t
        con = contact(arm_t, surf_t, carry.plant.q, carry.plant.qd)
        ref = reference(sc, t)  # the circle's `circle_reference` by default (anfc_jax.paths)
        cmd, cstate, tau, reading, chain = control(carry, con, ref, i)
        plant = spec.integrator.step(arm_t, surf_t, carry.plant, tau, dt, con)
        ok, tau_max, tau_checked = check(cmd, tau, plant, cstate, con)
        keep = ok & carry.acc.alive  # freeze the state from the divergence on
        new = keep_if(keep, (plant, cstate, chain), (carry.plant, carry.cstate, carry.chain))
        acc, pos_sq, force_err = measure(carry.acc, t, surf_t, con, ref, ok, tau_max)
        view = StepView(t, cmd._replace(tau=tau), con, reading, ref, arm_t, surf_t, plant, acc,
                        tau_checked, pos_sq, force_err, transient, kind, bshape)  # fmt: skip
        observed, records = observe(carry.observed, view)
        return Carry(new[0], new[1], acc, observed, new[2]), records

    carry, records = spec.checkpoint.scan(step, carry0, n_steps)
    if bshape and records is not None:  # (T, B, ...) -> (B, T, ...)
        records = jax.tree_util.tree_map(lambda r: jnp.moveaxis(r, 0, 1), records)
    metrics = finalize_metrics(carry.acc)
    for o, c in zip(observers, carry.observed, strict=True):
        metrics = o.finish(c, metrics, carry.acc, n_steps)
    return metrics, records


def _conformed(step: Any, dtype: Any) -> Any:
    def conformed(*args: Any) -> tuple[Command, Any]:
        cmd, state = step(*args)
        return conform_torques(cmd, dtype), state

    return conformed


def rollout_sharded(sc: Scenario, gains: Any, key: Array, dt: Array, transient: Array,
                    spec: LoopSpec
                    ) -> tuple[dict[str, Array], dict[str, Array] | None]:  # fmt: skip
    """`rollout` of a stacked batch spread over every local device: each device runs its
    contiguous slice of the members (`shard_map`; no communication). The batch size must be a
    multiple of the device count (`batching.shard_batch` pads it). One device: `rollout`."""
    devices = jax.local_devices()
    if len(devices) < 2:
        return rollout(sc, gains, key, dt, transient, spec)
    mesh = Mesh(np.array(devices), ("batch",))
    rows, rep = PartitionSpec("batch"), PartitionSpec()

    def local(sc, gains, key, dt, transient):
        return rollout(sc, gains, key, dt, transient, spec)

    key_spec = rows if jnp.ndim(key) == 2 else rep
    fn = jax.shard_map(local, mesh=mesh, in_specs=(rows, rep, key_spec, rep, rep),
                       out_specs=rows, check_vma=False)  # fmt: skip
    return fn(sc, gains, key, dt, transient)
