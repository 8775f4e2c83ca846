"""``portfolio`` (seed id 12, the default): the vertex and face screen
(`anfc_jax.falsify.methods.vertex`, at most ``vertices`` + 2d plants), then rounds that each
ask 16 plants of the surrogate (`anfc_jax.falsify.methods.surrogate`, ``pool`` and ``kappa``)
and one generation of BIPOP-CMA-ES (`anfc_jax.falsify.methods.restarts`: max(4, ``popsize`` /
4) candidates, started at the screen's best plant with step 0.2, ``cma``), over one shared log.
The surrogate's share is what finds failures inside the box (benchmarks/FALSIFY.md: 12 + 8 a
round falsified 54% of the trials at 300 on ``rare_interior``, 16 + 4 68%); the CMA-ES refines
the worst plant found.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anfc_jax.falsify.methods.restarts import RestartCMA
from anfc_jax.falsify.methods.surrogate import Surrogate, memory
from anfc_jax.falsify.methods.vertex import vertex_sequence
from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, child_rng


@dataclasses.dataclass(frozen=True)
class PortfolioSettings:
    """``vertices``: the screen's corners. ``pool``, ``kappa``: the surrogate's. ``popsize``:
    four times the CMA-ES population. ``cma``: its implementation."""

    vertices: int = setting(shared="vertices")
    pool: int = setting(shared="pool")
    kappa: float = setting(shared="kappa")
    popsize: int = setting(shared="popsize")
    cma: str = setting(shared="cma")


class Portfolio:
    """The default schedule (see module): vertex and face screen, then rounds of 16 surrogate
    points and one 4-candidate BIPOP-CMA-ES generation over a shared log."""

    def __init__(self, d: int, rng: np.random.Generator, s: PortfolioSettings) -> None:
        self.d, self.s = d, s
        self.screen = vertex_sequence(d, child_rng(rng), s.vertices)
        self.pos = 0
        self.surrogate = Surrogate(d, child_rng(rng), s.pool, s.kappa, q=16)
        self.cma_rng = child_rng(rng)
        self.cma: RestartCMA | None = None
        self.n_sur = 0

    def ask(self, room: int) -> np.ndarray:
        if self.pos < len(self.screen):
            out = self.screen[self.pos : self.pos + min(room, 32)]
            self.pos += len(out)
            self.n_sur = 0
            return out
        if self.cma is None:
            start = self.surrogate.u[int(np.argmin(self.surrogate.v))]
            lam = max(4, self.s.popsize // 4)
            self.cma = RestartCMA(self.d, self.cma_rng, 0.2, lam, "bipop", start, self.s.cma)
        sur = self.surrogate.ask(room)
        self.n_sur = len(sur)
        return np.concatenate([sur, self.cma.ask(room - len(sur))])

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        self.surrogate.observe(u, v)
        if self.cma is not None and len(u) > self.n_sur:
            self.cma.tell(u[self.n_sur :], v[self.n_sur :])


def run(t: Trials, s: PortfolioSettings) -> None:
    """Vertex and face screen, then surrogate and BIPOP-CMA-ES rounds."""
    t.drive([Portfolio(t.dim, r, s) for r in t.rngs], "portfolio")


METHOD = register(
    Method(
        "portfolio",
        seed_id=12,
        run=run,
        settings=PortfolioSettings,
        memory=lambda s, budget, dim: memory(s.pool, budget, dim),
    )
)
