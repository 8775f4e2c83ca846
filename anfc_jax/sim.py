"""The public closed loop: `simulate` one scenario, `simulate_batch` a stack, as a `Trajectory`.

Each step reads the (noisy) sensors at the current state, lets the controller produce torques
(held over the step), integrates the arm with the surface's normal and friction forces and
updates the in-scan metrics and, optionally, the recorded time series. The loop lives in named
modules: `anfc_jax.plant` (the arm on the surface, contact, integration), `anfc_jax.chain`
(sensors, actuators and the control period), `anfc_jax.frame` (how a controller is driven, its
surface frame), `anfc_jax.loop` (the scan, its rematerialisation and the loss terms, beside
`anfc_jax.metrics`). This module checks the inputs, resolves the controller to its
`ControllerKind` and runs the compiled loop (through `anfc_jax.export_cache`; an exception
that the controller's own code raises while it is checked or traced is re-raised as an
`anfc_jax.controllers.errors.ControllerError` naming it); its names re-export those modules'
public ones. Both entry points are differentiable in the gains.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import export_cache
from anfc_jax._pytree import cast_floats, concrete, pytree_dataclass
from anfc_jax.batching import default_tile, shard_batch
from anfc_jax.controllers.errors import blame
from anfc_jax.controllers.registry import ControllerKind, resolve
from anfc_jax.keys import prepare_run
from anfc_jax.loop import LoopSpec, rollout, rollout_sharded
from anfc_jax.plant import INTEGRATORS
from anfc_jax.scenario import Scenario, batch_size

Array = jax.Array

DTYPES = ("float32", "float64")

__all__ = [
    "DTYPES",
    "Trajectory",
    "default_transient",
    "simulate",
    "simulate_batch",
]


@pytree_dataclass
class Trajectory:
    """Recorded time series (T steps) and the metrics dict; a leading batch axis if batched.

    Attributes:
      t (T,) s; x (T, 3) true tip position, m; x_des (T, 3) desired position (x3: the height
      at which the true surface gives f_d; on a non-flat surface the path point projected
      vertically onto the true surface, pressed in along its normal by f_d / k_e:
      `desired_point`), m; f_e, f_des (T,) true and desired normal force, N;
      tau (T, 3) joint torques, N m; x_meas (T, 3), f_meas (T,) what the sensors reported;
      f_s (T, 2) true surface friction along x1, x2 (on a non-flat surface along the true
      tangents t1, t2), N; stiffness (T,) true k_e, N/m; metrics: see `anfc_jax.metrics`.
      extras: what the controller records (`Command.record`), by name, each (T, ...): the
        ANFC's "s" (T, 3) sliding vector in hybrid coordinates (m/s), "k_hat" (T,) stiffness
        estimate (N/m), "f_s_hat" (T, 2) friction estimate along x1, x2 (along the nominal
        tangents on a non-flat surface, N), "w" (T, 3, 9) and "theta" (T, 2, 7) adaptive
        weights, "sKs" (T,) = -s^T K s (W); for a controller that records "s" also "V_s" (T,)
        = 1/2 s^T M_x s (J) and "V_s_dot" (T,) its time derivative (W).
    """

    t: Array
    x: Array
    x_des: Array
    f_e: Array
    f_des: Array
    tau: Array
    x_meas: Array
    f_meas: Array
    f_s: Array
    stiffness: Array
    metrics: dict[str, Array]
    extras: dict[str, Array] = dataclasses.field(default_factory=dict)


def default_transient(duration: float) -> float:
    """The default start of the metrics window (s): min(2 s, duration / 5), so that the paper's
    10 s runs skip its 2 s ramp-in and a shorter run still has a window."""
    return min(2.0, 0.2 * float(duration))


def _check_inputs(
    controller: ControllerKind | str,
    gains: Any,
    dt: float,
    duration: float,
    integrator: str,
    dtype: str,
    transient: float,
) -> tuple[ControllerKind, Any, int, float]:
    kind = resolve(controller)
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r} is unknown: allowed {', '.join(INTEGRATORS)}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r} is unknown: allowed {', '.join(DTYPES)}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "dtype 'float64' needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
            "(or set JAX_ENABLE_X64=1) before creating arrays"
        )
    dt_c = concrete(dt)
    if dt_c is None or dt_c.ndim or not (0 < dt_c <= 0.1):
        raise ValueError(f"dt = {dt} is out of range: allowed (0, 0.1] s, a Python number")
    dur_c = concrete(duration)
    if dur_c is None or dur_c.ndim or not (dt_c <= dur_c <= 1e5):
        raise ValueError(f"duration = {duration} is out of range: allowed [dt, 1e5] s")
    if transient is None:
        transient = default_transient(float(dur_c))
    tr_c = concrete(transient)
    if tr_c is None or tr_c.ndim or not (0 <= tr_c < dur_c):
        raise ValueError(
            f"transient = {transient} is out of range: allowed 0 <= transient < duration = "
            f"{float(dur_c):g} s (the metrics start there)"
        )
    with blame(kind):  # a plug-in's presets run its code
        gains = kind.check_gains(gains)
    return kind, gains, int(math.floor(float(dur_c) / float(dt_c) + 1e-9)), float(tr_c)


@functools.partial(
    jax.jit, static_argnames=("controller", "n_steps", "integrator", "record", "noisy", "dtype")
)
def _run(sc, gains, key, dt, transient, *, controller, n_steps, integrator, record, noisy, dtype):
    # cast inside the jit: eager casts would each compile a tiny computation on first use
    dt_ = jnp.float64 if dtype == "float64" else jnp.float32
    sc, gains = cast_floats(sc, dt_), cast_floats(gains, dt_)
    dt, transient = jnp.asarray(dt, dt_), jnp.asarray(transient, dt_)
    run = rollout_sharded if batch_size(sc) is not None else rollout
    spec = LoopSpec(controller, n_steps, integrator=integrator, noisy=noisy, record=record,
                    tile=default_tile())  # fmt: skip
    metrics, records = run(sc, gains, key, dt, transient, spec)
    if records is None:
        return metrics, None, None
    return metrics, records, _derived(records, dt, n_steps)


def _cached_run(args: tuple, statics: dict[str, Any]) -> Any:
    """`_run` through the export cache; an exception raised in the controller's own code while
    it is traced (a plug-in's step) is re-raised as a `ControllerError` naming the controller,
    its route and the cause (`anfc_jax.controllers.errors.blame`)."""
    with blame(statics["controller"]):
        return export_cache.cached_call(_run, args, statics)


def _derived(records: dict[str, Array], dt: Array, n_steps: int) -> dict[str, Array]:
    """The Trajectory series computed from the records (in the jit)."""
    out = {"t": jnp.arange(n_steps, dtype=records["f_e"].dtype) * dt}
    if "V_s" in records:
        out["V_s_dot"] = jnp.gradient(records["V_s"], dt, axis=-1)
    return out


_FIELDS = frozenset(f.name for f in dataclasses.fields(Trajectory))


def _finish(records: dict[str, Array], metrics: dict[str, Array], derived: dict[str, Array]
            ) -> Trajectory:  # fmt: skip
    series = {**records, **derived}
    fields = {k: v for k, v in series.items() if k in _FIELDS}
    extras = {k: v for k, v in series.items() if k not in _FIELDS}
    return Trajectory(metrics=metrics, extras=extras, **fields)


def _prepare(key: Any, sc: Scenario, n_steps: int, n_members: int | None = None) -> Array:
    """The run's raw key (the accepted key forms) after the horizon checks (`keys.prepare_run`)."""
    return prepare_run(sc, key, n_steps, n_members)


def _is_noisy(sc: Scenario) -> bool:
    n = concrete(sc.noise)
    return True if n is None else bool(np.any(n > 0))


def simulate(
    sc: Scenario,
    controller: ControllerKind | str = "anfc",
    gains: Any = None,
    dt: float = 1e-3,
    duration: float = 10.0,
    key: Array | None = None,
    *,
    integrator: str = "semi_implicit_euler",
    dtype: str = "float32",
    transient: float | None = None,
    record: bool = True,
) -> Trajectory:
    """Run one scenario in closed loop and return its trajectory and metrics.

    Args:
      sc: the scenario (unbatched). controller: a `ControllerKind`, or what
        `controllers.resolve` accepts: a name ("anfc", "ctm", ...), "package.module:attribute"
        or an installed entry point's name.
      gains: that controller's gains (None: its default preset, `AnfcGains.working()` for "anfc").
      dt: time step (s). duration: simulated time (s). key: PRNG key for sensor noise.
      integrator: "semi_implicit_euler" or "rk4". dtype: "float32" (default, fast) or "float64".
      transient: start of the metrics window (s); None: `default_transient(duration)`, the
        paper's 2 s for runs of 10 s and longer, a fifth of shorter runs.
      record: keep the time series (else only metrics; the Trajectory's series are then None).
    """
    if batch_size(sc) is not None:
        raise ValueError("simulate takes one scenario; use simulate_batch for a stack")
    kind, gains, n_steps, transient = _check_inputs(controller, gains, dt, duration, integrator,
                                                    dtype, transient)  # fmt: skip
    metrics, records, derived = _cached_run(
        (sc, gains, _prepare(key, sc, n_steps), dt, transient),
        dict(controller=kind, n_steps=n_steps, integrator=integrator, record=record,
             noisy=_is_noisy(sc), dtype=dtype),
    )  # fmt: skip
    if not record:
        return _metrics_only(metrics)
    return _finish(records, metrics, derived)


def simulate_batch(
    batch: Scenario,
    controller: ControllerKind | str = "anfc",
    gains: Any = None,
    dt: float = 1e-3,
    duration: float = 10.0,
    key: Array | None = None,
    *,
    integrator: str = "semi_implicit_euler",
    dtype: str = "float32",
    transient: float | None = None,
    record: bool = True,
) -> Trajectory:
    """Run a stack of scenarios (see `stack_scenarios`) in one compiled, natively batched loop.

    A single `key` is shared by every member (so the result equals a loop of `simulate` calls
    with that key); pass keys of shape (B, 2) (e.g. `jax.random.split(key, B)`) for independent
    noise. Other arguments as in `simulate`; every output has a leading batch axis.
    """
    if batch_size(batch) is None:
        raise ValueError("simulate_batch takes a stacked scenario; see stack_scenarios")
    kind, gains, n_steps, transient = _check_inputs(controller, gains, dt, duration, integrator,
                                                    dtype, transient)  # fmt: skip
    n = batch_size(batch)
    key = _prepare(key, batch, n_steps, n)
    if jnp.ndim(key) == 2 and jnp.shape(key)[0] != n:  # (n members)
        raise ValueError(
            f"key has shape {jnp.shape(key)}: allowed (2,) or ({n}, 2), one per member"
        )
    if jnp.ndim(key) == 2:  # keys travel with their members
        batch, key = shard_batch((batch, key))
    else:
        batch = shard_batch(batch)
    metrics, records, derived = _cached_run(
        (batch, gains, key, dt, transient),
        dict(controller=kind, n_steps=n_steps, integrator=integrator, record=record,
             noisy=_is_noisy(batch), dtype=dtype),
    )  # fmt: skip
    metrics = {k: v[:n] for k, v in metrics.items()}  # the padding (see shard_batch) goes
    if not record:
        return _metrics_only(metrics)
    records = {k: v[:n] for k, v in records.items()}
    derived = {k: v if k == "t" else v[:n] for k, v in derived.items()}
    return _finish(records, metrics, derived)


def _metrics_only(metrics: dict[str, Array]) -> Trajectory:
    fields = {name: None for name in _FIELDS - {"metrics", "extras"}}
    return Trajectory(metrics=metrics, extras={}, **fields)
