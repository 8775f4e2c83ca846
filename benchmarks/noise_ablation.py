"""What sensor noise costs the closed loop: the noisy rollout with its parts replaced in turn.

One process, the library's default devices and flags, ANFC float32, semi-implicit Euler, 4096
scenarios (the paper's cases and its noise case, cycled; a key per scenario), 2000 steps,
`simulate_batch`'s program (`anfc_jax.bench_worker.rollout_fn`). Variants, each its own compiled
program (the replacement is made at trace time, by patching the name `anfc_jax.chain` looks
up), timed in turn, median of 5:

- noiseless: no noise at all (the controller reuses the plant's kinematics);
- noisy: as shipped (a counter-based hash, Box-Muller, the noisy angles' own kinematics);
- uniform: the hash's uniforms minus 1/2 instead of normals (no Box-Muller; built from the
  library's own hash, `anfc_jax.noise._mix32`, the part under ablation);
- no hash: a smooth function of the key and the step instead (neither hash nor Box-Muller).

The last two are not noise models: they keep the rest of the noisy step as it is (noisy
angles, their own kinematics) so that the difference to "noisy" is what generating normals
costs.

    .venv/bin/python benchmarks/noise_ablation.py
"""

from __future__ import annotations

import statistics
import time


def main() -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from anfc_jax import bench_worker as bw
    from anfc_jax import chain, noise

    b, steps = 4096, 2000
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    shard, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    shipped = chain.sensor_noise

    def uniform(key, i, dtype):
        k = jnp.asarray(key, jnp.uint32)
        base = k[:, 1] + jnp.asarray(i, jnp.uint32) * jnp.uint32(4)
        return tuple(
            ((noise._mix32(k[:, 0] ^ noise._mix32(base + jnp.uint32(c))) >> 8) + 1).astype(dtype)
            * (2.0**-24) - 0.5
            for c in range(4)
        )  # fmt: skip

    def no_hash(key, i, dtype):
        x = jnp.asarray(key[:, 0], jnp.uint32).astype(dtype) * 1e-12 + i.astype(dtype) * 1e-9
        return (x, -x, 2 * x, -2 * x)

    variants = {"noiseless": (False, shipped), "noisy": (True, shipped),
                "uniform (hash, no Box-Muller)": (True, uniform),
                "no hash, no Box-Muller": (True, no_hash)}  # fmt: skip
    progs = {}
    sc = bw.scenario_batch(b, "float32", bw.CASES + ("noise",))
    gains = bw.cast_gains("anfc", "float32")
    key = jax.random.split(jax.random.PRNGKey(0), b)
    shs = (shard, repl, shard, repl, repl)
    args = jax.device_put((sc, gains, key, jnp.float32(1e-3), jnp.float32(0.5)), shs)
    try:
        for name, (noisy, fn) in variants.items():
            chain.sensor_noise = fn
            f = bw.rollout_fn("anfc", "semi_implicit_euler", steps, noisy)
            compiled = jax.jit(f, in_shardings=shs).lower(*args).compile()
            jax.block_until_ready(compiled(*args)[0])
            progs[name] = (compiled, [])
    finally:
        chain.sensor_noise = shipped
    for _ in range(5):
        for compiled, rates in progs.values():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args)[0])
            rates.append(b * steps / (time.perf_counter() - t0) / 1e6)
    print("| variant | M scenario-steps/s, median (min-max) |\n|---|---|")
    for name, (_, r) in progs.items():
        print(f"| {name} | {statistics.median(r):.2f} ({min(r):.1f}-{max(r):.1f}) |")


if __name__ == "__main__":
    main()
