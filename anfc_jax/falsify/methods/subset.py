"""``subset`` (seed id 10): subset simulation on the margin rho (Au and Beck 2001; conditional
sampling in standard-normal space, Papaioannou et al. 2015): levels of ``subset_n`` plants,
each level's threshold the ``subset_p0`` quantile of rho of the previous one, until rho < 0 is
reached; then a fresh run, as long as the budget lasts. It drives the search towards lower
margins by the whole population, not one point, and `subset_simulation` turns the same levels
into a failure probability with an interval (`anfc_jax.falsify.probability` on a config's
box).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.special import ndtr
from scipy.stats import beta, norm

from anfc_jax.falsify.registry import Method, register, setting
from anfc_jax.falsify.search import Trials
from anfc_jax.validate import check_float, check_int


def check_subset(n: Any, p0: Any, runs: Any = 1, *, corr: Any = 0.8, level: Any = 0.95,
                 keys: tuple[str, str, str] = ("n", "p0", "runs")) -> None:  # fmt: skip
    """Refuse arguments of subset simulation that cannot give an estimate, with a ValueError
    naming the argument (`keys`: how to call n, p0 and runs) and what is allowed: n an integer
    >= 1; p0 in (0, 1), with a seed per level (n * p0 >= 1) and 1 / p0 an integer k >= 2
    dividing n (n * p0 chains of k states make a level); runs an integer >= 1; corr in
    [0, 1); level in (0, 1)."""
    kn, kp0, kr = keys
    check_int(kn, n, 1)
    check_float(kp0, p0, 0.0, 1.0, lo_open=True, hi_open=True)
    check_int(kr, runs, 1)
    check_float("corr", corr, 0.0, 1.0, hi_open=True)
    check_float("level", level, 0.0, 1.0, lo_open=True, hi_open=True)
    if n * p0 < 1:
        raise ValueError(
            f"{kn} * {kp0} = {n * p0:.4g} ({kn} = {n}, {kp0} = {p0:g}) must be at least 1: "
            "each level needs a seed (a usable estimate needs n * p0 >= 10)"
        )
    chains, length = round(n * p0), round(1 / p0)
    if length < 2 or chains * length != n:
        raise ValueError(
            f"{kp0} = {p0:g} must be 1 / k for an integer k >= 2 that divides {kn} = {n} "
            "(n / k chains of k states per level)"
        )


def _chain_gamma(ind: np.ndarray) -> float:
    """Au and Beck's (2001) correlation factor gamma of the indicators ind (chains, states)."""
    n_c, n_s = ind.shape
    p = ind.mean()
    r0 = p * (1 - p)
    if r0 <= 0 or n_s < 2:
        return 0.0
    gamma = 0.0
    for t in range(1, n_s):
        r = np.sum(ind[:, : n_s - t] * ind[:, t:]) / (n_c * (n_s - t)) - p**2
        gamma += 2 * (1 - t / n_s) * r / r0
    return max(gamma, 0.0)


class SubsetSimulation:
    """Subset simulation on g (failure: g < 0) in standard-normal coordinates z, u = Phi(z).

    One run: level 0 is `n` plain samples; while fewer than n * p0 of a level fail, the next
    threshold b is the value of its (n * p0)-th lowest sample, and n * p0 Markov chains start
    at those samples, each adding 1 / p0 - 1 states by conditional sampling (candidate
    a z + sqrt(1 - a^2) xi, a = `corr`, xi standard normal, kept if g <= b, which leaves the
    law conditional on g <= b unchanged). The estimate is p0^m times the failing fraction of
    the last level m, with the squared coefficient of variation summed over levels, each
    (1 - p_i) / (n p_i) (1 + gamma_i) (Au and Beck 2001). After a run, another starts.
    """

    def __init__(self, d: int, rng: np.random.Generator, n: int, p0: float,
                 corr: float = 0.8, max_levels: int = 30) -> None:  # fmt: skip
        check_subset(n, p0, corr=corr)
        self.d, self.rng, self.n, self.p0, self.corr = d, rng, n, p0, corr
        self.n_c, self.n_s = round(n * p0), round(1 / p0)
        self.max_levels = max_levels
        self.runs: list[dict[str, Any]] = []
        self._new_run()

    def _new_run(self) -> None:
        self.level, self.b, self.factor, self.cov2 = 0, math.inf, 1.0, 0.0
        self.thresholds: list[float] = []
        self.z_level: list[np.ndarray] = []
        self.g_level: list[np.ndarray] = []
        self.step = 0
        self.pending: np.ndarray | None = None
        self.first_failed = 0

    def ask(self, room: int) -> np.ndarray:
        if self.level == 0:
            z = self.rng.standard_normal((self.n, self.d))
        else:
            xi = self.rng.standard_normal((self.n_c, self.d))
            z = self.corr * self.z_cur + math.sqrt(1 - self.corr**2) * xi
        self.pending = z
        return ndtr(z)[:room]

    def tell(self, u: np.ndarray, g: np.ndarray) -> None:
        z = self.pending
        if z is None or len(u) < len(z):
            return  # the budget cut the round: the run is unfinished
        if self.level == 0:
            self.first_failed = int(np.sum(g < 0))
            self._close_level(z, g, None)
            return
        keep = g <= self.b
        self.z_cur = np.where(keep[:, None], z, self.z_cur)
        self.g_cur = np.where(keep, g, self.g_cur)
        self.chain_z.append(self.z_cur)
        self.chain_g.append(self.g_cur)
        self.step += 1
        if self.step == self.n_s - 1:
            zs, gs = np.stack(self.chain_z, 1), np.stack(self.chain_g, 1)  # (chains, states)
            self._close_level(zs.reshape(-1, self.d), gs.reshape(-1), gs)

    def _close_level(self, z: np.ndarray, g: np.ndarray, chains: np.ndarray | None) -> None:
        fail = g < 0
        n_f = int(fail.sum())
        if n_f >= self.n_c or self.level + 1 >= self.max_levels:
            p = n_f / len(g)
            self._add_cov(p, None if chains is None else chains < 0)
            est = self.factor * p
            self.runs.append({
                "p": est,
                "cov": math.sqrt(self.cov2) if p > 0 else math.inf,
                "levels": self.level + 1,
                "thresholds": list(self.thresholds),
                "evaluations": self.n * (self.level + 1) - self.n_c * self.level,
                "first_level": self.n,
                "first_level_failed": self.first_failed,
            })  # fmt: skip
            self._new_run()
            return
        order = np.argsort(g, kind="stable")
        self.b = float(g[order[self.n_c - 1]])
        self._add_cov(self.p0, None if chains is None else chains <= self.b)
        self.factor *= self.p0
        self.thresholds.append(self.b)
        seeds = order[: self.n_c]
        self.z_cur, self.g_cur = z[seeds], g[seeds]
        self.chain_z, self.chain_g = [self.z_cur], [self.g_cur]
        self.step = 0
        self.level += 1

    def _add_cov(self, p: float, ind: np.ndarray | None) -> None:
        if p <= 0:
            return
        gamma = 0.0 if ind is None else _chain_gamma(ind.astype(float))
        self.cov2 += (1 - p) / (self.n * p) * (1 + gamma)


def clopper_pearson_upper(failed: int, n: int, level: float = 0.95) -> float:
    """The one-sided Clopper-Pearson upper bound on a failure rate when `failed` of `n`
    independent draws failed: P(rate < bound) >= level (1 - (1 - level)^(1/n) when none
    failed)."""
    if failed >= n:
        return 1.0
    return float(beta.ppf(level, failed + 1, n - failed))


def combine_runs(runs: list[dict[str, Any]], level: float = 0.95) -> dict[str, Any]:
    """The mean of independent subset-simulation estimates, with a log-normal interval.

    Where no run found a failure (p = 0) the interval is [0, `clopper_pearson_upper`] on the
    plants of every run's first level: those alone are independent draws from the box, so the
    bound is what they show (``interval`` says which of the two an answer gives).

    Args:
      runs: the runs of a `SubsetSimulation` (its ``runs``, at least one). level: the
        interval's coverage (the bound's confidence where p = 0).

    Returns:
      p (the mean estimate), cov (its coefficient of variation), low, high, runs, interval,
      first_level (the first-level plants of all runs) and first_level_failed (those failing).
    """
    if not runs:
        raise ValueError("combine_runs: runs is empty: allowed at least one run")
    n0 = sum(int(r["first_level"]) for r in runs)
    k0 = sum(int(r["first_level_failed"]) for r in runs)
    first = {"first_level": n0, "first_level_failed": k0}
    ps = np.array([r["p"] for r in runs])
    p = float(ps.mean())
    if p <= 0:
        return {"p": 0.0, "cov": math.inf, "low": 0.0, "high": clopper_pearson_upper(k0, n0, level),
                "runs": len(runs), "interval": "one-sided Clopper-Pearson", **first}  # fmt: skip
    var = float(np.sum([(r["cov"] * r["p"]) ** 2 if math.isfinite(r["cov"]) else 0.0
                        for r in runs])) / len(runs) ** 2  # fmt: skip
    if len(runs) > 2:  # where there are enough runs, their spread too (the larger of the two)
        var = max(var, float(ps.var(ddof=1)) / len(runs))
    cov = math.sqrt(var) / p
    s = math.sqrt(math.log1p(cov**2))
    zq = float(norm.ppf(0.5 + level / 2))
    return {"p": p, "cov": cov, "low": p * math.exp(-zq * s), "high": p * math.exp(zq * s),
            "runs": len(runs), "interval": "log-normal", **first}  # fmt: skip


def subset_simulation(g: Callable[[np.ndarray], np.ndarray], d: int, *, n: int = 1000,
                      p0: float = 0.1, runs: int = 1, seed: int = 0, corr: float = 0.8,
                      level: float = 0.95) -> dict[str, Any]:  # fmt: skip
    """Estimate P(g(U) < 0) for U uniform on [0, 1]^d by subset simulation.

    Args:
      g: a batched function, points (m, d) -> values (m,), failure where < 0.
      d: the dimension. n: samples per level (at least 1). p0: conditional probability of a
        level, in (0, 1): 1 / k for an integer k >= 2 that divides n, with n * p0 >= 1 (a
        seed per level). runs: independent runs averaged (at least 1). seed: the random seed.
        corr: the conditional-sampling correlation a, in [0, 1). level: the interval's
        coverage, in (0, 1). A usable estimate needs n * p0 >= 10 (each level's coefficient
        of variation is about sqrt((1 - p0) / (n p0))) and runs >= 3 for the interval to
        count the spread between runs too: n = 1000, p0 = 0.1, runs = 4 estimates 1e-4 within
        about 30%.

    Returns:
      `combine_runs` of the runs, with ``evaluations`` (calls of g per point) and each run.

    Raises:
      ValueError: naming the argument and its allowed range, before g is called.
    """
    check_subset(n, p0, runs, corr=corr, level=level)
    check_int("d", d, 1)
    sus = SubsetSimulation(d, np.random.default_rng(seed), n, p0, corr)
    evaluations = 0
    while len(sus.runs) < runs:
        u = sus.ask(n)
        sus.tell(u, np.asarray(g(u), float))
        evaluations += len(u)
    return {**combine_runs(sus.runs, level), "evaluations": evaluations,
            "per_run": sus.runs}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SubsetSettings:
    """``n`` (the ``[falsify]`` key ``subset_n``): samples per level. ``p0`` (``subset_p0``):
    the conditional probability of each level."""

    n: int = setting(shared="subset_n")
    p0: float = setting(shared="subset_p0")

    def check(self, key: Callable[[str], str]) -> None:
        check_subset(self.n, self.p0, keys=(key("n"), key("p0"), "runs"))


def run(t: Trials, s: SubsetSettings) -> None:
    """Subset simulation on rho, run after run."""
    t.drive([SubsetSimulation(t.dim, r, s.n, s.p0) for r in t.rngs], "subset")


METHOD = register(Method("subset", seed_id=10, run=run, settings=SubsetSettings))
