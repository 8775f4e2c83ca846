"""The search methods of the worst-case search: one registry, each method a plug-in.

A method is a `Method`: its name (what a config's ``methods`` of ``[falsify]`` and ``method``
of ``[margin]`` name), its seed id, its settings and its runner. Trial t of method m draws its
random numbers from ``numpy.random.SeedSequence([seed, t, seed id of m])``, so the seed id is
part of every stored result: it is fixed per method, never reused, and independent of what
else is registered (the package's methods hold 0-12, in the order they were added; ids below
100 are kept for the package, a method of your own takes one of 100 or more). The package's
methods are the modules of `anfc_jax.falsify.methods`, each registering itself on import; one
of your own registers the same way, from any module, before the config that names it is
loaded (with the CLI: in a script that imports it and calls ``anfc_jax.cli.main``)::

    import dataclasses
    from anfc_jax.falsify.registry import Method, register, setting
    from anfc_jax.falsify.search import Trials

    @dataclasses.dataclass(frozen=True)
    class DiagonalSettings:
        points: int = setting(16, lo=1, hi=10**6, doc="points on the diagonal")

    def run(t: Trials, s: DiagonalSettings) -> None:  # the diagonal, then uniform points
        line = np.linspace(0, 1, s.points)[:, None].repeat(t.dim, 1)
        t.forward([line[: t.room(log)] for log in t.logs], "diagonal")
        t.forward([r.random((t.room(log), t.dim)) for r, log in zip(t.rngs, t.logs)], "random")

    register(Method("diagonal", seed_id=100, run=run, settings=DiagonalSettings))

The runner gets a `anfc_jax.falsify.search.Trials` (the evaluator, the trials' logs and random
generators, the budget) and its settings; it must stop within each trial's budget, draw its
randomness only from the trials' generators, and treat every trial alike whatever group it runs
in (the trials of a group run in lockstep), which makes a resumed search equal an uninterrupted
one.

Settings: a frozen dataclass whose every field is a `setting` (a default with its range or
choices). A config sets them in the method's own table, ``[falsify.NAME]``
(``[falsify.cmaes] sigma = 0.2``, or ``--set falsify.cmaes.sigma=0.2``); a field declared
``setting(shared="popsize")`` also reads the ``[falsify]`` key of that name (`SHARED`: the
keys several methods read, e.g. ``popsize`` of cmaes, hybrid, ipop, bipop, cem and portfolio),
which its own table overrides. A settings class may define ``check(self, key)``, raising a
ValueError for a combination of values that cannot work (`key(field)` is the config key the
field was read from, for the message). A method whose memory grows with a setting gives
``memory(settings, budget, dim) -> (bytes, what)``, an estimate of its peak, so that a config
asking for more than `memory_limit` is refused before anything runs.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Mapping
from typing import Any

from anfc_jax.validate import check_choice, check_float, check_int

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
# The [falsify] keys of the search as a whole (anfc_jax.falsify.config): not method names.
RESERVED = ("methods", "budget", "trials", "seed", "noise_seed", "objective", "cap", "grad_cost",
            "grad_mode", "remat", "batch_trials", "nominal")  # fmt: skip
_META = "anfc_jax.falsify.setting"


@dataclasses.dataclass(frozen=True)
class Setting:
    """One hyperparameter: its default and the values allowed (an integer or float range, or
    choices). `check` returns the value or raises a ValueError naming the key and the range."""

    default: Any
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    doc: str = ""

    def check(self, key: str, v: Any) -> Any:
        if self.choices is not None:
            return check_choice(key, v, self.choices)
        if isinstance(self.default, int) and not isinstance(self.default, bool):
            return check_int(key, v, int(self.lo if self.lo is not None else -(2**63)),
                             None if self.hi is None else int(self.hi))  # fmt: skip
        return check_float(key, v, self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open)


# The [falsify] keys that several methods read (each method's field declares which one).
SHARED: dict[str, Setting] = {
    "screen": Setting(32, 1, 10**8, doc="size of the quasi-random screen"),
    "starts": Setting(4, 1, 10**6, doc="gradient chains from the best screen points"),
    "learning_rate": Setting(0.05, 0.0, 1.0, lo_open=True, doc="Adam step in the unit cube"),
    "popsize": Setting(16, 2, 10**6, doc="candidates per generation"),
    "sigma": Setting(0.3, 0.0, 1.0, lo_open=True, doc="initial CMA-ES step (unit cube)"),
    "hybrid_sigma": Setting(0.1, 0.0, 1.0, lo_open=True, doc="hybrid's CMA-ES step"),
    "vertices": Setting(64, 0, 10**6, doc="at most this many box corners first"),
    "restart_steps": Setting(10, 1, 10**6, doc="Adam steps per chain before a fresh screen"),
    "elite": Setting(0.2, 0.0, 1.0, lo_open=True, doc="fraction of a generation kept"),
    "subset_n": Setting(100, 10, 10**7, doc="subset simulation: samples per level"),
    "subset_p0": Setting(0.1, 0.0, 0.5, lo_open=True, doc="subset simulation: level probability"),
    "pool": Setting(1024, 1, 10**7, doc="candidate points per acquisition"),
    "kappa": Setting(2.0, 0.0, 1e6, doc="exploration weight of the acquisition"),
    "cma": Setting("numpy", choices=("numpy", "pycma"), doc="CMA-ES implementation"),
}


def setting(default: Any = None, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, hi_open: bool = False, choices: tuple[str, ...] | None = None,
            shared: str | None = None, doc: str = "") -> Any:  # fmt: skip
    """A field of a method's settings dataclass: its default and allowed values, or
    ``shared=KEY`` to take both from `SHARED` and read the ``[falsify]`` key KEY."""
    if shared is not None:
        if shared not in SHARED:
            raise ValueError(f"setting(shared={shared!r}): allowed {', '.join(SHARED)}")
        spec = SHARED[shared]
    else:
        spec = Setting(default, lo, hi, lo_open, hi_open, choices, doc)
    return dataclasses.field(default=spec.default, metadata={_META: (spec, shared)})


@dataclasses.dataclass(frozen=True)
class NoSettings:
    """The settings of a method that has none."""


@dataclasses.dataclass(frozen=True)
class Method:
    """A search method (see module docstring).

    Attributes:
      name: what configs call it (lower case, letters, digits and underscores).
      seed_id: the third entry of its trials' seed sequences (unique, fixed forever).
      run: ``run(trials, settings)``, evaluating through `anfc_jax.falsify.search.Trials`.
      settings: its settings dataclass (every field a `setting`).
      memory: optional ``memory(settings, budget, dim) -> (bytes, what)``, its peak estimate.
    """

    name: str
    seed_id: int
    run: Callable[..., None]
    settings: type = NoSettings
    memory: Callable[[Any, int, int], tuple[float, str]] | None = None

    @property
    def origin(self) -> str:
        """The module that defines the runner."""
        return getattr(self.run, "__module__", "?")


_REGISTRY: dict[str, Method] = {}


def fields(cls: type) -> list[tuple[str, Setting, str | None]]:
    """(field name, its `Setting`, the shared key it reads or None) of a settings dataclass."""
    out = []
    for f in dataclasses.fields(cls):
        if _META not in f.metadata:
            raise ValueError(
                f"{cls.__name__}.{f.name} is not a setting: declare it as "
                "anfc_jax.falsify.registry.setting(default, lo=..., hi=...)"
            )
        spec, shared = f.metadata[_META]
        out.append((f.name, spec, shared))
    return out


def register(method: Method) -> Method:
    """Add a method; a ValueError if its name or seed id is taken, or its settings are not a
    frozen dataclass of `setting` fields. Returns the method."""
    name, sid = method.name, method.seed_id
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(
            f"search method name {name!r}: allowed lower-case letters, digits and underscores, "
            "starting with a letter"
        )
    if name in RESERVED or name in SHARED:
        raise ValueError(f"search method name {name!r} is a [falsify] key: choose another name")
    if name in _REGISTRY:
        other = _REGISTRY[name]
        raise ValueError(
            f"search method name {name!r} is taken, by seed id {other.seed_id} from "
            f"{other.origin}: choose another name"
        )
    if isinstance(sid, bool) or not isinstance(sid, int) or sid < 0:
        raise ValueError(f"search method {name!r}: seed_id = {sid!r} must be an integer >= 0")
    for other in _REGISTRY.values():
        if other.seed_id == sid:
            raise ValueError(
                f"search method {name!r}: seed_id = {sid} is taken, by {other.name!r} from "
                f"{other.origin}: choose another (100 or more for a method of your own)"
            )
    if not (dataclasses.is_dataclass(method.settings) and isinstance(method.settings, type)):
        raise ValueError(f"search method {name!r}: settings must be a dataclass type")
    if not callable(method.run):
        raise ValueError(f"search method {name!r}: run must be callable")
    # its defaults must pass its own checks, or every config would be refused
    parse_settings(method, {k: v.default for k, v in SHARED.items()}, None)
    _REGISTRY[name] = method
    return method


def unregister(name: str) -> None:
    """Remove a method (its seed id becomes free again: for tests)."""
    get(name)
    del _REGISTRY[name]


def get(name: str) -> Method:
    """The registered method of that name; a ValueError listing the names otherwise."""
    if name not in _REGISTRY:
        raise ValueError(f"search method {name!r} is unknown: allowed {', '.join(names())}")
    return _REGISTRY[name]


def names() -> tuple[str, ...]:
    """Every registered method's name, in seed-id order."""
    return tuple(sorted(_REGISTRY, key=lambda n: _REGISTRY[n].seed_id))


def parse_settings(method: Method, shared: Mapping[str, Any], table: Mapping[str, Any] | None,
                   where: str = "config.falsify") -> Any:  # fmt: skip
    """The method's settings: each field from its table ``[falsify.NAME]`` if there, else from
    the shared key it reads, else its default; checked, naming the key.

    Args:
      method: the method. shared: the validated shared ``[falsify]`` values (`SHARED` keys).
      table: the method's own table, or None. where: the ``[falsify]`` table's key.
    """
    own = f"{where}.{method.name}"
    table = dict(table or {})
    specs = fields(method.settings)
    allowed = [n for n, _, _ in specs]
    for k in table:
        if k not in allowed:
            raise ValueError(
                f"{own}.{k} is unknown: allowed {', '.join(allowed) or 'none (no settings)'}"
            )
    values, keys = {}, {}
    for n, spec, sh in specs:
        if n in table:
            keys[n] = f"{own}.{n}"
            values[n] = spec.check(keys[n], table[n])
        elif sh is not None:
            keys[n] = f"{where}.{sh}"
            values[n] = shared.get(sh, spec.default)
        else:
            keys[n] = f"{own}.{n}"
            values[n] = spec.check(f"{keys[n]} (its default)", spec.default)
    out = method.settings(**values)
    check = getattr(out, "check", None)
    if check is not None:
        check(keys.__getitem__)
    return out


def memory_limit() -> float:
    """The most memory (bytes) a search may plan to use: half this machine's physical memory
    (16 GB where the platform does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2
    except (ValueError, OSError, AttributeError):
        return 16e9
