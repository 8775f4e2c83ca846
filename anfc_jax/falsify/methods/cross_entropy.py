"""``cem`` (seed id 9): the cross-entropy method: a diagonal Gaussian law in the cube from its
centre, ``popsize`` points a generation, updated (smoothing 0.7) to the mean and spread of the
best ``elite`` fraction, or of every violating point when more violate; restarted from a
random mean once its spread collapses below 0.02."""

from __future__ import annotations

import dataclasses

import numpy as np

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials


class CrossEntropy:
    """The cross-entropy method with a diagonal Gaussian law in the unit cube (see module)."""

    def __init__(self, d: int, rng: np.random.Generator, n: int, elite: float) -> None:
        self.d, self.rng, self.n = d, rng, n
        self.n_elite = max(2, int(round(elite * n)))
        self.mean, self.std = np.full(d, 0.5), np.full(d, 0.3)

    def ask(self, room: int) -> np.ndarray:
        z = self.rng.standard_normal((self.n, self.d))
        return np.clip(self.mean + self.std * z, 0.0, 1.0)[:room]

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        if len(u) < self.n:
            return
        order = np.argsort(v, kind="stable")
        n_el = max(self.n_elite, int(np.sum(v < 0)))
        el = u[order[:n_el]]
        self.mean = 0.3 * self.mean + 0.7 * el.mean(0)
        self.std = 0.3 * self.std + 0.7 * el.std(0)
        if self.std.max() < 0.02:
            self.mean, self.std = self.rng.random(self.d), np.full(self.d, 0.3)


@dataclasses.dataclass(frozen=True)
class CrossEntropySettings:
    """``popsize``: points per generation. ``elite``: the fraction that updates the law."""

    popsize: int = setting(shared="popsize")
    elite: float = setting(shared="elite")


def run(t: Trials, s: CrossEntropySettings) -> None:
    """The cross-entropy method from the centre of the cube."""
    t.drive([CrossEntropy(t.dim, r, s.popsize, s.elite) for r in t.rngs], "cem")


METHOD = register(Method("cem", seed_id=9, run=run, settings=CrossEntropySettings))
