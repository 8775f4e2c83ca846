"""``gradient`` (seed id 3): a Sobol' screen of ``screen`` points, then projected gradient
descent on rho (Adam, `optax.adam` with step ``learning_rate``, clipped to the cube) from the
``starts`` best screen points, all chains in one value-and-grad call per step; black-box fields
(`anfc_jax.falsify.box.BLACK_BOX_FIELDS`) keep their screen value."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import optax

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, screen, split


@dataclasses.dataclass(frozen=True)
class GradientSettings:
    """``screen``: the screen's size. ``starts``: chains from its best points.
    ``learning_rate``: the Adam step in unit-cube coordinates."""

    screen: int = setting(shared="screen")
    starts: int = setting(shared="starts")
    learning_rate: float = setting(shared="learning_rate")

    def check(self, key: Callable[[str], str]) -> None:
        if self.starts > self.screen:
            raise ValueError(
                f"{key('starts')} = {self.starts} must not exceed {key('screen')} = "
                f"{self.screen} (the chains start from the best screen points)"
            )


def run(t: Trials, s: GradientSettings) -> None:
    """A Sobol' screen, then projected Adam descent on rho from its best points."""
    ev, logs = t.ev, t.logs
    screened = screen(t, s.screen)
    k, d = s.starts, t.dim
    starts = np.concatenate([u[np.argsort(v, kind="stable")[:k]] for u, v in screened])
    mask = ev.box.gradient_mask.astype(float)
    opt = optax.adam(s.learning_rate)
    u = starts.copy()
    state = opt.init(u)
    g_cost = t.grad_cost
    while all(t.room(log, g_cost) >= k for log in logs):
        rho, g, m = ev.value_and_grad(u)
        for i, (log, r, mm) in enumerate(zip(logs, split(rho, [k] * len(logs)),
                                             split(m, [k] * len(logs)), strict=True)):  # fmt: skip
            log.add(u[i * k : (i + 1) * k], r, mm, "gradient", g_cost)
        # a gradient near a divergence can exceed float32 (Adam squares it): bound it
        updates, state = opt.update(np.clip(g, -1e18, 1e18) * mask, state, u)
        # applied in float64 on the host, black-box coordinates exactly unchanged
        u = np.clip(u + np.asarray(updates, np.float64) * mask, 0.0, 1.0)
    # the last step's points were never evaluated: spend what is left on them
    asks = [u[i * k : (i + 1) * k] if t.room(log) >= k else np.zeros((0, d))
            for i, log in enumerate(logs)]  # fmt: skip
    t.forward(asks, "gradient_end")


METHOD = register(Method("gradient", seed_id=3, run=run, settings=GradientSettings))
