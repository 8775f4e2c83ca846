"""``hybrid`` (seed id 4): the Sobol' screen of ``screen`` points, then CMA-ES
(`anfc_jax.falsify.methods.cmaes.CMAES`) from its best point with step ``hybrid_sigma`` and
``popsize`` candidates a generation."""

from __future__ import annotations

import dataclasses

import numpy as np

from anfc_jax.falsify.methods.cmaes import CMAES, cmaes_rounds
from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, screen


@dataclasses.dataclass(frozen=True)
class HybridSettings:
    """``screen``: the screen's size. ``sigma`` (the ``[falsify]`` key ``hybrid_sigma``): the
    CMA-ES step around the screen's best point. ``popsize``: candidates per generation."""

    screen: int = setting(shared="screen")
    sigma: float = setting(shared="hybrid_sigma")
    popsize: int = setting(shared="popsize")


def run(t: Trials, s: HybridSettings) -> None:
    """A Sobol' screen, then CMA-ES from its best point."""
    screened = screen(t, s.screen)
    es = [
        CMAES(u[np.argmin(v)], s.sigma, s.popsize, r)
        for (u, v), r in zip(screened, t.rngs, strict=True)
    ]
    cmaes_rounds(t.ev, t.logs, es, t.budget)


METHOD = register(Method("hybrid", seed_id=4, run=run, settings=HybridSettings))
