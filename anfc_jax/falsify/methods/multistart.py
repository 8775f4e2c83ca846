"""``multistart`` (seed id 8): the projected-gradient method restarted: a fresh Sobol' screen
of ``screen`` points, ``restart_steps`` Adam steps (step ``learning_rate``) of ``starts``
chains from its best points, repeated."""

from __future__ import annotations

import dataclasses

import numpy as np
import optax

from anfc_jax.falsify.methods.gradient import GradientSettings
from anfc_jax.falsify.methods.vertex import ScreenSequence
from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, forward_round, room, split


@dataclasses.dataclass(frozen=True)
class MultistartSettings(GradientSettings):
    """``screen``, ``starts``, ``learning_rate`` and their check: as for ``gradient``.
    ``restart_steps``: Adam steps per chain before a fresh screen."""

    restart_steps: int = setting(shared="restart_steps")


def run(t: Trials, s: MultistartSettings) -> None:
    """Cycles of a fresh Sobol' screen and `restart_steps` Adam steps from its best points."""
    ev, logs, rngs, budget = t.ev, t.logs, t.rngs, t.budget
    k, d, g_cost = s.starts, ev.box.dim, t.grad_cost
    mask = ev.box.gradient_mask.astype(float)
    opt = optax.adam(s.learning_rate)
    seqs = [ScreenSequence(np.zeros((0, d)), d, r) for r in rngs]
    while True:
        asks = [q.ask(min(s.screen, room(log, budget, 1.0)))
                for q, log in zip(seqs, logs, strict=True)]  # fmt: skip
        if not any(len(a) for a in asks):
            return
        values = forward_round(ev, logs, asks, "screen")
        live = [i for i, a in enumerate(asks) if len(a) >= k]
        u = np.concatenate([asks[i][np.argsort(values[i], kind="stable")[:k]] for i in live])
        state = opt.init(u)
        for _ in range(s.restart_steps):
            if not live or any(room(logs[i], budget, g_cost) < k for i in live):
                return  # the end (so that a run at a smaller budget is a prefix of this one)
            rho, g, m = ev.value_and_grad(u)
            parts = zip(live, split(rho, [k] * len(live)), split(m, [k] * len(live)), strict=True)
            for j, (i, r, mm) in enumerate(parts):
                logs[i].add(u[j * k : (j + 1) * k], r, mm, "gradient", g_cost)
            updates, state = opt.update(np.clip(g, -1e18, 1e18) * mask, state, u)
            u = np.clip(u + np.asarray(updates, np.float64) * mask, 0.0, 1.0)


METHOD = register(Method("multistart", seed_id=8, run=run, settings=MultistartSettings))
