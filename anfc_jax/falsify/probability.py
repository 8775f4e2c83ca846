"""The failure probability of a falsification config's box, by subset simulation on rho.

Plants are drawn as the box's search scale says (uniform, or log-uniform for ``loguniform``
entries); `failure_probability` runs `anfc_jax.falsify.methods.subset.subset_simulation` on
the spec margin rho of the config's evaluator (failure: rho < 0). Where no run finds a failure
the answer is a one-sided Clopper-Pearson bound on the first level's plants ("0 of N failed;
failure rate < X at 95%"), not an interval around 0 (`describe`). ``anfc falsify --probability``
runs it and writes ``probability.json``.
"""

from __future__ import annotations

from typing import Any

from anfc_jax.falsify.config import FalsifyConfig, load_config
from anfc_jax.falsify.methods.subset import check_subset, subset_simulation
from anfc_jax.falsify.run import make_evaluator


def failure_probability(config: Any, *, n: int = 1000, p0: float = 0.1, runs: int = 10,
                        seed: int = 0, overrides: tuple[str, ...] = ()
                        ) -> dict[str, Any]:  # fmt: skip
    """The failure probability of the config's box by `subset_simulation` on rho.

    Args:
      config: a TOML path, a config dict or a loaded `anfc_jax.falsify.FalsifyConfig`.
      n, p0, runs, seed: as for `subset_simulation` (n >= 1, p0 in (0, 1) with n * p0 >= 1
        and 1 / p0 an integer dividing n, runs >= 1; a usable estimate needs n * p0 >= 10 and
        runs >= 3). overrides: ``KEY=VALUE`` strings.

    Returns:
      `subset_simulation`'s result (p, cov, low, high, interval, evaluations, per_run, ...).

    Raises:
      ValueError: naming the argument, before anything is compiled.
    """
    check_subset(n, p0, runs)
    cfg = config if isinstance(config, FalsifyConfig) else load_config(config, overrides)
    ev = make_evaluator(cfg)
    return subset_simulation(lambda u: ev.forward(u)[0], ev.box.dim, n=n, p0=p0, runs=runs,
                             seed=seed)  # fmt: skip


def describe(res: dict[str, Any], level: float = 0.95) -> str:
    """One line for a `failure_probability` result: the estimate and its interval, or, where
    no run found a failure, the one-sided bound ("0 of N failed; failure rate < X% at 95%")."""
    if res["p"] == 0:
        return (
            f"{res['first_level_failed']} of {res['first_level']} failed; failure rate < "
            f"{100 * res['high']:.3g}% at {100 * level:g}% (one-sided Clopper-Pearson on the "
            f"plants drawn from the whole box; subset simulation found no failure in "
            f"{res['evaluations']} simulations)"
        )
    return (
        f"P(failure) = {100 * res['p']:.4g}% [{100 * res['low']:.4g}%, "
        f"{100 * res['high']:.4g}%] ({100 * level:g}%, subset simulation, "
        f"{res['evaluations']} simulations)"
    )
