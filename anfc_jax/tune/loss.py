"""The tuning loss: weighted mean-square errors over a batch of plants, and its gradient.

Per plant (one scenario of the batch), over the steps with t >= transient:
  L = w_x <|x - x_d|^2> + w_f <(f_e - f_d)^2> + w_tau <|tau|^2> + w_c <(k_e max(0, x3))^2>
with w_x in 1/m^2, w_f in 1/N^2, w_tau in 1/(N m)^2, w_c in 1/N^2 (the defaults make a plant at
the paper-case thresholds, 5 mm and 0.5 N, cost 1 + 1). A diverged plant costs the finite
`divergence_penalty` with zero gradient (``divergence = "mask"``), so one bad plant does not
poison the batch, or, with ``divergence = "barrier"``, a surrogate between the penalty and twice
it (never less than masking charges, so a diverged plant stays among the worst) whose gradient
pulls the gains away from the runaway (`LossSpec`). The batch
loss is the mean of L, or its CVaR at level alpha (the mean of the worst ceil((1 - alpha) B)).
With ``objective = "worst_case"`` (min-max tuning, `anfc_jax.tune.minmax`) the batch is the
random training plants plus a pool of adversarial plants found by a worst-case search, the pool's
empty slots masked out (``valid``), and the same mean or CVaR is taken over the union.

Smooth twins: training runs the ANFC's robust term Q sgn(s) (eq. 58) with a boundary layer of
`boundary_layer + smooth_width` through `anfc_jax.arm.smooth_sign` (tanh), so gradients flow
even from the paper's exact sign (boundary layer 0) and the gradient w.r.t. the boundary layer
is not zero at 0. The contact max(0, .) of eq. 8 stays exact; the contact-gap term gives it a
gradient off the surface. Evaluation (`tracking_cost`, `anfc_jax.tune.evaluate`) uses the exact
model through `anfc_jax.loop.rollout`.

Gradients are computed per plant (reverse: value-and-grad; forward: `jacfwd` over the few gain
parameters), spread over every local device and tiled (`per_plant_value_and_grad`), and
combined with the batch weights dL/dL_i, so a plant whose gradient is not finite (a divergence,
whose frozen state still meets NaNs in the branch `where` throws away) is masked and counted
instead of turning the batch gradient into NaN.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from anfc_jax import export_cache
from anfc_jax.batching import map_members, replicate
from anfc_jax.controllers import AnfcGains, ControllerKind, resolve
from anfc_jax.loop import LOSS_TERMS, REMATS, RUNAWAY_MEASURE
from anfc_jax.scenario import Scenario
from anfc_jax.tune.closed_loop import closed_loop_metrics
from anfc_jax.tune.params import ParamSpace

Array = jax.Array

GRAD_MODES = ("reverse", "forward")
DIVERGENCES = ("mask", "barrier")
OBJECTIVES = ("mean", "cvar", "worst_case")


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """Weights and robustness settings of the loss (hashable: a static jit argument).

    Attributes:
      position_weight: w_x (1/m^2). force_weight: w_f (1/N^2).
      torque_weight: w_tau (1/(N m)^2). contact_weight: w_c (1/N^2).
      cvar_alpha: 0 is the batch mean; in (0, 1) the CVaR (mean of the worst 1 - alpha).
      divergence_penalty: loss of a diverged plant (dimensionless).
      divergence: what a diverged plant's loss is: "mask" (the default, as before this key
        existed: the penalty, with zero gradient, so the plant pulls nothing) or "barrier"
        (penalty (1 + B), B in [0, 1] the runaway measure `loop.RUNAWAY_MEASURE`: the mean
        over all steps of the state's squared distance to the `RUNAWAY` limits, 1 for each
        step from the divergence on, so B also grows the earlier it came; its gradient pulls
        the gains away from the runaway; it grows like the runaway itself, so a diverged
        plant's gradient is rescaled to the largest live plant's norm: only its direction
        counts). The default keeps every earlier config's results and hash.
      smooth_width: added to the boundary layer of sgn(s) in training (m/s).
      objective: None (the default: "cvar" if cvar_alpha > 0, else "mean", as before this key
        existed), "mean" (needs cvar_alpha = 0), "cvar" (needs cvar_alpha > 0) or "worst_case"
        (the mean or CVaR, by cvar_alpha, over the training batch plus the adversarial pool
        of ``[minmax]``).
    """

    position_weight: float = 4.0e4
    force_weight: float = 4.0
    torque_weight: float = 0.0
    contact_weight: float = 0.0
    cvar_alpha: float = 0.0
    divergence_penalty: float = 1.0e4
    smooth_width: float = 0.005
    objective: str | None = None
    divergence: str = "mask"

    def __post_init__(self) -> None:
        if self.divergence not in DIVERGENCES:
            raise ValueError(
                f"loss.divergence = {self.divergence!r} is unknown: allowed "
                f"{', '.join(DIVERGENCES)}"
            )
        if self.objective is not None and self.objective not in OBJECTIVES:
            raise ValueError(
                f"loss.objective = {self.objective!r} is unknown: allowed {', '.join(OBJECTIVES)}"
            )
        if self.objective == "mean" and self.cvar_alpha != 0:
            raise ValueError(
                f"loss.objective = 'mean' needs loss.cvar_alpha = 0, not {self.cvar_alpha!r} "
                "(use objective = 'cvar')"
            )
        if self.objective == "cvar" and self.cvar_alpha == 0:
            raise ValueError("loss.objective = 'cvar' needs loss.cvar_alpha in (0, 1), not 0")
        for name in ("position_weight", "force_weight", "torque_weight", "contact_weight"):
            _check("loss", name, getattr(self, name), 0.0, 1e12)
        _check("loss", "cvar_alpha", self.cvar_alpha, 0.0, 1.0, hi_open=True)
        _check("loss", "divergence_penalty", self.divergence_penalty, 0.0, 1e30, lo_open=True)
        _check("loss", "smooth_width", self.smooth_width, 0.0, 10.0)

    @property
    def kind(self) -> str:
        """The objective, resolved: "mean", "cvar" or "worst_case"."""
        if self.objective is not None:
            return self.objective
        return "cvar" if self.cvar_alpha > 0 else "mean"


@dataclasses.dataclass(frozen=True)
class SimSpec:
    """Static settings of the training rollouts: controller, dt (s), steps, window start (s)."""

    controller: str = "anfc"
    dt: float = 1e-3
    n_steps: int = 300
    transient: float = 0.0
    integrator: str = "semi_implicit_euler"
    noisy: bool = False


@dataclasses.dataclass(frozen=True)
class GradSpec:
    """How gradients are computed (see `closed_loop` for remat and truncation).

    Attributes:
      mode: "reverse" or "forward". remat: "none", "step", "segment" or "nested" (the
        default: checkpointed segments of checkpointed steps, the fastest reverse mode measured
        and the least memory, benchmarks/RESULTS.md).
      segment_steps: steps per checkpointed (or truncated) segment.
      truncate: cut the state's gradient at segment boundaries (truncated BPTT).
      plant_clip: clip each plant's gradient norm to this multiple of the batch median before
        averaging (0: off, the exact gradient of the loss), so that a plant whose loss is
        chaotic (gradients of 1e9 where the others have 1e3) cannot steer the step alone; the
        step is then a robust estimate, not the loss's gradient.
    """

    mode: str = "reverse"
    remat: str = "nested"
    segment_steps: int = 50
    truncate: bool = False
    plant_clip: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in GRAD_MODES:
            raise ValueError(
                f"grad.mode = {self.mode!r} is unknown: allowed {', '.join(GRAD_MODES)}"
            )
        if self.remat not in REMATS:
            raise ValueError(f"grad.remat = {self.remat!r} is unknown: allowed {', '.join(REMATS)}")
        _check("grad", "segment_steps", self.segment_steps, 1, 1e9)
        _check("grad", "plant_clip", self.plant_clip, 0.0, 1e30)


def _check(
    owner: str,
    name: str,
    v: float,
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not (isinstance(v, int | float) and math.isfinite(v) and ok):
        raise ValueError(
            f"{owner}.{name} = {v!r} is out of range: allowed "
            f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        )


def smooth_twin(gains: Any, width: float) -> Any:
    """The gains the training model runs: the sgn(s) boundary layer widened by `width` (m/s)."""
    if not isinstance(gains, AnfcGains) or width == 0:
        return gains
    return dataclasses.replace(gains, boundary_layer=gains.boundary_layer + width)


def tracking_cost(metrics: dict[str, Array], spec: LossSpec) -> Array:
    """Per-plant cost w_x rms_x^2 + w_f rms_f^2 from exact metrics; the penalty if diverged."""
    c = (
        spec.position_weight * metrics["rms_position_error"] ** 2
        + spec.force_weight * metrics["rms_force_error"] ** 2
    )
    bad = metrics["diverged"] | ~jnp.isfinite(c)
    return jnp.where(bad, jnp.asarray(spec.divergence_penalty, c.dtype), c)


def plant_loss(
    u: Array,
    base: Any,
    sc: Scenario,
    key: Array,
    *,
    space: ParamSpace,
    loss: LossSpec,
    sim: SimSpec,
    grad: GradSpec,
) -> tuple[Array, dict[str, Array]]:
    """L for one plant (unbatched) at parameters u; aux holds the terms and the divergence flag."""
    gains = smooth_twin(space.to_gains(u, base), loss.smooth_width)
    m = closed_loop_metrics(
        sc,
        gains,
        key,
        sim.dt,
        sim.transient,
        controller=sim.controller,
        n_steps=sim.n_steps,
        integrator=sim.integrator,
        noisy=sim.noisy,
        remat=grad.remat,
        segment_steps=grad.segment_steps,
        truncate=grad.truncate,
    )
    weights = (loss.position_weight, loss.force_weight, loss.torque_weight, loss.contact_weight)
    value = sum(w * m[name] for w, name in zip(weights, LOSS_TERMS, strict=True))
    bad = m["diverged"] | ~jnp.isfinite(value)
    penalty = jnp.asarray(loss.divergence_penalty, value.dtype)
    value = jnp.where(bad, jax.lax.stop_gradient(penalty), value)
    if loss.divergence == "barrier":  # a diverged plant pulls on its runaway measure
        runaway = m[RUNAWAY_MEASURE]
        pull = m["diverged"] & jnp.isfinite(runaway)
        surrogate = penalty * (1.0 + jnp.minimum(jnp.where(pull, runaway, 1.0), 1.0))
        value = jnp.where(pull, surrogate, value)
        bad = bad & ~pull
    return value, {"diverged": m["diverged"], "bad": bad}


def batch_weights(losses: Array, cvar_alpha: float) -> Array:
    """dL/dL_i of the batch loss: 1/B for the mean, 1/k on the worst k for the CVaR."""
    b = losses.shape[0]
    if cvar_alpha == 0:
        return jnp.full((b,), 1.0 / b, losses.dtype)
    k = max(1, math.ceil((1.0 - cvar_alpha) * b))
    _, idx = jax.lax.top_k(losses, k)
    return jnp.zeros((b,), losses.dtype).at[idx].set(1.0 / k)


def masked_batch_weights(losses: Array, valid: Array, cvar_alpha: float) -> Array:
    """`batch_weights` over the rows where `valid` is True (the others get weight 0): 1/n on
    the n valid rows for the mean, 1/k on the worst k = ceil((1 - alpha) n) for the CVaR."""
    n = jnp.sum(valid)
    if cvar_alpha == 0:
        return jnp.where(valid, 1.0 / jnp.maximum(n, 1), 0.0).astype(losses.dtype)
    k = jnp.maximum(1, jnp.ceil((1.0 - cvar_alpha) * n))
    ranked = jnp.where(valid, losses, -jnp.inf)
    rank = jnp.argsort(jnp.argsort(-ranked, stable=True), stable=True)
    return jnp.where(valid & (rank < k), 1.0 / k, 0.0).astype(losses.dtype)


def grad_tile() -> int | None:
    """Plants per tile of the per-plant gradient (`batching.map_members`): 512 on CPU, None
    (each device's whole slice at once) elsewhere. With the nested remat (only carries stored)
    a device's slice of 2048 plants costs about a sixth less CPU time in 512-plant tiles than
    at once (the per-step working set then stays nearer the cache), while smaller tiles (64 to
    256) cost 1.1-2.3x the untiled time (benchmarks/RESULTS.md); a slice of at most 512 plants
    runs untiled."""
    return 512 if jax.default_backend() == "cpu" else None


def per_plant_value_and_grad(
    u: Array,
    base: Any,
    sc: Scenario,
    keys: Array,
    *,
    space: ParamSpace,
    loss: LossSpec,
    sim: SimSpec,
    grad: GradSpec,
    tile: int | None = None,
) -> tuple[Array, dict[str, Array], Array]:
    """Each plant's loss, aux (``diverged``, ``bad``) and gradient w.r.t. u: (B,), (B,), (B, P).

    The plants are spread over every local device and run `tile` at a time on each
    (`batching.map_members`; None: `grad_tile()`); a plant's value and gradient do not depend on
    either. Reverse mode: value-and-grad per plant; forward: `jacfwd` over the few parameters.
    Jit it (`batch_value_and_grad` does).
    """
    fn = functools.partial(plant_loss, space=space, loss=loss, sim=sim, grad=grad)
    if grad.mode == "reverse":
        per = jax.value_and_grad(fn, has_aux=True)

        def one(member, u_, base_):
            (value, aux), g = per(u_, base_, *member)
            return value, aux, g

    else:

        def one(member, u_, base_):
            def with_value(v):
                value, aux = fn(v, base_, *member)
                return value, (value, aux)

            jac, (value, aux) = jax.jacfwd(with_value, has_aux=True)(u_)
            return value, aux, jac

    return map_members(one, (sc, keys), u, base, tile=grad_tile() if tile is None else tile)


def _norms(grads: Array) -> Array:
    """Each row's Euclidean norm, scaled first so that rows of 1e20 do not overflow float32."""
    scale = jnp.max(jnp.abs(grads), axis=-1)
    safe = jnp.where(scale > 0, scale, 1.0)
    return scale * jnp.sqrt(jnp.sum((grads / safe[:, None]) ** 2, axis=-1))


def _bound_pulls(grads: Array, pulled: Array, live: Array) -> Array:
    """The diverged plants' gradients (rows `pulled`) rescaled to the largest norm of a live
    plant's (1 if none lives): the barrier's gradient through a runaway grows like the runaway
    itself (1e20 is common), so only its direction is kept, pulling as hard as the hardest
    live plant. The step is then not the surrogate's exact gradient (as with `plant_clip`)."""
    norms = _norms(grads)
    top = jnp.max(jnp.where(live, norms, 0.0))
    cap = jnp.where(top > 0, top, 1.0)
    factor = jnp.where(pulled & (norms > 0), cap / jnp.where(norms > 0, norms, 1.0), 1.0)
    return grads * factor[:, None]


def traceable_batch_value_and_grad(
    u: Array,
    base: Any,
    sc: Scenario,
    keys: Array,
    *,
    space: ParamSpace,
    loss: LossSpec,
    sim: SimSpec,
    grad: GradSpec,
    valid: Array | None = None,
) -> tuple[Array, Array, dict[str, Array]]:
    """Batch loss, its gradient w.r.t. u and diagnostics, for a stacked scenario and (B, 2) keys.

    The function to trace: `batch_value_and_grad` is the one to call (it jits this); a
    benchmark that lowers the gradient into its own program traces this one.

    The per-plant values and gradients come from `per_plant_value_and_grad` (every local
    device, in tiles); the batch weights, the masking and the clipping then combine them, so
    they are exact whatever the device count. `valid` (B,) bool, if given, masks rows out of
    the loss (min-max tuning's empty pool slots; see `masked_batch_weights`); None is the whole
    batch.

    Returns:
      (loss, grad, info): info has ``losses`` (B,), ``diverged`` (B,), ``masked`` (B,) (plants
      whose gradient was dropped: diverged or non-finite) and ``grad_norm``.
    """
    values, aux, grads = per_plant_value_and_grad(
        u, base, sc, keys, space=space, loss=loss, sim=sim, grad=grad
    )
    masked = aux["bad"] | ~jnp.all(jnp.isfinite(grads), axis=-1)
    diverged = aux["diverged"]
    if valid is not None:
        masked, diverged = masked & valid, diverged & valid
    drop = masked if valid is None else masked | ~valid
    grads = jnp.where(drop[:, None], 0.0, grads)
    if loss.divergence == "barrier":
        grads = _bound_pulls(grads, diverged & ~drop, ~drop & ~diverged)
    if grad.plant_clip > 0:
        norms = _norms(grads)
        live = jnp.where(drop, jnp.nan, norms)
        cap = grad.plant_clip * jnp.nan_to_num(jnp.nanmedian(live))
        grads = grads * jnp.minimum(1.0, cap / jnp.maximum(norms, 1e-30))[:, None]
    if valid is None:
        w = batch_weights(values, loss.cvar_alpha)
    else:
        w = masked_batch_weights(values, valid, loss.cvar_alpha)
        values = jnp.where(valid, values, 0.0)
    total = jnp.sum(w * values)
    g = w @ grads
    info = {
        "losses": values,
        "diverged": diverged,
        "masked": masked,
        "grad_norm": _norms(g[None])[0],  # scaled first: |g| > 1.8e19 is common
    }
    return total, g, info


_batch_value_and_grad_jit = jax.jit(
    traceable_batch_value_and_grad, static_argnames=("space", "loss", "sim", "grad")
)


def batch_value_and_grad(
    u: Array,
    base: Any,
    sc: Scenario,
    keys: Array,
    *,
    space: ParamSpace,
    loss: LossSpec,
    sim: SimSpec,
    grad: GradSpec,
    valid: Array | None = None,
) -> tuple[Array, Array, dict[str, Array]]:
    """`traceable_batch_value_and_grad` (see there), compiled once per setting: the parameters
    replicated on every local device, as the last step's outputs are. With the cache of
    exported programs on (`anfc_jax.export_cache`, which the `anfc` command turns on), a call
    with concrete arguments runs the program it holds for these settings, so a new process
    does not trace and lower it again."""
    # the parameters on every device (`batching.replicate`), as the last step's outputs are
    u, base, valid = replicate((u, base, valid))
    statics = dict(space=space, loss=loss, sim=sim, grad=grad)
    if export_cache.directory() is None:
        return _batch_value_and_grad_jit(u, base, sc, keys, valid=valid, **statics)
    # through the persistent cache of exported programs: a new process with the same settings
    # skips tracing and lowering; traced arguments bypass it (see `export_cache.cached_call`)
    return export_cache.cached_call(
        _batch_program, (u, base, sc, keys, valid),
        dict(statics, kind=resolve(sim.controller), tile=grad_tile()),
    )  # fmt: skip


def _batch_program(
    u: Array,
    base: Any,
    sc: Scenario,
    keys: Array,
    valid: Array | None,
    *,
    space: ParamSpace,
    loss: LossSpec,
    sim: SimSpec,
    grad: GradSpec,
    kind: ControllerKind,
    tile: int | None,
) -> tuple[Array, Array, dict[str, Array]]:
    """`_batch_value_and_grad_jit` in the export cache's calling convention (arrays positional,
    statics by keyword). `kind` (the controller of `sim`, resolved) and `tile` (`grad_tile()`)
    only key the cached program: the kind's fingerprint covers the controller's code, which its
    name in `sim` does not, and the tile is read where the program is traced."""
    del kind, tile
    return _batch_value_and_grad_jit(
        u, base, sc, keys, space=space, loss=loss, sim=sim, grad=grad, valid=valid
    )
