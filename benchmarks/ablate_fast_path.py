"""Ablations of the closed loop's fast path, one change at a time, in one process.

ANFC, float32, semi-implicit Euler, batch 4096 (paper cases cycled), 2000 steps, one device.
Prints one Markdown row per variant: M scenario-steps/s (median of 3 timed runs after a warm-up),
XLA's cost analysis per scenario-step and the number of loop kernels in the compiled program.

    .venv/bin/python benchmarks/ablate_fast_path.py
"""

from __future__ import annotations

import functools
import statistics
import time

import jax
import jax.numpy as jnp

from anfc_jax import fastmath, sim
from anfc_jax.bench_worker import _batch, _gains
from anfc_jax.controllers import CONTROLLERS

BATCH, STEPS = 4096, 2000


def measure(label: str) -> None:
    sc, gains = _batch(BATCH, "float32"), _gains("anfc", "float32")
    args = (sc, gains, jax.random.PRNGKey(0), jnp.float32(1e-3), jnp.float32(0.5))
    fn = functools.partial(sim.rollout, controller="anfc", n_steps=STEPS,
                           integrator="semi_implicit_euler", record=False, noisy=False)  # fmt: skip
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t0)
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    kernels = compiled.as_text().count("kind=kLoop")
    rate = BATCH * STEPS / statistics.median(walls) / 1e6
    print(f"| {label} | {rate:.2f} | {ca['flops'] / BATCH:.0f} | "
          f"{ca['transcendentals'] / BATCH:.0f} | {ca['bytes accessed'] / BATCH:.0f} | {kernels} |",
          flush=True)  # fmt: skip


def main() -> None:
    jax.config.update("jax_enable_compilation_cache", False)
    print("| variant | M/s | flops / step | transc. / step | bytes / step | kernels / step |")
    print("|---|---|---|---|---|---|")
    measure("fast path (as shipped)")
    fencer = sim.fencer
    sim.fencer = lambda on: fastmath.unfenced
    measure("fast path without the fusion fences")
    sim.fencer = fencer
    fast = sim._fast
    sim._fast = lambda c: sim._Generic(CONTROLLERS[c])
    measure("the controller's plain `step` (vector-valued, vmap-ed), fenced plant")
    sim._fast = fast


if __name__ == "__main__":
    main()
