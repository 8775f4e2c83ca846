"""``surrogate`` (seed id 11): an acquisition over the evaluation log: a Nadaraya-Watson
(Gaussian kernel) estimate of rho, minus ``kappa`` times an uncertainty that grows with the
distance to the nearest evaluated plant, minimised over ``pool`` random points and
perturbations of the best ones; 16 points a round, chosen greedily so that each counts as
evaluated for the next, after a Sobol' screen of ``screen`` points. Plain NumPy: no
scikit-learn or GP library in the environment.

Its memory grows with ``pool`` times the evaluations logged (distances and weights of every
candidate to every evaluated plant, a few float64 arrays of pool x evaluations): `memory`
estimates it, and a config whose estimate exceeds
`anfc_jax.falsify.registry.memory_limit` is refused.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, sobol


class Surrogate:
    """Acquisition over an evaluation log (see module): Nadaraya-Watson mean minus kappa times a
    distance-based uncertainty, over random and local candidates, `q` points a round."""

    def __init__(self, d: int, rng: np.random.Generator, pool: int, kappa: float, q: int = 16,
                 bandwidth: float = 0.15) -> None:  # fmt: skip
        self.d, self.rng, self.pool, self.kappa, self.q, self.h = d, rng, pool, kappa, q, bandwidth
        self.u = np.zeros((0, d))
        self.v = np.zeros(0)

    def observe(self, u: np.ndarray, v: np.ndarray) -> None:
        self.u = np.concatenate([self.u, u])
        self.v = np.concatenate([self.v, v])

    def ask(self, room: int) -> np.ndarray:
        n_ask = min(self.q, room)
        if len(self.u) < 2:
            return self.rng.random((n_ask, self.d))
        # clipped values: a violation counts as a violation, however deep
        v = np.clip(self.v, -1.0, None)
        best = self.u[np.argsort(v, kind="stable")[:4]]
        local = best[self.rng.integers(0, len(best), self.pool // 4)]
        local = np.clip(local + 0.05 * self.rng.standard_normal(local.shape), 0.0, 1.0)
        cand = np.concatenate([self.rng.random((self.pool - len(local), self.d)), local])
        d2 = np.maximum(  # squared distances (pool, n)
            (cand**2).sum(1)[:, None] + (self.u**2).sum(1)[None, :] - 2 * cand @ self.u.T, 0.0
        )
        w = np.exp(-(d2 - d2.min(1, keepdims=True)) / (2 * self.h**2))
        mu = (w * v).sum(1) / w.sum(1)
        spread = max(float(v.std()), 1e-6)
        near = d2.min(1)
        out = []
        for _ in range(n_ask):
            unc = spread * (1 - np.exp(-near / (2 * self.h**2)))
            j = int(np.argmin(mu - self.kappa * unc))
            out.append(cand[j])
            near = np.minimum(near, ((cand - cand[j]) ** 2).sum(-1))
        return np.array(out)

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        self.observe(u, v)


@dataclasses.dataclass(frozen=True)
class SurrogateSettings:
    """``screen``: the first Sobol' screen. ``pool``: candidate points per acquisition.
    ``kappa``: the exploration weight."""

    screen: int = setting(shared="screen")
    pool: int = setting(shared="pool")
    kappa: float = setting(shared="kappa")


def memory(pool: int, budget: int, dim: int) -> tuple[float, str]:
    """The peak bytes of `Surrogate.ask` over a trial of `budget` evaluations: four float64
    arrays of pool x evaluations (distances, weights and their temporaries) and three of
    pool x dim; and what they are, for a message."""
    n = 8.0 * pool * (4 * budget + 3 * dim)
    return n, (f"pool = {pool} candidates against up to {budget} evaluated plants "
               f"(4 x 8 bytes x pool x budget)")  # fmt: skip


def run(t: Trials, s: SurrogateSettings) -> None:
    """A Sobol' screen of `screen` points, then surrogate acquisition rounds."""
    agents = [Surrogate(t.dim, r, s.pool, s.kappa) for r in t.rngs]
    asks = [sobol(r, t.dim, min(s.screen, t.budget)) for r in t.rngs]
    for a, u, v in zip(agents, asks, t.forward(asks, "screen"), strict=True):
        a.observe(u, v)
    t.drive(agents, "surrogate")


METHOD = register(
    Method(
        "surrogate",
        seed_id=11,
        run=run,
        settings=SurrogateSettings,
        memory=lambda s, budget, dim: memory(s.pool, budget, dim),
    )
)
