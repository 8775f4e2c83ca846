"""What every search method works on: trials on a budget, run in lockstep, and their logs.

A budget counts simulation-equivalents: one forward rollout of one plant costs 1, one
value-and-grad costs ``grad_cost`` (its measured time over a forward's). Every method is an
anytime algorithm whose schedule does not depend on the budget (the budget only stops it), so a
run at budget B is the prefix, up to B, of a run at any larger budget.

The trials of a group run in lockstep: at every round each trial proposes its candidates and
all of them go to the evaluator in one compiled call (`Trials.forward`, `Trials.drive`). Trial
t of method m draws its random numbers from ``numpy.random.SeedSequence([seed, t, seed id of
m])`` (`trial_rng`; the seed ids are in `anfc_jax.falsify.registry`), so it is the same
whatever group it runs in. `run_trials` runs one group of one method; the methods themselves
are the modules of `anfc_jax.falsify.methods`.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from scipy.stats import qmc

from anfc_jax.falsify import registry


class Agent(Protocol):
    """What `Trials.drive` steps: one trial's proposer."""

    def ask(self, room: int) -> np.ndarray: ...

    def tell(self, u: np.ndarray, v: np.ndarray) -> None: ...


@dataclasses.dataclass
class TrialLog:
    """Every evaluation of one trial, in order: points, values, metrics, phase, cost."""

    trial: int
    u: list[np.ndarray] = dataclasses.field(default_factory=list)
    rho: list[np.ndarray] = dataclasses.field(default_factory=list)
    metrics: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    phase: list[np.ndarray] = dataclasses.field(default_factory=list)
    cost: list[np.ndarray] = dataclasses.field(default_factory=list)

    @property
    def used(self) -> float:
        """Simulation-equivalents spent so far."""
        return float(sum(c.sum() for c in self.cost))

    def add(self, u: np.ndarray, rho: np.ndarray, m: dict[str, np.ndarray], phase: str,
            cost: float) -> None:  # fmt: skip
        n = len(u)
        self.u.append(np.asarray(u, float))
        self.rho.append(np.asarray(rho, float))
        self.metrics.append(m)
        self.phase.append(np.full(n, phase))
        self.cost.append(np.full(n, float(cost)))


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """The ``[falsify]`` table, validated (`anfc_jax.falsify.config` gives units and meaning).

    Attributes:
      methods ... batch_trials: the settings of the search as a whole.
      shared: the `anfc_jax.falsify.registry.SHARED` keys, (key, value) pairs.
      per_method: each registered method's settings, (name, settings) pairs.
    """

    methods: tuple[str, ...]
    budget: int
    trials: int
    seed: int
    noise_seed: int
    objective: str
    cap: float
    grad_cost: float
    grad_mode: str
    remat: str
    batch_trials: int
    shared: tuple[tuple[str, Any], ...] = ()
    per_method: tuple[tuple[str, Any], ...] = ()

    def of(self, method: str) -> Any:
        """The settings of `method` (from the shared keys, for one registered later)."""
        for name, s in self.per_method:
            if name == method:
                return s
        return registry.parse_settings(registry.get(method), dict(self.shared), None)


def trial_rng(seed: int, trial: int, method: str) -> np.random.Generator:
    """The random generator of trial `trial` of `method`."""
    sid = registry.get(method).seed_id
    return np.random.default_rng(np.random.SeedSequence([seed, trial, sid]))


def child_rng(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator drawn from `rng` (deterministic)."""
    return np.random.default_rng(int(rng.integers(2**63)))


def split(values: Any, sizes: list[int]) -> list[Any]:
    """An array (or a dict of arrays) cut into consecutive parts of `sizes` rows."""
    cuts = np.cumsum(sizes)[:-1]
    if isinstance(values, dict):
        parts = {k: np.split(np.asarray(v), cuts) for k, v in values.items()}
        return [{k: parts[k][i] for k in values} for i in range(len(sizes))]
    return np.split(np.asarray(values), cuts)


def sobol(rng: np.random.Generator, d: int, n: int) -> np.ndarray:
    """n points (n, d) of a scrambled Sobol' sequence (`scipy.stats.qmc.Sobol`) seeded by rng."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # balance at powers of two only: fine for a search
        return qmc.Sobol(d, scramble=True, seed=rng).random(n) if n else np.zeros((0, d))


def room(log: TrialLog, budget: int, cost: float) -> int:
    """How many evaluations of this cost still fit in the trial's budget."""
    return int(np.floor((budget - log.used) / cost + 1e-9))


def forward_round(ev: Any, logs: list[TrialLog], asks: list[np.ndarray], phase: str
                  ) -> list[np.ndarray]:  # fmt: skip
    """Evaluate every trial's candidates in one call; log them; return each trial's rho."""
    sizes = [len(a) for a in asks]
    if sum(sizes) == 0:
        return [np.zeros(0) for _ in asks]
    rho, m = ev.forward(np.concatenate([a.reshape(-1, ev.box.dim) for a in asks]))
    out = []
    for log, a, r, mm in zip(logs, asks, split(rho, sizes), split(m, sizes), strict=True):
        if len(a):
            log.add(a, r, mm, phase, 1.0)
        out.append(r)
    return out


def drive(ev: Any, logs: list[TrialLog], agents: Sequence[Agent], budget: int, phase: str
          ) -> None:  # fmt: skip
    """Rounds of ask (each agent, within its trial's budget) / one evaluator call / tell."""
    d = ev.box.dim
    while True:
        asks = []
        for log, a in zip(logs, agents, strict=True):
            n = room(log, budget, 1.0)
            u = a.ask(n) if n > 0 else np.zeros((0, d))
            asks.append(np.asarray(u, float).reshape(-1, d)[:n])
        if not any(len(a) for a in asks):
            return
        values = forward_round(ev, logs, asks, phase)
        for a, u, v in zip(agents, asks, values, strict=True):
            if len(u):
                a.tell(u, v)


@dataclasses.dataclass
class Trials:
    """The trials of one group, what a method's runner works on (see module docstring).

    Attributes:
      ev: the evaluator (`anfc_jax.falsify.evaluate.Evaluator`, or anything with its
        box (its dim and gradient_mask), ``forward(U)`` and ``value_and_grad(U)``).
      logs: one `TrialLog` per trial, in the group's order. rngs: their random generators.
      budget: simulation-equivalents per trial. grad_cost: the cost of one value-and-grad.
      method: the method's name (for messages).
    """

    ev: Any
    logs: list[TrialLog]
    rngs: list[np.random.Generator]
    budget: int
    grad_cost: float
    method: str = "?"

    @property
    def dim(self) -> int:
        """The box's dimension d."""
        return self.ev.box.dim

    def room(self, log: TrialLog, cost: float = 1.0) -> int:
        """How many evaluations of this cost still fit in that trial's budget."""
        return room(log, self.budget, cost)

    def forward(self, asks: list[np.ndarray], phase: str) -> list[np.ndarray]:
        """Evaluate each trial's points (a list, one (n_i, d) array per trial, n_i within its
        room) in one call; log them under `phase`; return each trial's rho.

        Raises:
          ValueError: if the list does not hold one array per trial, or a trial's points
            exceed what is left of its budget.
        """
        if len(asks) != len(self.logs):
            raise ValueError(
                f"search method {self.method}: forward got {len(asks)} arrays of points for "
                f"{len(self.logs)} trials (one per trial, possibly empty)"
            )
        for log, a in zip(self.logs, asks, strict=True):
            if len(a) > self.room(log):
                raise ValueError(
                    f"search method {self.method}: trial {log.trial} asked for {len(a)} "
                    f"evaluations with {self.room(log)} left of its budget of {self.budget}"
                )
        return forward_round(self.ev, self.logs, asks, phase)

    def drive(self, agents: Sequence[Agent], phase: str) -> None:
        """Ask/tell rounds of one agent per trial until every trial's budget is spent."""
        drive(self.ev, self.logs, agents, self.budget, phase)


def run_trials(ev: Any, method: str, trials: list[int], s: SearchSettings, budget: int
               ) -> list[TrialLog]:  # fmt: skip
    """Run `trials` of `method` in lockstep on budget simulation-equivalents each."""
    m = registry.get(method)
    logs = [TrialLog(t) for t in trials]
    rngs = [trial_rng(s.seed, t, method) for t in trials]
    m.run(Trials(ev, logs, rngs, budget, s.grad_cost, method), s.of(method))
    return logs


def screen(t: Trials, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A Sobol' screen of min(n, budget) points per trial, evaluated (phase ``screen``): each
    trial's (points, rho)."""
    asks = [sobol(r, t.dim, min(n, t.budget)) for r in t.rngs]
    values = t.forward(asks, "screen")
    return list(zip(asks, values, strict=True))
