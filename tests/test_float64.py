"""float64 checks, run in a subprocess because 64-bit JAX is a process-wide switch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = r"""
import json
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import anfc_jax as anfc
from anfc_jax.plant import PlantState, integrate

arm = anfc.ArmParams(joint_viscous=(0.0, 0.0, 0.0), joint_coulomb=(0.0, 0.0, 0.0))
# a surface that exerts no force: no friction and a negligible spring
free = anfc.SurfaceParams(stiffness=1e-12, damping=0.0, g0=0.0, g1=0.0, g2=0.0)
zero = (jnp.zeros(()),) * 3

def energy(s):
    q, qd = jnp.stack(s.q), jnp.stack(s.qd)
    return anfc.arm.kinetic_energy(arm, q, qd) + anfc.arm.potential_energy(arm, q)

def drift(integrator, dt, T=2.0):
    s0 = PlantState(q=tuple(jnp.array(v) for v in (0.3, 0.5, -0.8)),
                    qd=tuple(jnp.array(v) for v in (1.0, -0.5, 0.7)))
    def body(s, _):
        s = integrate(integrator, arm, free, s, zero, dt)
        return s, energy(s)
    _, E = jax.lax.scan(body, s0, None, length=int(round(T / dt)))
    return float(jnp.max(jnp.abs(E - energy(s0))))

out = {f"{i}_{dt}": drift(i, dt) for i in ("rk4", "semi_implicit_euler") for dt in (2e-3, 1e-3)}
r64 = anfc.simulate(anfc.paper_scenario("mass"), dtype="float64", duration=1.0, transient=0.2)
r32 = anfc.simulate(anfc.paper_scenario("mass"), dtype="float32", duration=1.0, transient=0.2)
out["dtype64"] = str(r64.x.dtype)
out["rms64"] = float(r64.metrics["rms_position_error"])
out["rms32"] = float(r32.metrics["rms_position_error"])
out["f64"] = float(r64.metrics["rms_force_error"])
out["f32"] = float(r32.metrics["rms_force_error"])
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def results():
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_energy_conserved_to_integrator_order(results):
    """No friction, no torque, no contact, a 2 s free swing: RK4's energy error falls ~16x when dt
    halves (order 4); semi-implicit Euler in velocity form (not symplectic, as M depends on q) is
    first order: its error halves."""
    rk_coarse, rk_fine = results["rk4_0.002"], results["rk4_0.001"]
    assert rk_fine < 1e-5
    assert 10 < rk_coarse / rk_fine < 24
    se_coarse, se_fine = results["semi_implicit_euler_0.002"], results["semi_implicit_euler_0.001"]
    assert se_fine < 0.5
    assert 1.6 < se_coarse / se_fine < 2.5


def test_float64_runs_and_agrees_with_float32(results):
    assert results["dtype64"] == "float64"
    # float32's resolution of the state at ~1 m (6e-8 m a step) shifts the position errors by
    # up to 0.5% over 10 s (measured, docs/reproducibility.md): 2e-3 relative over 1 s, 1 um
    assert abs(results["rms64"] - results["rms32"]) < 2e-3 * results["rms64"] + 1e-6
    # and the contact force by k_e times that: 1% relative, 1 mN the floor
    assert abs(results["f64"] - results["f32"]) < 1e-2 * results["f64"] + 1e-3
