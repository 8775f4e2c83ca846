"""Gradient check of the tuning loss in float64 against central finite differences.

Runs in a subprocess: 64-bit JAX is a process-wide switch, and the rest of the suite assumes
float32. Two plants (nominal, and a mass doubling at 0.15 s), a 0.3 s horizon, the working
preset (a smooth point: boundary layer 0.02 + the 0.005 training width, contact kept), all the
smoke config's tuned gains, the default 0.005 m/s training width, the per-plant clip off (the
gradient is the loss's own). Reverse mode with checkpointed segments, the tuner's default (the
forward mode is checked in float32 in tests/test_tune_loss.py, at no extra compile).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"

SCRIPT = r"""
import dataclasses, json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import AnfcGains
from anfc_jax.scenario import paper_scenario, stack_scenarios
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad

cfg = load_config(sys.argv[1])
f64 = jnp.float64
gains = cast_floats(AnfcGains.working(), f64)
sc = cast_floats(stack_scenarios([
    paper_scenario("nominal"), dataclasses.replace(paper_scenario("mass"), change_time=0.15),
]), f64)
keys = jax.random.split(jax.random.PRNGKey(0), 2)
sim = SimSpec(n_steps=300, transient=0.0, noisy=False)
kw = dict(space=cfg.space, loss=dataclasses.replace(cfg.loss, smooth_width=0.005), sim=sim)
rev = GradSpec(mode="reverse", remat="nested", segment_steps=64, plant_clip=0.0)
u = cfg.space.from_gains(gains, f64)
loss, g_rev, _ = batch_value_and_grad(u, gains, sc, keys, grad=rev, **kw)

def L(v):
    return float(batch_value_and_grad(v, gains, sc, keys, grad=rev, **kw)[0])

rng = np.random.default_rng(0)
d = rng.normal(size=u.shape)
d /= np.linalg.norm(d)
exact = float(np.dot(np.asarray(g_rev), d))
steps = [10.0 ** -k for k in range(1, 10)]
fd = [(L(u + h * d) - L(u - h * d)) / (2 * h) for h in steps]
labels = cfg.space.labels()
coords = {}
for name in ("K[2]", "Gamma[0]", "boundary_layer[1]"):
    e = np.zeros(u.shape)
    e[labels.index(name)] = 1.0
    h = 1e-6
    coords[name] = [float(g_rev[labels.index(name)]), (L(u + h * e) - L(u - h * e)) / (2 * h)]
print(json.dumps({
    "loss": float(loss), "directional": exact, "steps": steps, "fd": fd, "coords": coords,
    "grad_norm": float(np.linalg.norm(np.asarray(g_rev))),
}))
"""


@pytest.fixture(scope="module")
def check() -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(SMOKE)], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_reverse_gradient_matches_central_differences(check):
    rel = {
        h: abs(f - check["directional"]) / abs(check["directional"])
        for h, f in zip(check["steps"], check["fd"], strict=True)
    }
    # Measured: the relative error falls like h, not h^2, from 4e-3 at h = 0.1 to ~1e-9 at
    # h = 1e-6 (in log-gain units): the loss is smooth only piecewise (contact max(0, .), the
    # guarded stiffness estimate and the clipped fuzzy inputs switch at some time steps), and a
    # step that straddles a switch adds an O(h) error. Below 1e-7 the float64 rounding error,
    # about eps * L / h, takes over (1e-5 at h = 1e-8). So the check is at h = 1e-6 to 1e-5.
    best = min(rel[1e-6], rel[1e-5])
    assert best < 1e-6, rel
    assert rel[1e-1] > 100 * best and rel[1e-9] > 100 * best  # both failure regimes visible
    for name, (exact, fd) in check["coords"].items():  # single gains, at h = 1e-6
        assert abs(fd - exact) <= 1e-6 * check["grad_norm"], (name, exact, fd)
