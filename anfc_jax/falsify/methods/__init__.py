"""The package's search methods, one module each; importing this package registers them all
(`anfc_jax.falsify.registry`).

- ``random`` (seed id 0, `anfc_jax.falsify.methods.random`): no settings.
- ``sobol`` (1, `anfc_jax.falsify.methods.sobol`): no settings.
- ``cmaes`` (2, `anfc_jax.falsify.methods.cmaes`): sigma, popsize.
- ``gradient`` (3, `anfc_jax.falsify.methods.gradient`): screen, starts, learning_rate.
- ``hybrid`` (4, `anfc_jax.falsify.methods.hybrid`): screen, hybrid_sigma, popsize.
- ``vertex`` (5, `anfc_jax.falsify.methods.vertex`): vertices.
- ``ipop``, ``bipop`` (6, 7, `anfc_jax.falsify.methods.restarts`): sigma, popsize, cma.
- ``multistart`` (8, `anfc_jax.falsify.methods.multistart`): screen, starts, learning_rate,
  restart_steps.
- ``cem`` (9, `anfc_jax.falsify.methods.cross_entropy`): popsize, elite.
- ``subset`` (10, `anfc_jax.falsify.methods.subset`): subset_n, subset_p0.
- ``surrogate`` (11, `anfc_jax.falsify.methods.surrogate`): screen, pool, kappa.
- ``portfolio`` (12, `anfc_jax.falsify.methods.portfolio`, the default): vertices, pool,
  kappa, popsize, cma.

The settings are the ``[falsify]`` keys each reads (`anfc_jax.falsify.registry.SHARED`), or
the method's own table ``[falsify.NAME]`` by its settings' field names.

What a search minimises is rho of `anfc_jax.falsify.objective`: its divergence proximity
log(tau_runaway / peak torque) falls as the peak torque grows towards the runaway limit, so a
plant that approaches divergence scores lower before it diverges. `METHODS` are the first five
(general-purpose searches), `RARE_METHODS` those for rare and deceptive failures: a rare failure
region (say 0.1% of the box) that lies away from the smallest margin of the plants that work
defeats both sampling (a few hundred samples rarely land in it) and local search on the margin
(it converges on the working plants' minimum).
"""

from anfc_jax.falsify.methods import (  # noqa: F401 (importing a method registers it)
    cmaes,
    cross_entropy,
    gradient,
    hybrid,
    multistart,
    portfolio,
    random,
    restarts,
    sobol,
    subset,
    surrogate,
    vertex,
)
from anfc_jax.falsify.methods.cmaes import CMAES
from anfc_jax.falsify.search import TrialLog, run_trials

METHODS = ("random", "sobol", "cmaes", "gradient", "hybrid")
RARE_METHODS = ("vertex", "ipop", "bipop", "multistart", "cem", "subset", "surrogate", "portfolio")
ALL_METHODS = METHODS + RARE_METHODS
DEFAULT_METHODS = ("portfolio",)

__all__ = [
    "ALL_METHODS",
    "CMAES",
    "DEFAULT_METHODS",
    "METHODS",
    "RARE_METHODS",
    "TrialLog",
    "run_trials",
]
