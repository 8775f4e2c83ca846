"""Search methods for rare and deceptive failures, and the subset-simulation estimate of a
failure probability.

A rare failure region (say 0.1% of the box) that lies away from the smallest margin of the
plants that work defeats both sampling (a few hundred samples rarely land in it) and local
search on the margin (it converges on the working plants' minimum). The methods here, each a
method of `anfc_jax.falsify.find_worst` on the same budgets as those of
`anfc_jax.falsify.methods` and, like them, anytime (the budget only stops a schedule that does
not depend on it) and deterministic per (seed, trial, method):

- ``vertex``: box-vertex and face screening, as S-TaLiRo's and Breach's corner sampling: up to
  ``vertices`` corners of the box in a seeded random order (all 2^d when 2^d <= ``vertices``),
  then the 2d face centres, then a scrambled Sobol' sequence. Effects that grow monotonically
  with a factor put failures at corners, which a few dozen plants cover.
- ``ipop`` / ``bipop``: CMA-ES (`anfc_jax.falsify.methods.CMAES`) restarted from a uniformly
  random point whenever a run stops making progress (step size below 1e-3 of the cube, flat
  values, no improvement in 10 + 30 d / lambda generations, or a condition number above 1e12).
  IPOP doubles the population at each restart (Auger and Hansen 2005); BIPOP (Hansen 2009)
  alternates such runs with short runs of a small population and a small step, started
  whenever the large runs have used more evaluations than the small ones. ``cma = "pycma"``
  runs each CMA-ES of these (and of ``portfolio``) with pycma (the ``cma`` package, optional:
  ``pip install 'anfc-jax[falsify]'``) and its stopping tests instead.
- ``multistart``: the projected-gradient method restarted: a fresh Sobol' screen of ``screen``
  points, ``restart_steps`` Adam steps of ``starts`` chains from its best points, repeated.
- ``cem``: the cross-entropy method: a diagonal Gaussian law in the cube from its centre,
  ``popsize`` points a generation, updated (smoothing 0.7) to the mean and spread of the best
  ``elite`` fraction, or of every violating point when more violate; restarted from a random
  mean once its spread collapses below 0.02.
- ``subset``: subset simulation on the margin rho (Au and Beck 2001; conditional sampling in
  standard-normal space, Papaioannou et al. 2015): levels of ``subset_n`` plants, each level's
  threshold the ``subset_p0`` quantile of rho of the previous one, until rho < 0 is reached;
  then a fresh run, as long as the budget lasts. It drives the search towards lower margins
  by the whole population, not one point, and `subset_simulation` turns the same levels into a
  failure probability with an interval (`failure_probability` on a config's box).
- ``surrogate``: an acquisition over the evaluation log: a Nadaraya-Watson (Gaussian kernel)
  estimate of rho, minus ``kappa`` times an uncertainty that grows with the distance to the
  nearest evaluated plant, minimised over ``pool`` random points and perturbations of the best
  ones; 16 points a round, chosen greedily so that each counts as evaluated for the next.
  Plain NumPy: no scikit-learn or GP library in the environment.
- ``portfolio`` (the default): the vertex and face screen (at most ``vertices`` + 2d plants),
  then rounds that each ask 16 plants of the surrogate and one 4-candidate generation of
  BIPOP-CMA-ES (started at the screen's best plant with step 0.2), over one shared log. The
  surrogate's share is what finds failures inside the box (benchmarks/FALSIFY.md: 12 + 8 a
  round falsified 54% of the trials at 300 on ``rare_interior``, 16 + 4 68%); the CMA-ES
  refines the worst plant found.

What the searches minimise is rho of `anfc_jax.falsify.objective`: its divergence proximity
log(tau_runaway / peak torque) falls as the peak torque grows towards the runaway limit, so a
plant that approaches divergence scores lower before it diverges.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import optax
from scipy.special import ndtr
from scipy.stats import norm

from anfc_jax.falsify.config import SearchSettings
from anfc_jax.falsify.evaluate import Evaluator
from anfc_jax.falsify.methods import CMAES, TrialLog, _forward_round, _room, _sobol, _split

Runner = Callable[[Evaluator, list[TrialLog], list[np.random.Generator], SearchSettings, int], None]


def _child(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator drawn from `rng` (deterministic)."""
    return np.random.default_rng(int(rng.integers(2**63)))


def _drive(ev: Any, logs: list[TrialLog], agents: list[Any], budget: int, phase: str) -> None:
    """Rounds of ask (each agent, within its trial's budget) / one evaluator call / tell."""
    d = ev.box.dim
    while True:
        asks = []
        for log, a in zip(logs, agents, strict=True):
            room = _room(log, budget, 1.0)
            u = a.ask(room) if room > 0 else np.zeros((0, d))
            asks.append(np.asarray(u, float).reshape(-1, d)[:room])
        if not any(len(a) for a in asks):
            return
        values = _forward_round(ev, logs, asks, phase)
        for a, u, v in zip(agents, asks, values, strict=True):
            if len(u):
                a.tell(u, v)


# ----------------------------------------------------------------------------- screening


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


class Sequence:
    """A fixed sequence of points (a screen), then a scrambled Sobol' sequence, in order."""

    def __init__(self, head: np.ndarray, d: int, rng: np.random.Generator) -> None:
        self.head, self.d, self.rng, self.pos = head, d, rng, 0
        self.tail: np.ndarray = np.zeros((0, d))

    def ask(self, n: int) -> np.ndarray:
        while self.pos + n > len(self.head) + len(self.tail):
            self.tail = np.concatenate([self.tail, _sobol(self.rng, self.d, 1024)])
        both = np.concatenate([self.head, self.tail])
        out = both[self.pos : self.pos + n]
        self.pos += len(out)
        return out

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        pass


def run_vertex(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
               s: SearchSettings, budget: int) -> None:  # fmt: skip
    """Box vertices, then face centres, then a Sobol' sequence."""
    d = ev.box.dim
    seqs = [Sequence(vertex_sequence(d, r, s.vertices), d, _child(r)) for r in rngs]
    _drive(ev, logs, seqs, budget, "vertex")


# ----------------------------------------------------------------------- restarted CMA-ES


class PyCMA:
    """pycma's ``CMAEvolutionStrategy`` (bounds [0, 1], seeded from `rng`) behind the ask/tell
    of `anfc_jax.falsify.methods.CMAES`, with pycma's own stopping tests in `stopped`."""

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
        draw = _child(rng)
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
        point). backend: "numpy" (`anfc_jax.falsify.methods.CMAES`) or "pycma" (`PyCMA`).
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
        self.es = kind_es(mean, sigma, lam, _child(self.rng))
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


def _run_restart(regime: str) -> Runner:
    def run(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
            s: SearchSettings, budget: int) -> None:  # fmt: skip
        d = ev.box.dim
        agents = [RestartCMA(d, r, s.sigma, s.popsize, regime, np.full(d, 0.5), s.cma)
                  for r in rngs]  # fmt: skip
        _drive(ev, logs, agents, budget, regime)

    run.__doc__ = f"CMA-ES from the centre with {regime.upper()} restarts."
    return run


# --------------------------------------------------------------------- multi-start gradient


def run_multistart(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
                   s: SearchSettings, budget: int) -> None:  # fmt: skip
    """Cycles of a fresh Sobol' screen and `restart_steps` Adam steps from its best points."""
    k, d, g_cost = s.starts, ev.box.dim, s.grad_cost
    mask = ev.box.gradient_mask.astype(float)
    opt = optax.adam(s.learning_rate)
    seqs = [Sequence(np.zeros((0, d)), d, r) for r in rngs]
    while True:
        asks = [q.ask(min(s.screen, _room(log, budget, 1.0)))
                for q, log in zip(seqs, logs, strict=True)]  # fmt: skip
        if not any(len(a) for a in asks):
            return
        values = _forward_round(ev, logs, asks, "screen")
        live = [i for i, a in enumerate(asks) if len(a) >= k]
        u = np.concatenate([asks[i][np.argsort(values[i], kind="stable")[:k]] for i in live])
        state = opt.init(u)
        for _ in range(s.restart_steps):
            if not live or any(_room(logs[i], budget, g_cost) < k for i in live):
                return  # the end (so that a run at a smaller budget is a prefix of this one)
            rho, g, m = ev.value_and_grad(u)
            parts = zip(live, _split(rho, [k] * len(live)), _split(m, [k] * len(live)), strict=True)
            for j, (i, r, mm) in enumerate(parts):
                logs[i].add(u[j * k : (j + 1) * k], r, mm, "gradient", g_cost)
            updates, state = opt.update(np.clip(g, -1e18, 1e18) * mask, state, u)
            u = np.clip(u + np.asarray(updates, np.float64) * mask, 0.0, 1.0)


# --------------------------------------------------------------------------- cross-entropy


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


def run_cem(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
            s: SearchSettings, budget: int) -> None:  # fmt: skip
    """The cross-entropy method from the centre of the cube."""
    agents = [CrossEntropy(ev.box.dim, r, s.popsize, s.elite) for r in rngs]
    _drive(ev, logs, agents, budget, "cem")


# ------------------------------------------------------------------------ subset simulation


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


def combine_runs(runs: list[dict[str, Any]], level: float = 0.95) -> dict[str, Any]:
    """The mean of independent subset-simulation estimates, with a log-normal interval.

    Args:
      runs: the runs of a `SubsetSimulation` (its ``runs``). level: the interval's coverage.

    Returns:
      p (the mean estimate), cov (its coefficient of variation), low, high, runs.
    """
    if not runs:
        return {"p": None, "cov": None, "low": None, "high": None, "runs": 0}
    ps = np.array([r["p"] for r in runs])
    p = float(ps.mean())
    if p <= 0:
        return {"p": 0.0, "cov": math.inf, "low": 0.0, "high": None, "runs": len(runs)}
    var = float(np.sum([(r["cov"] * r["p"]) ** 2 if math.isfinite(r["cov"]) else 0.0
                        for r in runs])) / len(runs) ** 2  # fmt: skip
    if len(runs) > 2:  # where there are enough runs, their spread too (the larger of the two)
        var = max(var, float(ps.var(ddof=1)) / len(runs))
    cov = math.sqrt(var) / p
    s = math.sqrt(math.log1p(cov**2))
    zq = float(norm.ppf(0.5 + level / 2))
    return {"p": p, "cov": cov, "low": p * math.exp(-zq * s), "high": p * math.exp(zq * s),
            "runs": len(runs)}  # fmt: skip


def subset_simulation(g: Callable[[np.ndarray], np.ndarray], d: int, *, n: int = 1000,
                      p0: float = 0.1, runs: int = 1, seed: int = 0, corr: float = 0.8,
                      level: float = 0.95) -> dict[str, Any]:  # fmt: skip
    """Estimate P(g(U) < 0) for U uniform on [0, 1]^d by subset simulation.

    Args:
      g: a batched function, points (m, d) -> values (m,), failure where < 0.
      d: the dimension. n: samples per level. p0: conditional probability of a level (1 / an
        integer dividing n). runs: independent runs averaged. seed: the random seed.
      corr: the conditional-sampling correlation a. level: the interval's coverage.

    Returns:
      `combine_runs` of the runs, with ``evaluations`` (calls of g per point) and each run.
    """
    sus = SubsetSimulation(d, np.random.default_rng(seed), n, p0, corr)
    evaluations = 0
    while len(sus.runs) < runs:
        u = sus.ask(n)
        sus.tell(u, np.asarray(g(u), float))
        evaluations += len(u)
    return {**combine_runs(sus.runs, level), "evaluations": evaluations,
            "per_run": sus.runs}  # fmt: skip


def failure_probability(config: Any, *, n: int = 1000, p0: float = 0.1, runs: int = 10,
                        seed: int = 0, overrides: tuple[str, ...] = ()
                        ) -> dict[str, Any]:  # fmt: skip
    """The failure probability of a falsification config's box (plants uniform in its search
    scale: uniform, or log-uniform for ``loguniform`` entries) by `subset_simulation` on rho.

    Args:
      config: a TOML path, a config dict or a loaded `anfc_jax.falsify.FalsifyConfig`.
      n, p0, runs, seed: as for `subset_simulation`. overrides: ``KEY=VALUE`` strings.

    Returns:
      `subset_simulation`'s result (p, cov, low, high, evaluations, per_run).
    """
    from anfc_jax.falsify.config import FalsifyConfig, load_config
    from anfc_jax.falsify.run import make_evaluator

    cfg = config if isinstance(config, FalsifyConfig) else load_config(config, overrides)
    ev = make_evaluator(cfg)
    return subset_simulation(lambda u: ev.forward(u)[0], ev.box.dim, n=n, p0=p0, runs=runs,
                             seed=seed)  # fmt: skip


def run_subset(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
               s: SearchSettings, budget: int) -> None:  # fmt: skip
    """Subset simulation on rho, run after run."""
    agents = [SubsetSimulation(ev.box.dim, r, s.subset_n, s.subset_p0) for r in rngs]
    _drive(ev, logs, agents, budget, "subset")


# ------------------------------------------------------------------------------- surrogate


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


def run_surrogate(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
                  s: SearchSettings, budget: int) -> None:  # fmt: skip
    """A Sobol' screen of `screen` points, then surrogate acquisition rounds."""
    d = ev.box.dim
    agents = [Surrogate(d, r, s.pool, s.kappa) for r in rngs]
    asks = [_sobol(r, d, min(s.screen, budget)) for r in rngs]
    for a, u, v in zip(agents, asks, _forward_round(ev, logs, asks, "screen"), strict=True):
        a.observe(u, v)
    _drive(ev, logs, agents, budget, "surrogate")


# ------------------------------------------------------------------------------- portfolio


class Portfolio:
    """The default schedule (see module): vertex and face screen, then rounds of 16 surrogate
    points and one 4-candidate BIPOP-CMA-ES generation over a shared log."""

    def __init__(self, d: int, rng: np.random.Generator, s: SearchSettings) -> None:
        self.d, self.s = d, s
        self.screen = vertex_sequence(d, _child(rng), s.vertices)
        self.pos = 0
        self.surrogate = Surrogate(d, _child(rng), s.pool, s.kappa, q=16)
        self.cma_rng = _child(rng)
        self.cma: RestartCMA | None = None
        self.n_sur = 0

    def ask(self, room: int) -> np.ndarray:
        if self.pos < len(self.screen):
            out = self.screen[self.pos : self.pos + min(room, 32)]
            self.pos += len(out)
            self.n_sur = 0
            return out
        if self.cma is None:
            start = self.surrogate.u[int(np.argmin(self.surrogate.v))]
            lam = max(4, self.s.popsize // 4)
            self.cma = RestartCMA(self.d, self.cma_rng, 0.2, lam, "bipop", start, self.s.cma)
        sur = self.surrogate.ask(room)
        self.n_sur = len(sur)
        return np.concatenate([sur, self.cma.ask(room - len(sur))])

    def tell(self, u: np.ndarray, v: np.ndarray) -> None:
        self.surrogate.observe(u, v)
        if self.cma is not None and len(u) > self.n_sur:
            self.cma.tell(u[self.n_sur :], v[self.n_sur :])


def run_portfolio(ev: Evaluator, logs: list[TrialLog], rngs: list[np.random.Generator],
                  s: SearchSettings, budget: int) -> None:  # fmt: skip
    """Vertex and face screen, then surrogate and BIPOP-CMA-ES rounds."""
    agents = [Portfolio(ev.box.dim, r, s) for r in rngs]
    _drive(ev, logs, agents, budget, "portfolio")


RARE_RUNNERS: dict[str, Runner] = {
    "vertex": run_vertex,
    "ipop": _run_restart("ipop"),
    "bipop": _run_restart("bipop"),
    "multistart": run_multistart,
    "cem": run_cem,
    "subset": run_subset,
    "surrogate": run_surrogate,
    "portfolio": run_portfolio,
}
