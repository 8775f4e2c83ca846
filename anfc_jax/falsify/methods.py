"""Search methods on equal budgets, each run for a group of trials in lockstep.

A budget counts simulation-equivalents: one forward rollout of one plant costs 1, one
value-and-grad costs ``grad_cost`` (its measured time over a forward's). Every method is an
anytime algorithm whose schedule does not depend on the budget (the budget only stops it), so a
run at budget B is the prefix, up to B, of a run at any larger budget.

- ``random``: points drawn uniformly in the box.
- ``sobol``: a scrambled Sobol' sequence (`scipy.stats.qmc.Sobol`), a different scrambling
  per trial.
- ``cmaes``: CMA-ES (Hansen's (mu/mu_w, lambda) with cumulative step-size adaptation) in the
  unit cube, from the centre with step ``sigma``; candidates are clipped to the cube.
- ``gradient``: a Sobol' screen of ``screen`` points, then projected gradient descent on rho
  (Adam, `optax.adam`, clipped to the cube) from the ``starts`` best screen points, all chains
  in one value-and-grad call per step; black-box fields (`anfc_jax.falsify.box.
  BLACK_BOX_FIELDS`) keep their screen value.
- ``hybrid``: the same screen, then CMA-ES from its best point with step ``hybrid_sigma``.

The trials of a group run in lockstep: at every round each trial proposes its candidates and
all of them go to the evaluator in one compiled call. Trial t of method m draws its random
numbers from ``numpy.random.SeedSequence([seed, t, index of m in METHODS])``, so it is the same
whatever group it runs in. The methods for rare and deceptive failures (vertex screening,
restarted CMA-ES, multi-start gradient, cross-entropy, subset simulation, a surrogate and the
default portfolio) are in `anfc_jax.falsify.rare`.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import optax
from scipy.stats import qmc

from anfc_jax.falsify.config import ALL_METHODS, SearchSettings
from anfc_jax.falsify.evaluate import Evaluator


@dataclasses.dataclass
class TrialLog:
    """Every evaluation of one trial, in order: points, values, metrics, phase, cost."""

    trial: int
    u: list[np.ndarray] = dataclasses.field(default_factory=list)
    rho: list[np.ndarray] = dataclasses.field(default_factory=list)
    metrics: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    phase: list[np.ndarray] = dataclasses.field(default_factory=list)
    cost: list[np.ndarray] = dataclasses.field(default_factory=list)

    @property
    def used(self) -> float:
        """Simulation-equivalents spent so far."""
        return float(sum(c.sum() for c in self.cost))

    def add(self, u: np.ndarray, rho: np.ndarray, m: dict[str, np.ndarray], phase: str,
            cost: float) -> None:  # fmt: skip
        n = len(u)
        self.u.append(np.asarray(u, float))
        self.rho.append(np.asarray(rho, float))
        self.metrics.append(m)
        self.phase.append(np.full(n, phase))
        self.cost.append(np.full(n, float(cost)))


def trial_rng(seed: int, trial: int, method: str) -> np.random.Generator:
    """The random generator of trial `trial` of `method`."""
    return np.random.default_rng(np.random.SeedSequence([seed, trial, ALL_METHODS.index(method)]))


def _split(values: Any, sizes: list[int]) -> list[Any]:
    cuts = np.cumsum(sizes)[:-1]
    if isinstance(values, dict):
        parts = {k: np.split(np.asarray(v), cuts) for k, v in values.items()}
        return [{k: parts[k][i] for k in values} for i in range(len(sizes))]
    return np.split(np.asarray(values), cuts)


def _forward_round(ev: Evaluator, logs: list[TrialLog], asks: list[np.ndarray], phase: str
                   ) -> list[np.ndarray]:  # fmt: skip
    """Evaluate every trial's candidates in one call; log them; return each trial's rho."""
    sizes = [len(a) for a in asks]
    if sum(sizes) == 0:
        return [np.zeros(0) for _ in asks]
    rho, m = ev.forward(np.concatenate([a.reshape(-1, ev.box.dim) for a in asks]))
    out = []
    for log, a, r, mm in zip(logs, asks, _split(rho, sizes), _split(m, sizes), strict=True):
        if len(a):
            log.add(a, r, mm, phase, 1.0)
        out.append(r)
    return out


def _room(log: TrialLog, budget: int, cost: float) -> int:
    """How many evaluations of this cost still fit in the trial's budget."""
    return int(np.floor((budget - log.used) / cost + 1e-9))


def _sobol(rng: np.random.Generator, d: int, n: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # balance at powers of two only: fine for a search
        return qmc.Sobol(d, scramble=True, seed=rng).random(n) if n else np.zeros((0, d))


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


def _cmaes_rounds(ev: Evaluator, logs: list[TrialLog], es: list[CMAES], budget: int) -> None:
    while True:
        asks = []
        for log, e in zip(logs, es, strict=True):
            n = min(e.lam, _room(log, budget, 1.0))
            asks.append(e.ask()[:n] if n > 0 else np.zeros((0, ev.box.dim)))
        if not any(len(a) for a in asks):
            return
        values = _forward_round(ev, logs, asks, "cmaes")
        for e, a, v in zip(es, asks, values, strict=True):
            if len(a) == e.lam:
                e.tell(a, v)


def _screen(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
            s: SearchSettings, budget: int) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    asks = [_sobol(r, ev.box.dim, min(s.screen, budget)) for r in rngs]
    values = _forward_round(ev, logs, asks, "screen")
    return list(zip(asks, values, strict=True))


def run_random(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
               s: SearchSettings, budget: int) -> None:  # fmt: skip
    """Uniform random points in the box."""
    _forward_round(ev, logs, [r.random((budget, ev.box.dim)) for r in rngs], "random")


def run_sobol(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
              s: SearchSettings, budget: int) -> None:  # fmt: skip
    """A scrambled Sobol' sequence."""
    _forward_round(ev, logs, [_sobol(r, ev.box.dim, budget) for r in rngs], "sobol")


def run_cmaes(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
              s: SearchSettings, budget: int) -> None:  # fmt: skip
    """CMA-ES from the centre of the cube."""
    es = [CMAES(np.full(ev.box.dim, 0.5), s.sigma, s.popsize, r) for r in rngs]
    _cmaes_rounds(ev, logs, es, budget)


def run_hybrid(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
               s: SearchSettings, budget: int) -> None:  # fmt: skip
    """A Sobol' screen, then CMA-ES from its best point."""
    screened = _screen(ev, logs, rngs, s, budget)
    es = [
        CMAES(u[np.argmin(v)], s.hybrid_sigma, s.popsize, r)
        for (u, v), r in zip(screened, rngs, strict=True)
    ]
    _cmaes_rounds(ev, logs, es, budget)


def run_gradient(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
                 s: SearchSettings, budget: int) -> None:  # fmt: skip
    """A Sobol' screen, then projected Adam descent on rho from its best points."""
    screened = _screen(ev, logs, rngs, s, budget)
    k, d = s.starts, ev.box.dim
    starts = np.concatenate([u[np.argsort(v, kind="stable")[:k]] for u, v in screened])
    mask = ev.box.gradient_mask.astype(float)
    opt = optax.adam(s.learning_rate)
    u = starts.copy()
    state = opt.init(u)
    g_cost = s.grad_cost
    while all(_room(log, budget, g_cost) >= k for log in logs):
        rho, g, m = ev.value_and_grad(u)
        for i, (log, r, mm) in enumerate(zip(logs, _split(rho, [k] * len(logs)),
                                             _split(m, [k] * len(logs)), strict=True)):  # fmt: skip
            log.add(u[i * k : (i + 1) * k], r, mm, "gradient", g_cost)
        # a gradient near a divergence can exceed float32 (Adam squares it): bound it
        updates, state = opt.update(np.clip(g, -1e18, 1e18) * mask, state, u)
        # applied in float64 on the host, black-box coordinates exactly unchanged
        u = np.clip(u + np.asarray(updates, np.float64) * mask, 0.0, 1.0)
    # the last step's points were never evaluated: spend what is left on them
    asks = [u[i * k : (i + 1) * k] if _room(log, budget, 1.0) >= k else np.zeros((0, d))
            for i, log in enumerate(logs)]  # fmt: skip
    _forward_round(ev, logs, asks, "gradient_end")


RUNNERS: dict[str, Callable[..., None]] = {
    "random": run_random,
    "sobol": run_sobol,
    "cmaes": run_cmaes,
    "gradient": run_gradient,
    "hybrid": run_hybrid,
}


def run_trials(ev: Evaluator, method: str, trials: list[int], s: SearchSettings, budget: int
               ) -> list[TrialLog]:  # fmt: skip
    """Run `trials` of `method` in lockstep on budget simulation-equivalents each."""
    from anfc_jax.falsify.rare import RARE_RUNNERS  # it builds on this module

    logs = [TrialLog(t) for t in trials]
    rngs = [trial_rng(s.seed, t, method) for t in trials]
    {**RUNNERS, **RARE_RUNNERS}[method](ev, logs, rngs, s, budget)
    return logs
