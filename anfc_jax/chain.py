"""The sensor-to-torque chain: what the controller measures and what the plant receives.

`sense` is the ideal chain (exact or Gaussian-noisy angles and force, the command applied as it
is). `make_chain` builds the realistic one from a scenario's `SensorModel` and `ActuatorModel`:
per physics step the force low-pass and the delay lines (`sensors.physics_read`); every
`control_period_steps` steps (`lax.cond`, else the held command and controller state) the
encoders, bias, noise, the rate estimator and the controller at dt_c = period * dt; then the
drive and motor (`actuators.actuate`) at every step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from anfc_jax import actuators as _act
from anfc_jax import sensors as _sens
from anfc_jax.arm import kinematics, tip_position, tip_velocity
from anfc_jax.controllers.base import (
    Command,
    Controller,
    Measurement,
    Reference,
    StepContext,
    TipKinematics,
)
from anfc_jax.noise import sensor_noise
from anfc_jax.plant import Contact, PlantState
from anfc_jax.scenario import Scenario

Array = jax.Array
Vec3 = tuple[Array, Array, Array]


class Sensed(NamedTuple):
    """A measurement and the controller's kinematics of it (the plant's when it is exact)."""

    meas: Measurement
    pre: TipKinematics


class Reading(NamedTuple):
    """What the record shows of a measurement: the measured tip x (m) and force f_e (N)."""

    x: Vec3
    f_e: Array


class Held(NamedTuple):
    """Between control periods: the last command and, when recording, its reading."""

    cmd: Command
    reading: Reading | None


class ChainState(NamedTuple):
    """The chain's carry: sensor filters and delay lines, the rate estimator, the actuators,
    and the held command (None at one physics step per control period)."""

    sens: Any
    est: Any
    act: Any
    held: Held | None


class ChainOut(NamedTuple):
    """One step of the chain: the command, the new controller state, the torque the plant
    receives, the reading for the record (None when not recording) and the new carry."""

    cmd: Command
    cstate: Any
    tau: Vec3
    reading: Reading | None
    state: ChainState


def _noisy(sc: Scenario, key: Array, i: Array, q: Vec3, f_e: Array) -> tuple[Vec3, Array]:
    """Gaussian noise of standard deviation noise * angle_noise_scale (rad) on the angles and
    noise * force (N) on the force, `sensor_noise(key, i)`."""
    n = sensor_noise(key, i, jnp.asarray(f_e).dtype)
    q_m = tuple(q[j] + sc.noise * sc.angle_noise_scale * n[j] for j in range(3))
    return q_m, f_e + sc.noise * sc.force * n[3]


def sense(sc: Scenario, plant: PlantState, con: Contact, key: Array, i: Array,
          noisy: bool) -> Sensed:  # fmt: skip
    """What ideal sensors report at step i: joint angles and normal force, with the scenario's
    Gaussian noise if `noisy`; joint rates exact. Without noise the controller's kinematics are
    the plant's `con`."""
    if not noisy:
        return Sensed(Measurement(q=plant.q, qd=plant.qd, f_e=con.f_e),
                      TipKinematics(con.kin, con.x, con.v))  # fmt: skip
    q_meas, f_meas = _noisy(sc, key, i, plant.q, con.f_e)
    kin_m = kinematics(sc.arm, *q_meas)
    pre = TipKinematics(kin_m, tip_position(kin_m), tip_velocity(sc.arm, kin_m, *plant.qd))
    return Sensed(Measurement(q=q_meas, qd=plant.qd, f_e=f_meas), pre)


ChainStep = Callable[[ChainState, Any, PlantState, Contact, Reference, Array], ChainOut]


def make_chain(sc: Scenario, ctrl: Controller, gains: Any, dt: Array, key: Array, noisy: bool,
               record: bool, bshape: tuple, dtype: Any, cmd0: Command
               ) -> tuple[ChainStep, ChainState]:  # fmt: skip
    """`(chain_step, state0)` of the scenario's sensors and actuators (module docstring):
    `chain_step(state, cstate, plant, con, ref, i) -> ChainOut`; the filters and delay lines of
    `state0` are filled with the first reading at step 0, and the held command with `cmd0`
    (zeros of the controller's `Command`)."""
    sm, am = sc.sensors, sc.actuators
    period = am.control_period_steps
    dt_c = dt * period
    prepared = ctrl.prepare(gains, dt_c)
    z = jnp.zeros(bshape, dtype)
    z3 = (z, z, z)
    exact_pre = (sm.rate_estimator == "true" and not sm.delay_steps
                 and "encoders" not in sm.active and not noisy)  # fmt: skip
    held0 = None
    if period > 1:
        held0 = Held(cmd0, Reading(z3, z) if record else None)
    state0 = ChainState(sens=_sens.init_state(sm, z3, z3, z), est=_sens.rate_init(sm, z3),
                        act=_act.init_state(am, z3), held=held0)  # fmt: skip

    def first(i, fresh, state):  # step 0 fills a state with its first value
        return jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), fresh, state)

    def chain_step(st: ChainState, cstate: Any, plant: PlantState, con: Contact,
                   ref: Reference, i: Array) -> ChainOut:  # fmt: skip
        sens = first(i, _sens.init_state(sm, plant.q, plant.qd, con.f_e), st.sens)
        (q_r, qd_r, f_r), sens = _sens.physics_read(sm, sens, plant.q, plant.qd, con.f_e, dt)

        def control(cstate, est):
            q_m, f_m = _sens.digitize(sm, q_r, f_r)
            if noisy:  # the Gaussian noise of `sense`, added last
                q_m, f_m = _noisy(sc, key, i, q_m, f_m)
            est = first(i, _sens.rate_init(sm, q_m), est)
            qd_m, est = _sens.rate_step(sm, est, q_m, qd_r, dt_c)
            if exact_pre:
                pre = TipKinematics(con.kin, con.x, con.v)
            else:
                kin_m = kinematics(sc.arm, *q_m)
                pre = TipKinematics(kin_m, tip_position(kin_m),
                                    tip_velocity(sc.arm, kin_m, *qd_m))  # fmt: skip
            meas = Measurement(q=q_m, qd=qd_m, f_e=f_m)
            cmd, cstate = ctrl.step(cstate, meas, ref, gains,
                                    StepContext(dt_c, sc.arm, pre, prepared))  # fmt: skip
            return cmd, cstate, est, (Reading(pre.x, f_m) if record else None)

        if st.held is None:
            cmd, cstate_new, est, reading = control(cstate, st.est)
        else:

            def hold(cstate, est):
                return st.held.cmd, cstate, est, st.held.reading

            cmd, cstate_new, est, reading = jax.lax.cond(i % period == 0, control, hold, cstate,
                                                         st.est)  # fmt: skip
        act = first(i, _act.init_state(am, _act.saturate(am, cmd.tau)), st.act)
        tau, act = _act.actuate(am, act, cmd.tau, dt)
        held = None if st.held is None else Held(cmd, reading)
        return ChainOut(cmd, cstate_new, tau, reading, ChainState(sens, est, act, held))

    return chain_step, state0
