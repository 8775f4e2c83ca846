"""A controller is a value: defined outside the package, resolved once, cached by identity."""

from __future__ import annotations

import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anfc_jax as anfc
from anfc_jax import export_cache
from anfc_jax.arm import jacobian_transpose_apply, kinematics, tip_position, tip_velocity
from anfc_jax.controllers import (
    Command,
    Controller,
    ControllerKind,
    pytree_dataclass,
    register,
    registry,
    resolve,
)
from anfc_jax.controllers.base import Measurement, Reference
from anfc_jax.loop import LoopSpec

DUR = 0.05


@pytree_dataclass
class PdGains:
    """The test's gains: position stiffness (N/m) and damping (N s/m), force integral (1/s)."""

    kp: float = 200.0
    kd: float = 20.0
    ki: float = 5.0


def pd_force(scale: float = 1.0) -> Controller:
    """PD position + PI-like force through J^T, written only as init/step (not elementwise)."""

    def init(model, gains):  # noqa: ANN001, ANN202
        return {"z": jnp.zeros(()), "l2": model.l2, "l3": model.l3}

    def step(state, meas: Measurement, ref: Reference, gains, ctx):  # noqa: ANN001, ANN202
        geo = anfc.ArmParams(l2=state["l2"], l3=state["l3"])
        kin = kinematics(geo, *meas.q)
        x = tip_position(kin)
        v = tip_velocity(geo, kin, *meas.qd)
        dt = ctx.dt
        f1 = gains.kp * (ref.x_d[0] - x[0]) + gains.kd * (ref.xd_d[0] - v[0])
        f2 = gains.kp * (ref.x_d[1] - x[1]) + gains.kd * (ref.xd_d[1] - v[1])
        e_f = ref.f_d - meas.f_e
        z = state["z"] + dt * e_f
        f3 = -(ref.f_d + 0.5 * e_f + gains.ki * z) * scale
        tau = jacobian_transpose_apply(geo, kin, f1, f2, f3)
        return Command(tau=tau, record={"integral": state["z"]}), {**state, "z": z}

    return Controller(init=init, step=step)


def pd_kind(name: str, scale: float = 1.0) -> ControllerKind:
    return ControllerKind(name=name, gains_cls=PdGains, presets={"default": PdGains},
                          controller=pd_force(scale), knows="none")  # fmt: skip


def test_a_controller_from_outside_runs_through_simulate_and_simulate_batch():
    kind = pd_kind("test_pd_outside")
    sc = anfc.paper_scenario("nominal")
    one = anfc.simulate(sc, kind, duration=DUR)
    assert one.tau.shape == (50, 3) and bool(jnp.all(jnp.isfinite(one.tau)))
    assert set(one.extras) == {"integral"} and one.extras["integral"].shape == (50,)
    batch = anfc.stack_scenarios([sc, anfc.paper_scenario("stiffness")])
    many = anfc.simulate_batch(batch, kind, duration=DUR)
    assert many.tau.shape == (2, 50, 3) and many.extras["integral"].shape == (2, 50)
    np.testing.assert_allclose(many.tau[0], one.tau, rtol=1e-5, atol=1e-5)
    assert not bool(jnp.any(many.metrics["diverged"]))


def test_a_built_in_controller_run_through_vmap_gives_the_same_torques():
    import dataclasses

    ctm = resolve("ctm")
    plain = dataclasses.replace(ctm, name="ctm_plain_test", elementwise=False)
    assert plain is not ctm and plain != ctm and hash(plain) != hash(ctm)
    batch = anfc.stack_scenarios([anfc.paper_scenario("nominal"), anfc.paper_scenario("mass")])
    a = anfc.simulate_batch(batch, ctm, duration=DUR)
    b = anfc.simulate_batch(batch, plain, duration=DUR)
    np.testing.assert_allclose(b.tau, a.tau, rtol=1e-4, atol=1e-4)


def test_a_taken_name_is_refused_and_the_registry_is_one():
    with pytest.raises(ValueError, match="is taken, by"):
        register(pd_kind("anfc"))
    kind = register(pd_kind("test_pd_registered"))
    assert register(kind) is kind  # the same object again is no redefinition
    with pytest.raises(ValueError, match="is taken, by"):
        register(pd_kind("test_pd_registered"))
    assert resolve("test_pd_registered") is kind and "test_pd_registered" in registry.names()
    assert not hasattr(anfc.controllers, "CONTROLLERS")


def test_two_controller_objects_never_share_a_compiled_program(tmp_path, monkeypatch):
    """Same name, same code, different behaviour (a closure constant): different torques, in
    the jit cache and in the export cache alike."""
    sc = anfc.paper_scenario("nominal")
    a, b = pd_kind("test_pd_twin", 1.0), pd_kind("test_pd_twin", 2.0)
    ta = anfc.simulate(sc, a, duration=DUR).tau
    tb = anfc.simulate(sc, b, duration=DUR).tau
    assert float(jnp.max(jnp.abs(ta - tb))) > 1e-3
    assert a.fingerprint() != b.fingerprint()
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(tmp_path)
    try:
        ea = anfc.simulate(sc, a, duration=DUR).tau
        eb = anfc.simulate(sc, b, duration=DUR).tau
    finally:
        export_cache.enable(None)
    np.testing.assert_allclose(ea, ta, rtol=1e-6)
    np.testing.assert_allclose(eb, tb, rtol=1e-6)


_PD = pd_force()


def table_kind(name: str, table: np.ndarray) -> ControllerKind:
    """pd_force with its torques scaled by the middle element of `table` (a closure over a
    large array: its repr elides that element)."""

    def step(state, meas, ref, gains, ctx):  # noqa: ANN001, ANN202
        cmd, new = _PD.step(state, meas, ref, gains, ctx)
        return cmd._replace(tau=jax.tree_util.tree_map(lambda t: t * table[2500], cmd.tau)), new

    return ControllerKind(name=name, gains_cls=PdGains, presets={"default": PdGains},
                          controller=Controller(init=_PD.init, step=step))  # fmt: skip


def test_the_export_cache_never_serves_one_kinds_program_to_another(tmp_path, monkeypatch):
    """Two kinds of one name whose steps close over 5000-element tables that differ in one
    element: the second, in a process with nothing in memory, gets its own program."""
    table = np.ones(5000)
    other = table.copy()
    other[2500] = 2.0
    assert repr(table) == repr(other)
    a, b = table_kind("test_pd_table", table), table_kind("test_pd_table", other)
    sc = anfc.paper_scenario("nominal")
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(tmp_path)
    try:
        ta = anfc.simulate(sc, a, duration=DUR).tau
        monkeypatch.setattr(export_cache, "_LOADED", {})  # a new process
        tb = anfc.simulate(sc, b, duration=DUR).tau
    finally:
        export_cache.enable(None)
    assert len(list(tmp_path.glob("*.jaxexport"))) == 2
    assert float(jnp.max(jnp.abs(tb[0] - 2.0 * ta[0]))) < 1e-4  # b's law at the first step
    assert float(jnp.max(jnp.abs(ta - tb))) > 1e-3


def test_import_strings_resolve_and_the_built_in_switch_refuses_them(tmp_path, monkeypatch):
    (tmp_path / "my_pd_plugin.py").write_text(
        textwrap.dedent("""
        from anfc_jax.controllers import CTM, ControllerKind, CtmGains, pytree_dataclass

        @pytree_dataclass
        class PluginGains(CtmGains):
            pass

        KIND = ControllerKind(name="test_plugin_pd", gains_cls=PluginGains,
                              presets={"default": PluginGains}, controller=CTM.controller)
    """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv(registry.BUILTIN_ONLY_ENV, raising=False)
    with pytest.raises(ValueError, match="import strings are refused"):
        resolve("my_pd_plugin:KIND", allow_plugins=False)
    monkeypatch.setenv(registry.BUILTIN_ONLY_ENV, "1")
    with pytest.raises(ValueError, match="import strings are refused"):
        resolve("my_pd_plugin:KIND")
    assert "my_pd_plugin" not in sys.modules  # refused before any code ran
    assert resolve("anfc") is registry.get("anfc")  # built-ins still resolve
    monkeypatch.delenv(registry.BUILTIN_ONLY_ENV)
    kind = resolve("my_pd_plugin:KIND")
    assert kind is sys.modules["my_pd_plugin"].KIND and resolve("test_plugin_pd") is kind
    with pytest.raises(ValueError, match="is a plug-in, refused"):  # loaded, still refused by name
        resolve("test_plugin_pd", allow_plugins=False)
    r = anfc.simulate(anfc.paper_scenario("nominal"), "my_pd_plugin:KIND", duration=DUR)
    assert bool(jnp.all(jnp.isfinite(r.tau)))
    with pytest.raises(ValueError, match="has no attribute"):
        resolve("my_pd_plugin:NOPE")
    with pytest.raises(ValueError, match="is unknown"):
        resolve("no_such_controller_name")


def test_entry_points_appear_by_name(monkeypatch):
    class EntryPoint:
        name, value = "test_ep_ctm", "anfc_jax.controllers.ctm:KIND"

        def load(self):  # noqa: ANN202
            return resolve("ctm")

    def entry_points(group):  # noqa: ANN001, ANN202
        return [EntryPoint()] if group == registry.ENTRY_POINT_GROUP else []

    monkeypatch.setattr(registry.importlib.metadata, "entry_points", entry_points)
    assert "test_ep_ctm" in registry.available()
    assert "test_ep_ctm" not in registry.available(allow_plugins=False)
    with pytest.raises(ValueError, match="is unknown"):
        resolve("test_ep_ctm", allow_plugins=False)
    # the entry point's object is the registered ctm: adopting it under another name is no
    # clash (its own name is "ctm")
    assert resolve("test_ep_ctm") is resolve("ctm")
    assert resolve("ctm", allow_plugins=False) is registry.get("ctm")  # still a built-in


def test_jit_keys_on_the_object_not_the_name():
    sc = anfc.paper_scenario("nominal")
    key = jax.random.PRNGKey(0)
    g = PdGains()

    def metrics(kind):  # noqa: ANN001, ANN202
        m, _ = jax.jit(
            lambda s: anfc.rollout(s, g, key, 1e-3, 0.0, LoopSpec(kind, 20, integrator="rk4"))
        )(sc)
        return float(m["peak_torque"])

    assert metrics(pd_kind("test_pd_jit", 1.0)) != metrics(pd_kind("test_pd_jit", 3.0))
