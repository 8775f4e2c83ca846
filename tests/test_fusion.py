"""XLA:CPU multi-output fusion (`anfc_jax.xla_flags`) and the sharded `simulate_batch`.

The flag is read once per process, so each setting runs in a subprocess: the default and the
ways to turn it off, a float64 gradient with the flag off (against central differences), and
`simulate_batch` over two forced host devices (against this process's single device).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc
from anfc_jax import xla_flags

TIMEOUT = 400  # s per subprocess (compilation dominates)

PROBE = """
import json, os, re
import anfc_jax, jax, jax.numpy as jnp
from anfc_jax import xla_flags
def f(x):
    a = jnp.sin(x)
    return (2 * a).sum(), 3 * (a + 1)   # a shared producer with two consumers
hlo = jax.jit(f).lower(jnp.ones(64)).compile().as_text()
print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""),
                  "enabled": xla_flags.fusion_enabled(),
                  "multi_output": len(re.findall(r"^%fused\\S* \\([^)]*\\) -> \\(", hlo, re.M))}))
"""

GRAD = """
import json
import jax
jax.config.update("jax_enable_x64", True)
import dataclasses, jax.numpy as jnp
import anfc_jax as anfc
from anfc_jax import xla_flags
sc = anfc.paper_scenario("mass")
sc = dataclasses.replace(sc, change_time=0.03)
def loss(k1):
    g = dataclasses.replace(anfc.AnfcGains.working(), K=jnp.stack([k1, 100.0, 200.0]))
    r = anfc.simulate(sc, gains=g, duration=0.06, dtype="float64", record=False)
    return r.metrics["rms_force_error"]
k = jnp.float64(100.0)
g = float(jax.grad(loss)(k))
h = 1e-3
fd = float((loss(k + h) - loss(k - h)) / (2 * h))
print(json.dumps({"enabled": xla_flags.fusion_enabled(), "grad": g, "fd": fd}))
"""

BATCH = """
import json
import jax, numpy as np
import anfc_jax as anfc
cases = ("nominal", "mass", "noise")
batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in cases])
keys = jax.random.split(jax.random.PRNGKey(3), len(cases))
r = anfc.simulate_batch(batch, duration=0.2, key=keys)
print(json.dumps({"devices": jax.local_device_count(),
                  "shards": len(r.x.sharding.device_set) if hasattr(r.x, "sharding") else 1,
                  "metrics": {k: np.asarray(v).tolist() for k, v in r.metrics.items()},
                  "x": np.asarray(r.x).tolist()}))
"""


def _run(code: str, **env: str) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", ANFC_SWITCH)}
    base.update(JAX_PLATFORMS="cpu", ANFC_HOST_DEVICES="0", **env)  # the fusion flag alone
    r = subprocess.run([sys.executable, "-c", code], env=base, capture_output=True, text=True,
                       timeout=TIMEOUT, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


ANFC_SWITCH = xla_flags.ENV_SWITCH


def test_fusion_is_on_by_default_and_each_way_to_turn_it_off_works():
    on = _run(PROBE)
    assert on["enabled"] and xla_flags.FUSION_FLAG in on["flags"] and on["multi_output"] >= 1
    assert xla_flags.VECTOR_FLAG in on["flags"].split()
    off = _run(PROBE, **{ANFC_SWITCH: "0"})
    assert not off["enabled"] and off["multi_output"] == 0
    assert xla_flags.VECTOR_OPTION not in off["flags"]
    # a vector width of the user's own stays, the fusion option is still added
    width = _run(PROBE, XLA_FLAGS="--xla_cpu_prefer_vector_width=256")
    assert width["enabled"] and xla_flags.VECTOR_FLAG not in width["flags"].split()
    assert "--xla_cpu_prefer_vector_width=256" in width["flags"].split()
    # a user's own backend options win: left as they are, and ours not added
    own = _run(PROBE, XLA_FLAGS="--xla_backend_extra_options=xla_cpu_enable_fast_math")
    assert own["flags"] == "--xla_backend_extra_options=xla_cpu_enable_fast_math"
    assert not own["enabled"]


def test_configure_does_not_touch_flags_once_the_backends_started():
    jax.devices()  # this process's backends are running
    before = os.environ.get("XLA_FLAGS")
    assert xla_flags.configure(not xla_flags.fusion_enabled()) == xla_flags.fusion_enabled()
    assert os.environ.get("XLA_FLAGS") == before


def test_gradient_with_fusion_off_matches_central_differences():
    r = _run(GRAD, **{ANFC_SWITCH: "0"})
    assert not r["enabled"]
    assert abs(r["grad"]) > 1e-6  # the force error depends on K1 through the coupled arm
    assert r["grad"] == pytest.approx(r["fd"], rel=1e-4)


def test_simulate_batch_shards_over_every_device_with_the_same_results():
    two = _run(BATCH, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert two["devices"] == 2 and two["shards"] == 2
    cases = ("nominal", "mass", "noise")  # 3 members on 2 devices: padded, then cut
    batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in cases])
    keys = jax.random.split(jax.random.PRNGKey(3), len(cases))
    one = anfc.simulate_batch(batch, duration=0.2, key=keys)
    # 2 members a device against 3 on one: other vector code, so float32 rounding differs
    for k, v in one.metrics.items():
        assert_metrics_close(two["metrics"][k], v, k)
    np.testing.assert_allclose(two["x"], np.asarray(one.x), rtol=0, atol=1e-6)  # 1 um is zero
    assert np.asarray(one.x).shape == (3, 200, 3)


def test_default_metrics_window_fits_any_duration():
    r = anfc.simulate(anfc.paper_scenario("nominal"), duration=0.2, record=False)
    assert np.isfinite(float(r.metrics["rms_position_error"]))
    assert anfc.sim.default_transient(10.0) == 2.0 and anfc.sim.default_transient(1.0) == 0.2
    with pytest.raises(ValueError, match="transient"):
        anfc.simulate(anfc.paper_scenario("nominal"), duration=0.2, transient=0.5)
