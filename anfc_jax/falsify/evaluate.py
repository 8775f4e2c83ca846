"""Compiled evaluation of candidate plants: forward (metrics and rho) and value-and-grad in u.

Both take a block of points U (rows, d) of the unit cube and return per-row results. One
program is compiled per (controller, steps, integrator, noise, box, spec, tile, mesh, mode), the
block sharded over a 1-D mesh of the local devices (``shard_map``), each device running
`jax.lax.map` over tiles of exactly `tile` rows of a `vmap` of the closed loop, so on a
given set of devices a row's floating-point result depends only on its inputs, `tile` and the
dtype, never on how many candidates a call holds or where the row sits (as in
`anfc_jax.sweep.run`); across device counts it agrees to float32 rounding (measured: 2.4e-7 on
rho between one and two host devices), not bitwise. The last block is padded by repeating its
last row.

Every row of a search shares one sensor-noise key (common random numbers: the objective is a
deterministic function of the plant), logged with each evaluation so it can be replayed.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from anfc_jax._pytree import cast_floats
from anfc_jax.experiment import set_fields
from anfc_jax.falsify.box import Box
from anfc_jax.falsify.objective import Spec, spec_margin
from anfc_jax.loop import Checkpoint, LoopSpec, rollout
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.scenario import Scenario

AXIS = "batch"
_PROGRAMS: dict[Any, Any] = {}


def _row(
    u: jax.Array,
    scale: jax.Array,
    base: Scenario,
    gains: Any,
    key: jax.Array,
    dt: jax.Array,
    transient: jax.Array,
    *,
    box: Box,
    spec: Spec,
    statics: tuple,
    loss_terms: bool,
    remat: str,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    kind, n_steps, integrator, noisy = statics
    sc = set_fields(base, box.values_jax(u, scale))
    loop_spec = LoopSpec(kind, n_steps, integrator=integrator, noisy=noisy, loss_terms=loss_terms,
                         checkpoint=Checkpoint(remat=remat))  # fmt: skip
    m, _ = rollout(sc, gains, key, dt, transient, loop_spec)
    rho = spec_margin(m, spec, differentiable=loss_terms)
    return rho, {k: m[k] for k in METRIC_NAMES}


def _program(
    mode: str,
    box: Box,
    spec: Spec,
    statics: tuple,
    tile: int,
    mesh: Mesh,
    remat: str,
    grad_mode: str,
) -> Any:
    key = (mode, box.shape_key, spec, statics, tile, tuple(mesh.devices.flat), remat, grad_mode)
    if key in _PROGRAMS:
        return _PROGRAMS[key]
    grad = mode == "grad"
    row = functools.partial(
        _row, box=box, spec=spec, statics=statics, loss_terms=grad, remat=remat if grad else "none"
    )
    if grad and grad_mode == "reverse":
        one = jax.value_and_grad(row, has_aux=True)

        def one_row(u, sc, base, gains, k, dt, tr):
            (rho, m), g = one(u, sc, base, gains, k, dt, tr)
            return rho, g, m
    elif grad:

        def one_row(u, sc, base, gains, k, dt, tr):
            def with_value(v):
                rho, m = row(v, sc, base, gains, k, dt, tr)
                return rho, (rho, m)

            g, (rho, m) = jax.jacfwd(with_value, has_aux=True)(u)
            return rho, g, m
    else:

        def one_row(u, sc, base, gains, k, dt, tr):
            rho, m = row(u, sc, base, gains, k, dt, tr)
            return rho, jnp.zeros_like(u), m

    vone = jax.vmap(one_row, in_axes=(0, None, None, None, None, None, None))

    def local(U, sc, base, gains, k, dt, tr):
        tiles = U.reshape(-1, tile, U.shape[-1])
        out = jax.lax.map(lambda x: vone(x, sc, base, gains, k, dt, tr), tiles)
        return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:]), out)

    rows, rep = P(AXIS), P()
    fn = jax.shard_map(
        local, mesh=mesh, in_specs=(rows, rep, rep, rep, rep, rep, rep), out_specs=rows,
        check_vma=False,
    )  # fmt: skip
    _PROGRAMS[key] = jax.jit(fn)
    return _PROGRAMS[key]


class Evaluator:
    """Evaluates blocks of candidates of one problem (box, spec, controller, gains, horizon).

    Args:
      box: the search box. base: the scenario every unsearched field comes from. spec: the
        objective. kind: "anfc" or "ctm". gains: its gains. noise_key: (2,) uint32, shared by
        every row. dt, transient (s), n_steps, integrator, noisy: the rollout's settings.
      dtype: jnp.float32 or jnp.float64. tile: rows per vectorised call. remat: what reverse
        mode stores (see `anfc_jax.loop.rollout`). grad_mode: "forward" (`jax.jacfwd`, one
        tangent per coordinate: cheaper for the few coordinates of a box) or "reverse".
    """

    def __init__(
        self,
        box: Box,
        base: Scenario,
        spec: Spec,
        kind: str,
        gains: Any,
        noise_key: np.ndarray,
        *,
        dt: float,
        transient: float,
        n_steps: int,
        integrator: str,
        noisy: bool,
        dtype: Any = jnp.float32,
        tile: int = 64,
        remat: str = "segment",
        grad_mode: str = "forward",
    ) -> None:
        self.box, self.spec, self.dtype, self.tile, self.remat = box, spec, dtype, tile, remat
        self.grad_mode = grad_mode
        self.statics = (kind, n_steps, integrator, noisy)
        self.devices = jax.local_devices()
        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        rep = NamedSharding(self.mesh, P())
        self._rows = NamedSharding(self.mesh, P(AXIS))
        self.noise_key = np.asarray(noise_key, np.uint32)
        self._args = tuple(
            jax.device_put(a, rep)
            for a in (
                jnp.asarray(box.scale, dtype),
                cast_floats(base, dtype),
                cast_floats(gains, dtype),
                jnp.asarray(self.noise_key),
                jnp.asarray(dt, dtype),
                jnp.asarray(transient, dtype),
            )
        )
        self.block = len(self.devices) * tile
        self.calls = {"forward": 0, "grad": 0}

    def _run(self, mode: str, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        U = np.asarray(U, np.float64).reshape(-1, self.box.dim)
        n = len(U)
        if n == 0:
            empty = {m: np.zeros(0) for m in METRIC_NAMES}
            return np.zeros(0), np.zeros((0, self.box.dim)), empty
        fn = _program(
            mode, self.box, self.spec, self.statics, self.tile, self.mesh, self.remat,
            self.grad_mode,
        )  # fmt: skip
        outs = []
        for lo in range(0, n, self.block):
            blk = U[lo : lo + self.block]
            pad = np.concatenate([blk, np.repeat(blk[-1:], self.block - len(blk), 0)])
            x = jax.device_put(jnp.asarray(pad, self.dtype), self._rows)
            outs.append((len(blk), fn(x, *self._args)))
            self.calls[mode] += 1
        rho = np.concatenate([np.asarray(o[0], np.float64)[:b] for b, o in outs])
        grad = np.concatenate([np.asarray(o[1], np.float64)[:b] for b, o in outs])
        metrics = {
            k: np.concatenate([np.asarray(o[2][k])[:b] for b, o in outs]) for k in METRIC_NAMES
        }
        return rho, grad, metrics

    def forward(self, U: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """rho (n,) and the metrics of every row of U (n, d)."""
        rho, _, m = self._run("forward", U)
        return rho, m

    def value_and_grad(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """rho (n,), d rho / du (n, d) (non-finite entries set to 0) and the metrics."""
        rho, g, m = self._run("grad", U)
        return rho, np.where(np.isfinite(g), g, 0.0), m
