"""The tile of `simulate_batch` on CPU (`batching.default_tile`): members per tile 128 / 256 /
512 / 1024, side by side in one process, the programs timed in turn run by run.

ANFC, semi-implicit Euler, 4096 paper scenarios (cycled; the noisy rows add the noise case and
a key per scenario), 2000 steps, sharded over every host device (one per core: the library's
default), float32 noiseless, float32 noisy and float64. Prints one line per (dtype, noise,
tile): M scenario-steps/s, median of `--repeats` timed runs (range in brackets).

    .venv/bin/python benchmarks/tile_sizes.py --json benchmarks/tile_sizes.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--tiles", type=int, nargs="+", default=[128, 256, 512, 1024])
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from anfc_jax import bench_worker as bw

    jax.config.update("jax_enable_x64", True)
    b, steps = args.batch, args.steps
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    shard, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    progs = {}
    for dtype, noisy in (("float32", False), ("float32", True), ("float64", False)):
        sc = bw.scenario_batch(b, dtype, bw.CASES + (("noise",) if noisy else ()))
        gains = bw.cast_gains("anfc", dtype)
        key = jax.random.split(jax.random.PRNGKey(0), b) if noisy else jax.random.PRNGKey(0)
        shs = (shard, repl, shard if noisy else repl, repl, repl)
        call_args = jax.device_put(
            (sc, gains, key, jnp.asarray(1e-3, dtype), jnp.asarray(0.5, dtype)), shs
        )
        for tile in args.tiles:
            f = bw.rollout_fn("anfc", "semi_implicit_euler", steps, noisy, tile=tile)
            compiled = jax.jit(f, in_shardings=shs).lower(*call_args).compile()
            jax.block_until_ready(compiled(*call_args)[0])
            progs[(dtype, noisy, tile)] = (compiled, call_args, [])
    for _ in range(args.repeats):  # in turn, so that a change of load hits all alike
        for compiled, call_args, rates in progs.values():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*call_args)[0])
            rates.append(b * steps / (time.perf_counter() - t0) / 1e6)
    rows = []
    for (dtype, noisy, tile), (_, _, r) in progs.items():
        rows.append({"dtype": dtype, "noisy": noisy, "tile": tile, "median": statistics.median(r),
                     "min": min(r), "max": max(r), "devices": len(jax.devices())})  # fmt: skip
        print(f"{dtype} {'noisy' if noisy else 'noiseless'} tile {tile}: "
              f"{statistics.median(r):.2f} M/s ({min(r):.1f}-{max(r):.1f})")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"machine": bw.machine(), "batch": b, "steps": steps,
                                         "rows": rows}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
