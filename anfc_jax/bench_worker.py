"""The measuring side of `anfc bench`: one fresh process per spec (`python -m anfc_jax.bench_worker
SPEC_JSON`), printing its rows as one JSON line after `MARK`. See `anfc_jax.bench`."""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import resource
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

MARK = "BENCH_ROWS "
CASES = ("nominal", "stiffness", "mass", "joint_friction", "surface_friction")  # noiseless
REFERENCE = Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_reference.py"


def platform() -> str:
    import jax

    return jax.default_backend()


def all_devices() -> int:
    """The device count of the "all" rows: one forced host device per core on CPU."""
    import jax

    return (os.cpu_count() or 1) if platform() == "cpu" else jax.device_count()


def machine() -> dict[str, Any]:
    import jax

    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform(), "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()]}  # fmt: skip


def scenario_batch(n: int, dtype: str, cases: tuple[str, ...] = CASES) -> Any:
    """n scenarios: the given paper cases, cycled, cast to `dtype` (the benchmarks' batch)."""
    import jax
    import jax.numpy as jnp

    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    import anfc_jax as anfc
    from anfc_jax._pytree import cast_floats

    st = anfc.stack_scenarios([anfc.paper_scenario(c) for c in cases])
    idx = np.arange(n) % len(cases)
    return cast_floats(jax.tree_util.tree_map(lambda x: x[idx], st), jnp.dtype(dtype))


def cast_gains(controller: str, dtype: str) -> Any:
    """A controller's default gains (a name or "module:attribute"), cast to `dtype`."""
    import jax.numpy as jnp

    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    import anfc_jax as anfc
    from anfc_jax._pytree import cast_floats

    g = anfc.controllers.resolve(controller).default_gains()  # a name or "module:attribute"
    return cast_floats(g, jnp.dtype(dtype))


def _timed(fn: Any, repeats: int) -> tuple[float, float, list[float]]:
    """(median wall s, median process CPU s, all wall times) of `repeats` calls after a warm-up."""
    import jax

    jax.block_until_ready(fn())
    walls, cpus = [], []
    for _ in range(max(repeats, 1)):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), walls


def rollout_fn(
    controller: str, integrator: str, steps: int, noisy: bool = False, remat: str = "none",
    tile: int | None = None,
) -> Any:
    """The closed loop on a stacked batch as `simulate_batch` runs it: natively batched, in
    tiles (`batching.default_tile`), spread over every device."""
    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    from anfc_jax import loop
    from anfc_jax.batching import default_tile

    spec = loop.LoopSpec(controller, steps, integrator=integrator, noisy=noisy,
                         checkpoint=loop.Checkpoint(remat=remat),
                         tile=default_tile() if tile is None else tile)  # fmt: skip
    return functools.partial(loop.rollout_sharded, spec=spec)


def throughput(spec: dict[str, Any]) -> list[dict[str, Any]]:
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    from anfc_jax.batching import default_tile

    jax.config.update("jax_enable_compilation_cache", False)
    tile = default_tile()
    n = spec.get("devices", 1)
    mesh = Mesh(np.array(jax.devices()[:n]), ("batch",))
    shard, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    out = []
    for row in spec["rows"]:
        b, steps, dtype = row["batch"], row["steps"], row["dtype"]
        noisy = row.get("noise") == "keys"
        sc = scenario_batch(b, dtype, CASES + (("noise",) if noisy else ()))
        gains = cast_gains(row["controller"], dtype)
        key = jax.random.split(jax.random.PRNGKey(0), b) if noisy else jax.random.PRNGKey(0)
        dt = jnp.asarray(spec["dt"], dtype)
        transient = jnp.asarray(min(0.5, steps * spec["dt"] / 4), dtype)
        f = rollout_fn(row["controller"], row["integrator"], steps, noisy)
        args = (sc, gains, key, dt, transient)
        key_sh = shard if noisy else repl
        jf = jax.jit(f, in_shardings=(shard, repl, key_sh, repl, repl), out_shardings=(shard, None))
        args = jax.device_put(args, (shard, repl, key_sh, repl, repl))
        t0 = time.perf_counter()
        compiled = jf.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        wall, cpu, walls = _timed(lambda c=compiled, a=args: c(*a)[0], spec["repeats"])
        ca = compiled.cost_analysis()
        ca = (ca[0] if isinstance(ca, list) else ca) or {}
        # XLA's cost analysis: one device's program, a loop body counted once (the time loop's,
        # inside the loop over tiles when the batch runs tile by tile)
        per = min(b / n, tile) if tile else b / n
        rate_min, rate_cpu = b * steps / min(walls) / 1e6, b * steps / cpu / 1e6
        detail = f"min {rate_min:.2f} M/s; cpu {rate_cpu:.2f} M/cpu-s"
        if noisy:
            detail += "; noisy, a key per scenario"
        out.append({"kind": "throughput", **row, "steps_per_s": b * steps / wall,
                    "compile_s": compile_s, "wall_s": wall, "cpu_s": cpu, "detail": detail,
                    "flops_per_step": ca.get("flops", 0.0) / per,
                    "transcendentals_per_step": ca.get("transcendentals", 0.0) / per,
                    "bytes_per_step": ca.get("bytes accessed", 0.0) / per})  # fmt: skip
    return out


def numpy_rows(spec: dict[str, Any]) -> list[dict[str, Any]]:
    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    import anfc_jax as anfc

    if not REFERENCE.exists():
        return [{"kind": "numpy", "detail": f"skipped: {REFERENCE} not found"}]
    mod_spec = importlib.util.spec_from_file_location("numpy_reference", REFERENCE)
    npr = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(npr)
    out = []
    for row in spec["rows"]:
        dt = np.dtype(row["dtype"])
        cases = [anfc.paper_scenario(CASES[i % len(CASES)]) for i in range(row["batch"])]
        p = npr.scenario_arrays(cases, dt)
        g = (npr.anfc_gains_arrays(anfc.AnfcGains.working(), dt) if row["controller"] == "anfc"
             else npr.ctm_gains_arrays(anfc.CtmGains(), dt))  # fmt: skip
        steps = row["steps"]

        def run(p=p, g=g, row=row, steps=steps):
            return npr.simulate(
                p, g, controller=row["controller"], dt=spec["dt"], n_steps=steps,
                transient=0.0, integrator=row["integrator"],
            )  # fmt: skip

        wall, cpu, walls = _timed(run, spec["repeats"])
        rate_min = row["batch"] * steps / min(walls) / 1e6
        out.append({"kind": "numpy", **row, "steps_per_s": row["batch"] * steps / wall,
                    "wall_s": wall, "cpu_s": cpu, "detail": f"min {rate_min:.2f} M/s"})  # fmt: skip
    return out


def grad(spec: dict[str, Any]) -> list[dict[str, Any]]:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_compilation_cache", False)
    b, steps = spec["batch"], spec["steps"]
    sc, gains = scenario_batch(b, "float32"), cast_gains("anfc", "float32")
    key, dt = jax.random.PRNGKey(0), jnp.float32(spec["dt"])
    transient = jnp.float32(min(0.5, steps * spec["dt"] / 4))

    def loss(g, remat):  # the tuning loss: mean squared errors, in (1 mm)^2 and (1 N)^2
        f = rollout_fn("anfc", "semi_implicit_euler", steps, remat=remat)
        m, _ = f(sc, g, key, dt, transient)
        return jnp.mean(m["rms_position_error"] ** 2 * 1e6 + m["rms_force_error"] ** 2)

    out, fwd_wall = [], None
    for label, fn in (
        ("forward", jax.jit(functools.partial(loss, remat="none"))),
        ("value_and_grad", jax.jit(jax.value_and_grad(functools.partial(loss, remat="none")))),
        ("value_and_grad, checkpointed step",
         jax.jit(jax.value_and_grad(functools.partial(loss, remat="step")))),
        ("value_and_grad, checkpointed 100-step segments",
         jax.jit(jax.value_and_grad(functools.partial(loss, remat="segment")))),
    ):  # fmt: skip
        t0 = time.perf_counter()
        compiled = fn.lower(gains).compile()
        compile_s = time.perf_counter() - t0
        wall, cpu, _ = _timed(lambda c=compiled: c(gains), spec["repeats"])
        fwd_wall = wall if fwd_wall is None else fwd_wall
        out.append({"kind": "grad", "controller": "anfc", "dtype": "float32",
                    "integrator": "semi_implicit_euler", "batch": b, "devices": 1, "steps": steps,
                    "steps_per_s": b * steps / wall, "compile_s": compile_s, "wall_s": wall,
                    "ratio_to_forward": wall / fwd_wall,
                    "detail": f"{label}: {wall / fwd_wall:.2f}x forward"})  # fmt: skip
    return out


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def memory(spec: dict[str, Any]) -> list[dict[str, Any]]:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_compilation_cache", False)
    b, steps, mode = spec["batch"], spec["steps"], spec["mode"]
    sc, gains = scenario_batch(b, "float32"), cast_gains("anfc", "float32")
    key, dt = jax.random.PRNGKey(0), jnp.float32(spec["dt"])
    transient = jnp.float32(min(0.5, steps * spec["dt"] / 4))

    def loss(g):
        remat = {"grad_remat": "step", "grad_segment": "segment"}.get(mode, "none")
        f = rollout_fn("anfc", "semi_implicit_euler", steps, remat=remat)
        m, _ = f(sc, g, key, dt, transient)
        return jnp.mean(m["rms_position_error"] ** 2 * 1e6 + m["rms_force_error"] ** 2)

    fn = jax.jit(loss if mode == "forward" else jax.value_and_grad(loss))
    compiled = fn.lower(gains).compile()
    ma = compiled.memory_analysis()
    temp = float(getattr(ma, "temp_size_in_bytes", 0) or 0)
    args_out = float((getattr(ma, "argument_size_in_bytes", 0) or 0)
                     + (getattr(ma, "output_size_in_bytes", 0) or 0))  # fmt: skip
    before = _rss_mb()
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], _rss_mb())
            time.sleep(0.002)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(gains))
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    peak[0] = max(peak[0], _rss_mb())
    return [{"kind": "memory", "controller": "anfc", "dtype": "float32",
             "integrator": "semi_implicit_euler", "batch": b, "devices": 1, "steps": steps,
             "mode": mode, "xla_temp_mb": temp / 2**20, "xla_args_out_mb": args_out / 2**20,
             "rss_before_mb": before, "rss_peak_mb": peak[0],
             "rss_max_process_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
             "wall_s": wall,
             "detail": f"{mode}: XLA temp {temp / 2**20:.1f} MB; RSS +{peak[0] - before:.1f} MB "
                       f"during the run (peak {peak[0]:.0f} MB)"}]  # fmt: skip


def cache(spec: dict[str, Any]) -> list[dict[str, Any]]:
    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    from anfc_jax.cli import enable_compilation_cache
    from anfc_jax.study import run_paper_study

    enable_compilation_cache(Path(spec["cache_dir"]))
    duration = spec["steps"] * spec["dt"]
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        run_paper_study(None, figures=False, verbose=False, duration=duration, dt=spec["dt"],
                        transient=min(2.0, duration / 4))  # fmt: skip
        times.append(time.perf_counter() - t0)
    first, steady = times
    label = spec["label"]
    what = "compile" if label == "cold" else "load the exported programs and executables"
    return [{"kind": "cache", "controller": "anfc+ctm", "dtype": "float32",
             "integrator": "semi_implicit_euler", "batch": 6, "devices": 1,
             "steps": spec["steps"], "compile_s": first - steady, "first_s": first,
             "steady_s": steady,
             "detail": f"{label} cache: paper run first call {first:.2f} s, steady {steady:.2f} s "
                       f"({what} {first - steady:.2f} s)"}]  # fmt: skip


def main(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    fn = {"throughput": throughput, "numpy": numpy_rows, "grad": grad, "memory": memory,
          "cache": cache}[spec["kind"]]  # fmt: skip
    rows = fn(spec)
    # the package loads when a measurement runs, not when `anfc_jax.bench` imports this module
    from anfc_jax import xla_flags

    rows = [{**r, "fusion": xla_flags.fusion_enabled()} for r in rows]  # as the worker saw it
    print(MARK + json.dumps(rows, default=float), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
