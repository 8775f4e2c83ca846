"""``cmaes`` (seed id 2): CMA-ES (Hansen's (mu/mu_w, lambda) with cumulative step-size
adaptation) in the unit cube, from the centre with step ``sigma``, ``popsize`` candidates a
generation; candidates are clipped to the cube. `CMAES` is the ask/tell implementation the
other CMA-ES methods (hybrid, ipop, bipop, portfolio) build on."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import TrialLog, Trials, forward_round, room


class CMAES:
    """A compact CMA-ES on numpy (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016),
    ask/tell on an explicit state, minimising; the search space is the unit cube."""

    def __init__(self, mean: np.ndarray, sigma: float, popsize: int, rng: np.random.Generator
                 ) -> None:  # fmt: skip
        n = len(mean)
        self.n, self.lam, self.rng = n, popsize, rng
        self.mean, self.sigma = np.array(mean, float), float(sigma)
        self.mu = popsize // 2
        w = np.log(self.mu + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.w = w / w.sum()
        self.mueff = 1.0 / np.sum(self.w**2)
        self.cc = (4 + self.mueff / n) / (n + 4 + 2 * self.mueff / n)
        self.cs = (self.mueff + 2) / (n + self.mueff + 5)
        self.c1 = 2 / ((n + 1.3) ** 2 + self.mueff)
        self.cmu = min(
            1 - self.c1, 2 * (self.mueff - 2 + 1 / self.mueff) / ((n + 2) ** 2 + self.mueff)
        )
        self.damps = 1 + 2 * max(0.0, np.sqrt((self.mueff - 1) / (n + 1)) - 1) + self.cs
        self.chi_n = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        self.pc, self.ps = np.zeros(n), np.zeros(n)
        self.B, self.D, self.C = np.eye(n), np.ones(n), np.eye(n)
        self.gen = 0

    def ask(self) -> np.ndarray:
        """popsize candidates (popsize, n), clipped to the unit cube."""
        z = self.rng.standard_normal((self.lam, self.n))
        return np.clip(self.mean + self.sigma * (z * self.D) @ self.B.T, 0.0, 1.0)

    def tell(self, x: np.ndarray, f: np.ndarray) -> None:
        """Update from the candidates x (popsize, n) and their values f (lower is better)."""
        best = np.argsort(f, kind="stable")[: self.mu]
        y = (x[best] - self.mean) / self.sigma
        y_w = self.w @ y
        self.mean = self.mean + self.sigma * y_w
        inv_sqrt_c = self.B @ np.diag(1 / self.D) @ self.B.T
        self.ps = (1 - self.cs) * self.ps + np.sqrt(self.cs * (2 - self.cs) * self.mueff) * (
            inv_sqrt_c @ y_w
        )
        self.gen += 1
        norm_ps = np.linalg.norm(self.ps) / np.sqrt(1 - (1 - self.cs) ** (2 * self.gen))
        h = float(norm_ps / self.chi_n < 1.4 + 2 / (self.n + 1))
        self.pc = (1 - self.cc) * self.pc + h * np.sqrt(self.cc * (2 - self.cc) * self.mueff) * y_w
        rank_mu = (self.w[:, None] * y).T @ y
        self.C = (
            (1 - self.c1 - self.cmu) * self.C
            + self.c1 * (np.outer(self.pc, self.pc) + (1 - h) * self.cc * (2 - self.cc) * self.C)
            + self.cmu * rank_mu
        )
        self.sigma = min(
            1.0,
            self.sigma
            * np.exp((self.cs / self.damps) * (np.linalg.norm(self.ps) / self.chi_n - 1)),
        )
        self.C = (self.C + self.C.T) / 2
        d2, self.B = np.linalg.eigh(self.C)
        self.D = np.sqrt(np.maximum(d2, 1e-20))


def cmaes_rounds(ev: Any, logs: list[TrialLog], es: list[CMAES], budget: int) -> None:
    """Generations of every trial's CMA-ES in lockstep until the budgets are spent (a cut
    generation is evaluated but not told)."""
    while True:
        asks = []
        for log, e in zip(logs, es, strict=True):
            n = min(e.lam, room(log, budget, 1.0))
            asks.append(e.ask()[:n] if n > 0 else np.zeros((0, ev.box.dim)))
        if not any(len(a) for a in asks):
            return
        values = forward_round(ev, logs, asks, "cmaes")
        for e, a, v in zip(es, asks, values, strict=True):
            if len(a) == e.lam:
                e.tell(a, v)


@dataclasses.dataclass(frozen=True)
class CMAESSettings:
    """``sigma``: the initial step size (unit cube). ``popsize``: candidates per generation."""

    sigma: float = setting(shared="sigma")
    popsize: int = setting(shared="popsize")


def run(t: Trials, s: CMAESSettings) -> None:
    """CMA-ES from the centre of the cube."""
    es = [CMAES(np.full(t.dim, 0.5), s.sigma, s.popsize, r) for r in t.rngs]
    cmaes_rounds(t.ev, t.logs, es, t.budget)


METHOD = register(Method("cmaes", seed_id=2, run=run, settings=CMAESSettings))
