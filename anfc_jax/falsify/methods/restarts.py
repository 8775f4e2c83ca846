"""``ipop`` (seed id 6) and ``bipop`` (seed id 7): CMA-ES
(`anfc_jax.falsify.methods.cmaes.CMAES`) from the centre with step ``sigma`` and ``popsize``
candidates, restarted from a uniformly random point whenever a run stops making progress (step
size below 1e-3 of the cube, flat values, no improvement in 10 + 30 d / lambda generations, or
a condition number above 1e12). IPOP doubles the population at each restart (Auger and Hansen
2005); BIPOP (Hansen 2009) alternates such runs with short runs of a small population and a
small step, started whenever the large runs have used more evaluations than the small ones.
``cma = "pycma"`` runs each CMA-ES of these (and of ``portfolio``) with pycma (the ``cma``
package, optional: ``pip install 'anfc-jax[falsify]'``) and its stopping tests instead."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from anfc_jax.falsify.methods.cmaes import CMAES
from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, child_rng


class PyCMA:
    """pycma's ``CMAEvolutionStrategy`` (bounds [0, 1], seeded from `rng`) behind the ask/tell
    of `anfc_jax.falsify.methods.cmaes.CMAES`, with pycma's own stopping tests in `stopped`."""

    def __init__(self, mean: np.ndarray, sigma: float, popsize: int, rng: np.random.Generator
                 ) -> None:  # fmt: skip
        try:
            import cma
        except ImportError as e:  # pragma: no cover - the optional dependency
            raise ValueError(
                "config.falsify.cma = 'pycma' needs the cma package: pip install "
                "'anfc-jax[falsify]' (or pip install cma)"
            ) from e
        # its normal deviates from this trial's generator, not numpy's global one (which
        # pycma seeds and draws from by default)
        draw = child_rng(rng)
        opts = {"popsize": popsize, "bounds": [0, 1], "verbose": -9, "seed": np.nan,
                "randn": lambda *shape: draw.standard_normal(shape)}  # fmt: skip
        self.es = cma.CMAEvolutionStrategy(np.clip(mean, 0, 1), sigma, opts)
        self.lam = popsize
        self._x: np.ndarray | None = None

    def ask(self) -> np.ndarray:
        if self._x is None:
            self._x = np.clip(np.array(self.es.ask()), 0.0, 1.0)
        return self._x

    def tell(self, x: np.ndarray, f: np.ndarray) -> None:
        self.es.tell(list(x), list(np.asarray(f, float)))
        self._x = None

    def stopped(self) -> bool:
        return bool(self.es.stop())


class RestartCMA:
    """CMA-ES with IPOP or BIPOP restarts from uniformly random points of the cube.

    Args:
      d: dimension. rng: its random numbers. sigma0, popsize: the first run's step size and
        population. regime: "ipop" or "bipop". start: the first run's mean (default: a random
        point). backend: "numpy" (`anfc_jax.falsify.methods.cmaes.CMAES`) or "pycma" (`PyCMA`).
    """

    def __init__(self, d: int, rng: np.random.Generator, sigma0: float, popsize: int,
                 regime: str, start: np.ndarray | None = None, backend: str = "numpy"
                 ) -> None:  # fmt: skip
        self.backend = backend
        self.d, self.rng, self.sigma0, self.lam0, self.regime = d, rng, sigma0, popsize, regime
        self.lam_large = popsize
        self.used = {"large": 0, "small": 0}
        self.runs = 0
        self._start(self.rng.random(d) if start is None else np.asarray(start, float),
                    sigma0, popsize, "large")  # fmt: skip

    def _start(self, mean: np.ndarray, sigma: float, lam: int, kind: str) -> None:
        kind_es = PyCMA if self.backend == "pycma" else CMAES
        self.es = kind_es(mean, sigma, lam, child_rng(self.rng))
        self.kind, self.best, self.history = kind, math.inf, []
        self.runs += 1

    def _restart(self) -> None:
        if self.regime == "ipop":
            self.lam_large *= 2
            self._start(self.rng.random(self.d), self.sigma0, self.lam_large, "large")
            return
        # BIPOP: a large run when the large runs have used no more than the small ones
        if self.used["large"] <= self.used["small"]:
            self.lam_large *= 2
            self._start(self.rng.random(self.d), self.sigma0, self.lam_large, "large")
        else:
            w = self.rng.random()
            lam = max(2, int(self.lam0 * (self.lam_large / self.lam0) ** (w**2)))
            self._start(self.rng.random(self.d), self.sigma0 * 10 ** (-2 * w), lam, "small")

    def ask(self, room: int) -> np.ndarray:
        return self.es.ask()[: min(room, self.es.lam)]

    def _stop(self, f: np.ndarray) -> bool:
        es = self.es
        if isinstance(es, PyCMA):
            return es.stopped() or np.ptp(f) < 1e-12
        if es.sigma * es.D.max() < 1e-3 or np.ptp(f) < 1e-12:
            return True
        if es.D.max() / es.D.min() > 1e6:  # condition number of C above 1e12
            return True
        window = 10 + int(math.ceil(30 * self.d / es.lam))
        return len(self.history) > window and self.history[-window - 1] - self.best < 1e-9

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        self.used[self.kind] += len(u)
        if len(u) < self.es.lam:
            return
        self.es.tell(u, v)
        self.best = min(self.best, float(np.min(v)))
        self.history.append(self.best)
        if self._stop(v):
            self._restart()


@dataclasses.dataclass(frozen=True)
class RestartSettings:
    """``sigma``, ``popsize``: the first run's step size and population. ``cma``: "numpy"
    (`anfc_jax.falsify.methods.cmaes.CMAES`) or "pycma"."""

    sigma: float = setting(shared="sigma")
    popsize: int = setting(shared="popsize")
    cma: str = setting(shared="cma")


def _runner(regime: str) -> Callable[[Trials, RestartSettings], None]:
    def run(t: Trials, s: RestartSettings) -> None:
        d = t.dim
        t.drive([RestartCMA(d, r, s.sigma, s.popsize, regime, np.full(d, 0.5), s.cma)
                 for r in t.rngs], regime)  # fmt: skip

    run.__doc__ = f"CMA-ES from the centre with {regime.upper()} restarts."
    return run


IPOP = register(Method("ipop", seed_id=6, run=_runner("ipop"), settings=RestartSettings))
BIPOP = register(Method("bipop", seed_id=7, run=_runner("bipop"), settings=RestartSettings))
