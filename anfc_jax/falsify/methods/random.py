"""``random`` (seed id 0): points drawn uniformly in the box."""

from __future__ import annotations

from anfc_jax.falsify.registry import Method, NoSettings, register
from anfc_jax.falsify.search import Trials


def run(t: Trials, s: NoSettings) -> None:
    """Uniform random points in the box."""
    t.forward([r.random((t.budget, t.dim)) for r in t.rngs], "random")


METHOD = register(Method("random", seed_id=0, run=run))
