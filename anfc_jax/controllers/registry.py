"""The registry of built-in controller kinds: one `ControllerKind` per name.

A kind bundles what the rest of the library needs to know about a controller: its gains class,
its named presets (the first is the default), the module of its scalar fast path (`prepare`,
`flat_init`, `flat_step`, `flat_weights`; see `controllers.anfc`), and what model it assumes.
The simulator, the gains files, `anfc tune`, sweeps, the worst-case search and `anfc paper`
all look controllers up here, so a new controller is one module plus one line in
`controllers/__init__.py`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from anfc_jax.controllers.base import Controller

KNOWLEDGE = ("none", "nominal model", "model structure")


@dataclasses.dataclass(frozen=True)
class ControllerKind:
    """One built-in controller.

    Attributes:
      name: the registry name ("anfc", "ctm", ...).
      gains_cls: its gains dataclass.
      presets: named constructors of gains; the first is the default.
      fast: the module of its fast path (`prepare`, `flat_init`, `flat_step`, `flat_weights`).
      controller: the plain `Controller(init, step)` pair.
      knows: what it assumes about the plant: "none", "nominal model" or "model structure".
      summary: one line for --help and the docs.
      supports_surface_frame: whether its fast step works in the nominal surface frame it is
        given (`controllers.base.SurfaceFrame` in `Reference.frame`); the simulator refuses a
        non-flat surface for a controller without it.
    """

    name: str
    gains_cls: type
    presets: dict[str, Callable[[], Any]]
    fast: ModuleType
    controller: Controller
    knows: str
    summary: str
    supports_surface_frame: bool = False

    def __post_init__(self) -> None:
        if not self.presets:
            raise ValueError(f"controller kind {self.name!r} needs at least one preset")
        if self.knows not in KNOWLEDGE:
            raise ValueError(f"controller kind {self.name!r}: knows must be one of {KNOWLEDGE}")

    @property
    def default_preset(self) -> str:
        return next(iter(self.presets))

    def default_gains(self) -> Any:
        """The gains of the default preset."""
        return self.presets[self.default_preset]()

    def preset(self, name: str) -> Any:
        """The gains of a named preset; ValueError listing the presets for an unknown name."""
        if name not in self.presets:
            raise ValueError(
                f"preset {name!r} of controller {self.name!r} is unknown: allowed "
                f"{', '.join(self.presets)}"
            )
        return self.presets[name]()


_KINDS: dict[str, ControllerKind] = {}
# Gains files shipped with the package, loadable as presets: `presets/KIND.PRESET.json` (e.g.
# `pid_force.tuned.json`, written by `anfc tune`); `load_packaged_presets` registers them.
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"


def register(kind: ControllerKind) -> ControllerKind:
    """Add a kind (its name must be new)."""
    if kind.name in _KINDS:
        raise ValueError(f"controller kind {kind.name!r} is registered already")
    _KINDS[kind.name] = kind
    return kind


def names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_KINDS)


def get(name: str) -> ControllerKind:
    """The kind of that name; ValueError listing the names for an unknown one."""
    if name not in _KINDS:
        raise ValueError(f"controller {name!r} is unknown: allowed {', '.join(_KINDS)}")
    return _KINDS[name]


def kind_of(gains: Any) -> str:
    """The registry name of a gains object; ValueError if no kind uses its class."""
    for kind in _KINDS.values():
        if type(gains) is kind.gains_cls:
            return kind.name
    raise ValueError(f"{type(gains).__name__} is not the gains class of any controller")


def check_gains(name: str, gains: Any) -> Any:
    """The gains (the default preset for None), checked to be of that kind's class."""
    kind = get(name)
    if gains is None:
        return kind.default_gains()
    if not isinstance(gains, kind.gains_cls):
        raise ValueError(
            f"gains for controller {name!r} must be {kind.gains_cls.__name__}, "
            f"got {type(gains).__name__}"
        )
    return gains


def _packaged(path: Path) -> Callable[[], Any]:
    def load() -> Any:
        from anfc_jax.gains_io import load_gains  # late: gains_io imports the controllers

        return load_gains(path)

    load.__doc__ = f"The gains in {path.name} (shipped with the package)."
    return load


def load_packaged_presets(directory: Path = PRESET_DIR) -> tuple[str, ...]:
    """Register every `KIND.PRESET.json` in `directory` as preset PRESET of kind KIND (files of
    unknown kinds are skipped; a file never replaces a preset defined in code). Returns the
    "KIND:PRESET" labels added."""
    added = []
    for path in sorted(Path(directory).glob("*.*.json")):
        kind_name, preset = path.name[: -len(".json")].split(".", 1)
        kind = _KINDS.get(kind_name)
        if kind is None or preset in kind.presets:
            continue
        kind.presets[preset] = _packaged(path)
        added.append(f"{kind_name}:{preset}")
    return tuple(added)
