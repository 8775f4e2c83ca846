"""``vertex`` (seed id 5): box-vertex and face screening, as S-TaLiRo's and Breach's corner
sampling: up to ``vertices`` corners of the box in a seeded random order (all 2^d when
2^d <= ``vertices``), then the 2d face centres, then a scrambled Sobol' sequence. Effects that
grow monotonically with a factor put failures at corners, which a few dozen plants cover."""

from __future__ import annotations

import dataclasses

import numpy as np

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials, child_rng, sobol


def vertex_sequence(d: int, rng: np.random.Generator, vertices: int) -> np.ndarray:
    """The screen of ``vertex``: up to `vertices` box corners in random order (all 2^d if they
    fit), then the 2d face centres in random order, as points (n, d) of the unit cube."""
    n_corners = 2**d if d < 62 else None
    if n_corners is not None and n_corners <= vertices:
        idx = rng.permutation(n_corners)
        corners = ((idx[:, None] >> np.arange(d)) & 1).astype(float)
    else:
        bits = rng.integers(0, 2, (vertices, d)).astype(float)
        corners = np.unique(bits, axis=0)
        corners = corners[rng.permutation(len(corners))]
    faces = np.full((2 * d, d), 0.5)
    faces[np.arange(2 * d), np.repeat(np.arange(d), 2)] = np.tile([0.0, 1.0], d)
    return np.concatenate([corners, faces[rng.permutation(2 * d)]])


class ScreenSequence:
    """A fixed sequence of points (a screen), then a scrambled Sobol' sequence, in order."""

    def __init__(self, head: np.ndarray, d: int, rng: np.random.Generator) -> None:
        self.head, self.d, self.rng, self.pos = head, d, rng, 0
        self.tail: np.ndarray = np.zeros((0, d))

    def ask(self, n: int) -> np.ndarray:
        while self.pos + n > len(self.head) + len(self.tail):
            self.tail = np.concatenate([self.tail, sobol(self.rng, self.d, 1024)])
        both = np.concatenate([self.head, self.tail])
        out = both[self.pos : self.pos + n]
        self.pos += len(out)
        return out

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        pass


@dataclasses.dataclass(frozen=True)
class VertexSettings:
    """``vertices``: at most this many box corners first."""

    vertices: int = setting(shared="vertices")


def run(t: Trials, s: VertexSettings) -> None:
    """Box vertices, then face centres, then a Sobol' sequence."""
    d = t.dim
    t.drive([ScreenSequence(vertex_sequence(d, r, s.vertices), d, child_rng(r)) for r in t.rngs],
            "vertex")  # fmt: skip


METHOD = register(Method("vertex", seed_id=5, run=run, settings=VertexSettings))
