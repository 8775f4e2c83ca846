"""The JAX closed loop against the independent NumPy implementation in benchmarks/, float64.

The six paper cases with their change moved to t = 0.5 s, 1.2 s of semi-implicit Euler (ANFC and
computed torque) and RK4 (ANFC); the noise case gets the very samples JAX draws
(`anfc_jax.noise.sensor_noise(key, i)` at step i). Stated tolerance: every metric agrees to
a relative 1e-8, above a millionth of its floor in `tests/tolerances.py` (1 pm, 1 nN, 1 nN m);
in practice the two agree to about 1e-11. The JAX side runs in a subprocess because 64-bit JAX
is a process-wide switch.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tolerances import metric_tolerance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import numpy_reference as npr  # noqa: E402

DT, STEPS, TRANSIENT, CHANGE = 1e-3, 1200, 0.3, 0.5
RUNS = (("anfc", "semi_implicit_euler"), ("ctm", "semi_implicit_euler"), ("anfc", "rk4"))
# float64 rounding carried through 1200 steps is ~1e-11 relative: 1e-8 is 1000x that; a
# millionth of the float32 floors is still 1000x float64's contact-force quantum (2e-12 N)
RTOL, FLOOR_SCALE = 1e-8, 1e-6

pytestmark = pytest.mark.regression

SCRIPT = r"""
import dataclasses, sys
sys.path.insert(0, {bench!r})
import numpy_reference as npr
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import anfc_jax as anfc
dt, steps, transient, change = {dt!r}, {steps!r}, {transient!r}, {change!r}
cases = [dataclasses.replace(anfc.paper_scenario(c), change_time=change) for c in anfc.PAPER_CASES]
batch = anfc.stack_scenarios(cases)
key = jax.random.PRNGKey(7)
out = {{}}
for controller, integrator in {runs!r}:
    r = anfc.simulate_batch(batch, controller, key=key, dt=dt, duration=steps * dt,
                            transient=transient, integrator=integrator, dtype="float64",
                            record=False)
    for name, v in r.metrics.items():
        out[f"{{controller}}/{{integrator}}/{{name}}"] = np.asarray(v)
draw = jax.jit(jax.vmap(lambda i: jnp.stack(anfc.noise.sensor_noise(key, i, jnp.float64))))
out["noise"] = np.asarray(draw(jnp.arange(steps)))
# the parameters exactly as JAX used them (built under 64-bit JAX, so not rounded to float32)
out.update({{"p/" + k: v for k, v in npr.scenario_arrays(cases).items()}})
g = anfc.AnfcGains.working()
out.update({{"anfc_gains/" + k: v for k, v in npr.anfc_gains_arrays(g).items()}})
out.update({{"ctm_gains/" + k: v for k, v in npr.ctm_gains_arrays(anfc.CtmGains()).items()}})
np.savez(sys.argv[1], **out)
"""


@pytest.fixture(scope="module")
def jax_results(tmp_path_factory) -> dict[str, np.ndarray]:
    path = tmp_path_factory.mktemp("npref") / "jax.npz"
    script = SCRIPT.format(
        bench=str(ROOT / "benchmarks"),
        dt=DT,
        steps=STEPS,
        transient=TRANSIENT,
        change=CHANGE,
        runs=RUNS,
    )
    subprocess.run([sys.executable, "-c", script, str(path)], check=True, timeout=600)
    with np.load(path) as f:
        return dict(f)


def _group(results: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix) :]: v for k, v in results.items() if k.startswith(prefix)}


@pytest.mark.parametrize("controller, integrator", RUNS)
def test_numpy_reference_agrees_with_jax_in_float64(jax_results, controller, integrator):
    p = _group(jax_results, "p/")
    assert p["change_time"].dtype == np.float64 and np.all(p["change_time"] == CHANGE)
    gains = _group(jax_results, f"{controller}_gains/")
    ref = npr.simulate(
        p,
        gains,
        controller=controller,
        dt=DT,
        n_steps=STEPS,
        transient=TRANSIENT,
        integrator=integrator,
        noise=jax_results["noise"],
    )
    for name in npr.METRIC_NAMES:
        got = jax_results[f"{controller}/{integrator}/{name}"]
        np.testing.assert_allclose(
            np.asarray(ref[name], np.float64),
            np.asarray(got, np.float64),
            rtol=RTOL,
            atol=metric_tolerance(name)["atol"] * FLOOR_SCALE,
            err_msg=f"{controller} {integrator} {name}",
        )
    assert not np.any(ref["diverged"])
    # the cases really differ (each change, and the noise, moves the metrics)
    rms_f = np.asarray(ref["rms_force_error"])
    assert np.all(np.abs(rms_f[1:] - rms_f[0]) > 1e-6 * rms_f[0])


def test_reference_without_the_noise_samples_differs(jax_results):
    """The noise case only matches because the samples are injected: without them it does not."""
    p = {k: v[-1:] for k, v in _group(jax_results, "p/").items()}
    assert p["noise"][0] > 0
    ref = npr.simulate(
        p,
        _group(jax_results, "anfc_gains/"),
        dt=DT,
        n_steps=STEPS,
        transient=TRANSIENT,
        noise=None,
    )
    got = jax_results["anfc/semi_implicit_euler/rms_force_error"][-1]
    assert abs(float(ref["rms_force_error"][0]) - float(got)) > 1e-3 * float(got)


@pytest.mark.parametrize("controller", ["anfc", "ctm"])
@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "rk4"])
def test_time_loop_allocates_no_arrays(monkeypatch, controller, integrator):
    """The baseline of `anfc bench` allocates its work arrays once, before the loop: over the
    steps between the second and the last, the traced memory never rises by half a (B,) row
    (NumPy's own iterator scratch, 8192 elements whatever B, stays under that at this B).
    White-box: the reference's `_Reference.at`, called once a step, is wrapped to sample the
    memory at step boundaries."""
    import tracemalloc

    import anfc_jax as anfc

    B, n_steps, dtype = 65_536, 5, np.float32
    cases = [anfc.paper_scenario(c) for c in anfc.PAPER_CASES]
    p = {k: np.tile(v, (B // len(cases) + 1,) + (1,) * (v.ndim - 1))[:B]
         for k, v in npr.scenario_arrays(cases, dtype).items()}  # fmt: skip
    gains = (npr.anfc_gains_arrays(anfc.AnfcGains.working(), dtype) if controller == "anfc"
             else npr.ctm_gains_arrays(anfc.CtmGains(), dtype))  # fmt: skip
    noise = np.random.default_rng(0).standard_normal((n_steps, 4))
    calls, seen = [0], {}
    at = npr._Reference.at

    def watched(self, t):  # called once a step, first thing after the plant
        if calls[0] == 1:
            tracemalloc.reset_peak()
            seen["base"] = tracemalloc.get_traced_memory()[0]
        elif calls[0] == n_steps - 1:
            seen["rise"] = tracemalloc.get_traced_memory()[1] - seen["base"]
        calls[0] += 1
        return at(self, t)

    monkeypatch.setattr(npr._Reference, "at", watched)
    tracemalloc.start()
    try:
        out = npr.simulate(p, gains, controller=controller, n_steps=n_steps, transient=0.0,
                           integrator=integrator, noise=noise)  # fmt: skip
    finally:
        tracemalloc.stop()
    assert out["rms_force_error"].dtype == dtype and not out["diverged"].any()
    assert seen["rise"] < B * np.dtype(dtype).itemsize // 2, seen
