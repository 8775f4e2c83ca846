"""The optimiser loop: optax over a horizon curriculum, with validation, checkpoints and resume.

Each stage of ``[[stages]]`` trains at its own horizon with a fresh optimiser: clipping by
global norm, Adam (or SGD) on a schedule, all wrapped in `optax.apply_if_finite`, so a step whose
gradient is NaN or inf is skipped (the parameters stay), counted in the history (``skipped``)
and in the progress line. The norm is taken on the gradient divided by its largest magnitude
(`safe_global_norm`, `clip_by_safe_global_norm`): a finite gradient whose squared norm
overflows (beyond 1.8e19 in float32, common where a plant runs away) is clipped to
``clip_norm`` like any other, not scaled to zero. A skipped step is never applied: more than
``optimizer.max_consecutive_errors`` skipped steps in a row in a stage, or a run whose steps
were all skipped, end the run with a `SkippedStepsError` error (a ValueError) that says so, after
the checkpoint is written. After every
step the parameters are projected back into their box (`ParamSpace.project`). Every
``validate_every`` steps the validation plants are run with the exact model (`loop.rollout`); a
stage ends early after ``patience`` validations without improvement and hands its best
parameters to the next stage. The tuner state is checkpointed every ``checkpoint_every`` steps
(and at the end of each stage) by an atomic write, so ``resume=True`` continues a killed run
exactly where the last checkpoint left it.

With ``loss.objective = "worst_case"`` a worst-case search refreshes a pool of adversarial
plants every ``[minmax].every`` steps and each step trains on the batch plus the pool
(`anfc_jax.tune.minmax`); the pool and the search log are part of the checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from anfc_jax._pytree import cast_floats
from anfc_jax.batching import replicate
from anfc_jax.experiment import progress
from anfc_jax.tune import minmax as mmx
from anfc_jax.tune.config import Stage, TuneConfig
from anfc_jax.tune.evaluate import batch_cost
from anfc_jax.tune.loss import SimSpec, batch_value_and_grad
from anfc_jax.tune.plants import plant_batch

CHECKPOINT = "checkpoint.npz"
HISTORY_KEYS = (
    "step",
    "stage",
    "loss",
    "grad_norm",
    "skipped",
    "masked",
    "diverged",
    "learning_rate",
    "validation",
    "wall_s",
)


@dataclasses.dataclass
class TunerState:
    """Everything a resumed run needs (numpy / Python values, saved in the checkpoint).

    Attributes:
      stage, stage_step, step: current stage index, steps done in it, steps done in all.
      u: current parameters; best_u, best_val, stale: the stage's best validated parameters,
        their validation loss and the validations since it improved.
      opt_leaves: the optimiser state's leaves (rebuilt on the structure of `opt.init`).
      history: one dict per step (HISTORY_KEYS, plus ``values``: the tuned gains in their own
        units, in `ParamSpace.labels` order); stages: one dict per finished stage.
      pool: min-max tuning's adversarial plants (n, d) in the unit cube of the tuning box
        (None without ``[minmax]``); searches: one dict per search (step, stage, worst rho
        found, plants added).
    """

    stage: int
    stage_step: int
    step: int
    u: np.ndarray
    best_u: np.ndarray
    best_val: float
    stale: int
    opt_leaves: list[np.ndarray] | None
    history: list[dict[str, Any]]
    stages: list[dict[str, Any]]
    pool: np.ndarray | None = None
    searches: list[dict[str, Any]] = dataclasses.field(default_factory=list)


def _schedule(cfg: TuneConfig, stage: Stage) -> Any:
    o = cfg["optimizer"]
    lr = stage.learning_rate or o["learning_rate"]
    if o["schedule"] == "constant":
        return optax.constant_schedule(lr)
    if o["schedule"] == "cosine":
        return optax.cosine_decay_schedule(lr, stage.steps, alpha=0.1)
    warm = max(o["warmup_steps"], 1)
    return optax.warmup_cosine_decay_schedule(0.0, lr, warm, max(stage.steps, warm + 1), lr * 0.1)


class SkippedStepsError(ValueError):
    """The tuning run cannot move: its steps were skipped (non-finite gradients). `state` is
    the tuner state when it stopped (its history included), as the checkpoint holds it."""

    def __init__(self, message: str, state: TunerState) -> None:
        super().__init__(message)
        self.state = state


def _scaled_leaves(tree: Any) -> tuple[list[jax.Array], jax.Array, jax.Array]:
    """(leaves, s, r): s the largest magnitude of any leaf (1 where that is 0 or not finite)
    and r the norm of the leaves divided by s, in [1, sqrt(size)] for a finite nonzero tree;
    the tree's norm is s * r, with nothing squared beyond 1."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        zero = jnp.zeros((), jnp.float32)
        return leaves, zero + 1, zero
    dt = jnp.result_type(*leaves)
    m = jnp.max(jnp.stack([jnp.max(jnp.abs(x)).astype(dt) for x in leaves]))
    s = jnp.where((m > 0) & jnp.isfinite(m), m, jnp.ones_like(m))
    r = jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(dt) / s)) for x in leaves))
    return leaves, s, r


def safe_global_norm(tree: Any) -> jax.Array:
    """The Euclidean norm of all of `tree`'s leaves together, computed on the leaves divided by
    their largest magnitude: finite for any finite tree whose norm the dtype can hold (where
    `optax.tree.norm` squares first and gives inf past 1.8e19 in float32); inf or NaN when a
    leaf is."""
    _, s, r = _scaled_leaves(tree)
    return s * r


def clip_by_safe_global_norm(max_norm: float) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm` on `safe_global_norm`: updates whose norm exceeds
    `max_norm` are scaled to it, the scale computed without squaring the updates, so a
    finite gradient of any size keeps its direction (optax's own scales one whose squared
    norm overflows by max_norm / inf, to zero)."""

    def update(updates: Any, state: Any, params: Any = None) -> tuple[Any, Any]:
        del params
        leaves, s, r = _scaled_leaves(updates)
        if not leaves:
            return updates, state
        keep = r <= max_norm / s
        factor = max_norm / jnp.where(r > 0, r, 1.0)
        clipped = [jnp.where(keep, x, (x / s.astype(x.dtype)) * factor.astype(x.dtype))
                   for x in leaves]  # fmt: skip
        treedef = jax.tree_util.tree_structure(updates)
        return jax.tree_util.tree_unflatten(treedef, clipped), state

    return optax.GradientTransformation(optax.init_empty_state, update)


# `optax.apply_if_finite` applies a non-finite step after this many in a row; the loop stops
# the run at `optimizer.max_consecutive_errors` instead, so a skipped step is never applied
_NEVER_APPLY = 2**31 - 1


def make_optimizer(cfg: TuneConfig, stage: Stage) -> optax.GradientTransformation:
    """clip (`clip_by_safe_global_norm`) -> Adam/SGD on the schedule, skipping non-finite
    steps (`optax.apply_if_finite`, which here never gives up and applies one)."""
    o = cfg["optimizer"]
    sched = _schedule(cfg, stage)
    step = optax.adam(sched) if o["name"] == "adam" else optax.sgd(sched, momentum=0.9)
    inner = optax.chain(clip_by_safe_global_norm(o["clip_norm"]), step)
    return optax.apply_if_finite(inner, _NEVER_APPLY)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _step(
    opt: optax.GradientTransformation,
    project: Callable[[Any], Any],
    u: Any,
    opt_state: Any,
    grad: Any,
) -> tuple[Any, Any]:
    updates, opt_state = opt.update(grad, opt_state, u)
    return project(optax.apply_updates(u, updates)), opt_state


def apply_update(
    opt: optax.GradientTransformation,
    project: Callable[[Any], Any],
    u: Any,
    opt_state: Any,
    grad: Any,
) -> tuple[Any, Any, bool]:
    """One optimiser step and projection; returns (u, state, skipped) (skipped: non-finite)."""
    u_new, opt_state = _step(opt, project, u, opt_state, grad)
    return u_new, opt_state, not bool(opt_state.last_finite)


def placed(tree: Any) -> Any:
    """Every leaf placed as the gradient's outputs come back: replicated over the local devices
    (`batching.replicate`), or committed to the one device there is. The first step's
    parameters and optimiser state are then placed as every later step's (outputs of the last),
    so the gradient, the optimiser update and the validation each run the program the first
    step compiled instead of compiling one more for the new placement."""
    tree = replicate(tree)

    def commit(a: Any) -> Any:
        a = jnp.asarray(a)
        return a if a.committed else jax.device_put(a, next(iter(a.devices())))

    return jax.tree_util.tree_map(commit, tree)


# ------------------------------------------------------------------------------ checkpoints


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(out: Path, state: TunerState, config_hash: str) -> None:
    """Write the tuner state to out/checkpoint.npz atomically (temp file, fsync, rename)."""
    arrays = {"u": state.u, "best_u": state.best_u}
    for i, leaf in enumerate(state.opt_leaves or []):
        arrays[f"opt_{i}"] = np.asarray(leaf)
    if state.pool is not None:
        arrays["pool"] = np.asarray(state.pool, np.float64)
    meta = {
        "config_hash": config_hash,
        "stage": state.stage,
        "stage_step": state.stage_step,
        "step": state.step,
        "best_val": state.best_val,
        "stale": state.stale,
        "n_opt": len(state.opt_leaves or []),
        "has_opt": state.opt_leaves is not None,
        "history": state.history,
        "stages": state.stages,
    }
    if state.pool is not None:
        meta["searches"] = state.searches
    buf = io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(meta)), **arrays)
    _atomic_write(out / CHECKPOINT, buf.getvalue())


def load_checkpoint(out: Path, config_hash: str) -> TunerState:
    """Read out/checkpoint.npz; refuses a checkpoint written with a different config."""
    with np.load(out / CHECKPOINT) as z:
        meta = json.loads(str(z["meta"]))
        if meta["config_hash"] != config_hash:
            raise ValueError(
                f"{out / CHECKPOINT} was written by a different config (hash "
                f"{meta['config_hash'][:12]} != {config_hash[:12]}): resume with the same "
                "config and --set overrides, or use a new --out directory"
            )
        leaves = [z[f"opt_{i}"] for i in range(meta["n_opt"])] if meta["has_opt"] else None
        return TunerState(
            meta["stage"],
            meta["stage_step"],
            meta["step"],
            z["u"],
            z["best_u"],
            meta["best_val"],
            meta["stale"],
            leaves,
            meta["history"],
            meta["stages"],
            pool=np.asarray(z["pool"]) if "pool" in z else None,
            searches=meta.get("searches", []),
        )


# ------------------------------------------------------------------------------------ loop


def tune(
    cfg: TuneConfig,
    out: str | Path,
    *,
    resume: bool = False,
    quiet: bool = False,
    value_and_grad: Callable[..., Any] | None = None,
) -> TunerState:
    """Run (or resume) the tuning loop of `cfg` in directory `out`; returns the final state.

    Args:
      cfg: a validated config (`load_config`). out: output directory (created).
      resume: continue from out/checkpoint.npz (it must exist and match the config).
      quiet: no progress bar or stage summaries.
      value_and_grad: replaces `batch_value_and_grad` (same signature; for tests).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    vg = value_and_grad or batch_value_and_grad
    space, start = cfg.space, cfg.start_gains
    dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32
    base = cast_floats(start, dtype)
    project = jax.jit(space.project)
    if resume:
        if not (out / CHECKPOINT).exists():
            raise ValueError(f"--resume: {out / CHECKPOINT} does not exist")
        state = load_checkpoint(out, cfg.hash)
    else:
        u0 = np.asarray(space.from_gains(start, dtype))
        state = TunerState(0, 0, 0, u0, u0, math.inf, 0, None, [], [])
        if cfg.minmax is not None:
            state.pool = np.zeros((0, cfg.minmax.box.dim))
    total = sum(s.steps for s in cfg.stages)
    done_before = sum(s.steps for s in cfg.stages[: state.stage]) + state.stage_step
    bar = progress(total, done_before, quiet, "tune", unit="step")
    loop = cfg["loop"]
    try:
        while state.stage < len(cfg.stages):
            stage = cfg.stages[state.stage]
            n_steps = int(round(stage.duration / cfg["dt"]))
            train = plant_batch(cfg, "train", stage.duration)
            val = plant_batch(cfg, "validation", stage.duration)
            mm = cfg.minmax
            sim = SimSpec(
                cfg["controller"],
                cfg["dt"],
                n_steps,
                stage.transient,
                cfg["integrator"],
                train.noisy or (mm is not None and cfg.plants.may_be_noisy),
            )
            if mm is not None:
                box = mmx.stage_box(cfg, stage.duration)
                batch = mmx.pool_batch(cfg, state.pool, box, train)
            val_sim = dataclasses.replace(sim, noisy=val.noisy)
            opt, sched = make_optimizer(cfg, stage), _schedule(cfg, stage)
            u = placed(jnp.asarray(state.u, dtype))
            template = opt.init(u)
            if state.opt_leaves is None:
                opt_state = placed(template)
            else:
                treedef = jax.tree_util.tree_structure(template)
                opt_state = placed(jax.tree_util.tree_unflatten(
                    treedef, [jnp.asarray(a) for a in state.opt_leaves]
                ))  # fmt: skip

            def validate(u_: Any, val=val, val_sim=val_sim) -> float:
                costs = batch_cost(
                    space.to_gains(u_, base), val.scenarios, val.keys, sim=val_sim, loss=cfg.loss
                )
                return float(_aggregate(np.asarray(costs), cfg.loss.cvar_alpha))

            if state.stage_step == 0 and not math.isfinite(state.best_val):
                state.best_val, state.best_u, state.stale = validate(u), np.asarray(u), 0
            early = False
            while state.stage_step < stage.steps:
                t0 = time.perf_counter()
                searched = None
                if mm is not None and state.step % mm.every == 0:
                    new, rho = mmx.search(
                        cfg, space.to_gains(u, base), box, n_steps=n_steps,
                        transient=stage.transient, round_index=state.step // mm.every,
                    )  # fmt: skip
                    state.pool = mmx.push(state.pool, new, mm.pool)
                    batch = mmx.pool_batch(cfg, state.pool, box, train)
                    searched = float(rho[0]) if len(rho) else math.nan
                    state.searches.append(
                        {"step": state.step, "stage": state.stage, "worst_rho": searched,
                         "added": len(new), "rho": rho.tolist()}
                    )  # fmt: skip
                if mm is None:
                    loss, g, info = vg(
                        u,
                        base,
                        train.scenarios,
                        train.keys,
                        space=space,
                        loss=cfg.loss,
                        sim=sim,
                        grad=cfg.grad,
                    )
                else:
                    loss, g, info = vg(
                        u, base, batch[0], batch[1], space=space, loss=cfg.loss, sim=sim,
                        grad=cfg.grad, valid=batch[2],
                    )  # fmt: skip
                lr = float(sched(state.stage_step))
                u, opt_state, skipped = apply_update(opt, project, u, opt_state, g)
                state.stage_step += 1
                state.step += 1
                state.u = np.asarray(u)
                row = {
                    "step": state.step,
                    "stage": state.stage,
                    "loss": float(loss),
                    "grad_norm": float(info["grad_norm"]),
                    "skipped": int(skipped),
                    "masked": int(np.sum(info["masked"])),
                    "diverged": int(np.sum(info["diverged"])),
                    "learning_rate": lr,
                    "validation": math.nan,
                    "values": _values(space, u),
                }
                if mm is not None:
                    row["pool"] = len(state.pool)
                    row["search_rho"] = math.nan if searched is None else searched
                if (
                    state.stage_step % loop["validate_every"] == 0
                    or state.stage_step == stage.steps
                ):
                    v = validate(u)
                    row["validation"] = v
                    if v < state.best_val - loop["min_delta"] * abs(state.best_val):
                        state.best_val, state.best_u, state.stale = v, state.u, 0
                    else:
                        state.stale += 1
                        early = state.stale >= loop["patience"]
                row["wall_s"] = time.perf_counter() - t0
                state.history.append(row)
                state.opt_leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(opt_state)]
                bar.update(1)
                bar.set_postfix(
                    stage=state.stage,
                    loss=f"{row['loss']:.4g}",
                    gnorm=f"{row['grad_norm']:.3g}",
                    best=f"{state.best_val:.4g}",
                    skipped=sum(r["skipped"] for r in state.history),
                )
                in_a_row = _skipped_in_a_row(state.history, state.stage)
                if in_a_row > cfg["optimizer"]["max_consecutive_errors"]:
                    save_checkpoint(out, state, cfg.hash)
                    raise SkippedStepsError(_too_many_skipped(cfg, state, in_a_row, out), state)
                if early:
                    break
                if state.step % loop["checkpoint_every"] == 0:
                    save_checkpoint(out, state, cfg.hash)
            n_skipped = sum(r["skipped"] for r in state.history if r["stage"] == state.stage)
            state.stages.append(
                {
                    "stage": state.stage,
                    "duration": stage.duration,
                    "steps": state.stage_step,
                    "skipped": n_skipped,
                    "early_stop": early,
                    "best_validation": state.best_val,
                }
            )
            if not quiet:
                bar.write(
                    f"stage {state.stage + 1}/{len(cfg.stages)} ({stage.duration:g} s): best "
                    f"validation {state.best_val:.4g} after {state.stage_step} steps"
                    + (f", {n_skipped} skipped" if n_skipped else "")
                    + (" (early stop)" if early else "")
                )
            bar.update(stage.steps - state.stage_step)
            state.u = state.best_u
            state.stage += 1
            state.stage_step = 0
            state.best_val = math.inf
            state.opt_leaves = None
            save_checkpoint(out, state, cfg.hash)
    finally:
        bar.close()
    if state.history and all(r["skipped"] for r in state.history):
        raise SkippedStepsError(
            f"all {len(state.history)} steps were skipped: the gradient was not finite (NaN or "
            f"inf) at every step, so the gains never moved ({_last_step(state.history[-1])})",
            state,
        )
    return state


def _skipped_in_a_row(history: list[dict[str, Any]], stage: int) -> int:
    """How many of the last rows of `history`, all of stage `stage`, were skipped."""
    n = 0
    for r in reversed(history):
        if r["stage"] != stage or not r["skipped"]:
            break
        n += 1
    return n


def _last_step(row: dict[str, Any]) -> str:
    return (
        f"last step: loss {row['loss']:.4g}, gradient norm {row['grad_norm']:.3g}, "
        f"{row['masked']} plants masked, {row['diverged']} diverged"
    )


def _too_many_skipped(cfg: TuneConfig, state: TunerState, n: int, out: Path) -> str:
    m = cfg["optimizer"]["max_consecutive_errors"]
    return (
        f"{n} steps in a row were skipped (steps {state.step - n + 1} to {state.step}, stage "
        f"{state.stage + 1}): the gradient was not finite (NaN or inf), so the gains did not "
        f"move, and optimizer.max_consecutive_errors = {m} allows {m} in a row "
        f"({_last_step(state.history[-1])}); the run so far is in {out / CHECKPOINT}"
    )


def _values(space: Any, u: Any) -> list[float]:
    return np.concatenate([np.ravel(v) for v in space.values(u).values()]).tolist()


def _aggregate(costs: np.ndarray, alpha: float) -> float:
    """Mean, or CVaR at level alpha (mean of the worst ceil((1 - alpha) n))."""
    if alpha == 0:
        return float(np.mean(costs))
    k = max(1, math.ceil((1 - alpha) * costs.size))
    return float(np.mean(np.sort(costs)[-k:]))
