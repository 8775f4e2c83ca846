"""The rule a controller step's result follows (`anfc_jax.controllers.base`), checked by abstract
evaluation before a run: each case is a tiny damping controller with one thing changed."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import anfc_jax as anfc
from anfc_jax.controllers import (
    CTM,
    Command,
    Controller,
    ControllerKind,
    pytree_dataclass,
    resolve,
)

DUR = 0.02


@pytree_dataclass
class DampGains:
    """b: joint damping (N m s/rad)."""

    b: float = 5.0


def kind(name: str, tau=None, result=None, new_state=None) -> ControllerKind:  # noqa: ANN001
    """A joint damper, tau = -b qd; `tau`, `result`, `new_state` replace one part of its
    result (functions of the correct one)."""

    def init(model, gains):  # noqa: ANN001, ANN202
        return {"z": jnp.zeros_like(jnp.asarray(model.l2))}

    def step(state, meas, ref, gains, ctx):  # noqa: ANN001, ANN202
        t = tuple(-gains.b * qd for qd in meas.qd)
        t = t if tau is None else tau(t)
        new = {"z": state["z"] + ctx.dt}
        new = new if new_state is None else new_state(new)
        out = (Command(tau=t), new)
        return out if result is None else result(out)

    return ControllerKind(name=name, gains_cls=DampGains, presets={"default": DampGains},
                          controller=Controller(init=init, step=step))  # fmt: skip


SC = anfc.paper_scenario("nominal")


@pytest.mark.parametrize(
    "case, message",
    [
        (dict(tau=lambda t: tuple(jnp.asarray(x, jnp.int32) for x in t)),
         r"controller 'rule_case': Command\.tau\[0\] has dtype int32: allowed a floating"),
        (dict(tau=lambda t: tuple(x > 0 for x in t)),
         r"controller 'rule_case': Command\.tau\[0\] has dtype bool: allowed a floating"),
        (dict(tau=lambda t: jnp.stack(t)),
         r"controller 'rule_case': Command\.tau must be a tuple of 3 arrays \(one per joint\), "
         r"got an array of shape \(3,\)"),
        (dict(tau=lambda t: (jnp.stack(t),) * 3),
         r"controller 'rule_case': Command\.tau\[0\] has shape \(3,\): allowed \(\)"),
        (dict(result=lambda out: (out[0].tau, out[1])),
         r"controller 'rule_case': step must return \(Command, state\), got tuple starting "
         r"with tuple"),
        (dict(new_state=lambda s: {**s, "extra": s["z"]}),
         r"controller 'rule_case': step changed its state's structure \(leaf \['extra'\]\)"),
        (dict(new_state=lambda s: {"z": s["z"].astype(jnp.float16)}),
         r"controller 'rule_case': step changed state leaf \['z'\] from float32\[\] to "
         r"float16\[\]"),
        (dict(new_state=lambda s: {"z": jnp.stack([s["z"]] * 2)}),
         r"controller 'rule_case': step changed state leaf \['z'\] from float32\[\] to "
         r"float32\[2\]"),
    ],
)  # fmt: skip
def test_a_result_outside_the_rule_is_refused_naming_the_controller_and_the_leaf(case, message):
    with pytest.raises(ValueError, match=message):
        anfc.simulate(SC, kind("rule_case", **case), duration=DUR)


def test_a_batch_checks_the_same_rule_member_by_member():
    batch = anfc.stack_scenarios([SC, anfc.paper_scenario("mass")])
    bad = kind("rule_batch", new_state=lambda s: {"z": s["z"].astype(jnp.float16)})
    with pytest.raises(ValueError, match=r"'rule_batch': step changed state leaf \['z'\]"):
        anfc.simulate_batch(batch, bad, duration=DUR)


def test_float16_torques_are_cast_to_the_simulation_dtype():
    """float16 torques run, recorded as float32: the float32 run's torques to float16 rounding."""
    to_half = kind("rule_half", tau=lambda t: tuple(x.astype(jnp.float16) for x in t))
    half = anfc.simulate(SC, to_half, duration=DUR)
    full = anfc.simulate(SC, kind("rule_full"), duration=DUR)
    assert half.tau.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(full.tau))) > 0.1  # the damper really acts
    np.testing.assert_allclose(half.tau, full.tau, rtol=2e-3, atol=1e-3)  # float16: 1e-3 rel.


def test_every_exported_controller_value_resolves_to_its_kind():
    for name in ("ANFC", "CTM", "CTM_I", "PID_FORCE", "IMPEDANCE", "SLOTINE_LI"):
        value = getattr(anfc.controllers, name)
        assert resolve(value) is value and resolve(value.controller) is value, name
    assert resolve(anfc.ANFC) is resolve("anfc") and resolve(anfc.CTM) is CTM
    stray = Controller(init=CTM.controller.init, step=CTM.controller.step)
    with pytest.raises(ValueError, match="a Controller that no registered kind holds: allowed"):
        resolve(stray)


def test_the_loop_specification_is_a_frozen_value_that_takes_names_at_the_boundary():
    from anfc_jax.loop import NO_CHECKPOINT, Checkpoint, LoopSpec
    from anfc_jax.plant import RK4, SemiImplicitEuler

    spec = LoopSpec("anfc", 300, integrator="rk4", checkpoint=Checkpoint(segment_steps=64))
    assert spec.controller is anfc.ANFC and spec.integrator == RK4()
    assert spec == LoopSpec(anfc.ANFC, 300, integrator=RK4(), checkpoint=Checkpoint("segment", 64))
    assert hash(spec) == hash(LoopSpec(anfc.ANFC, 300, integrator=RK4(),
                                       checkpoint=Checkpoint(segment_steps=64)))  # fmt: skip
    assert LoopSpec("ctm", 10).integrator == SemiImplicitEuler()
    assert LoopSpec("ctm", 10).checkpoint is NO_CHECKPOINT and not LoopSpec("ctm", 10).observers
    assert spec != LoopSpec("anfc", 300, integrator="rk4")  # another checkpoint: another program
    with pytest.raises(ValueError, match="integrator 'euler' is unknown: allowed "
                                         "semi_implicit_euler, rk4"):  # fmt: skip
        LoopSpec("anfc", 10, integrator="euler")
    with pytest.raises(ValueError, match="remat 'all' is unknown: allowed none, step, segment"):
        Checkpoint(remat="all")
    with pytest.raises(ValueError, match="segment_steps = 0 is out of range: allowed >= 1"):
        Checkpoint(segment_steps=0)
    with pytest.raises(ValueError, match="n_steps = 0 is out of range: allowed >= 1"):
        LoopSpec("anfc", 0)
    with pytest.raises(ValueError, match="controller 'no_such' is unknown"):
        LoopSpec("no_such", 10)
