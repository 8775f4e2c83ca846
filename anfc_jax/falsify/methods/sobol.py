"""``sobol`` (seed id 1): a scrambled Sobol' sequence (`scipy.stats.qmc.Sobol`), a different
scrambling per trial."""

from __future__ import annotations

from anfc_jax.falsify.registry import Method, NoSettings, register
from anfc_jax.falsify.search import Trials, sobol


def run(t: Trials, s: NoSettings) -> None:
    """A scrambled Sobol' sequence."""
    t.forward([sobol(r, t.dim, t.budget) for r in t.rngs], "sobol")


METHOD = register(Method("sobol", seed_id=1, run=run))
