"""Controllers as values: `ControllerKind`, the one registry of names, and `resolve`.

A `ControllerKind` is everything the closed loop and the tools need to know about a controller:
its gains class, its named presets (the first is the default), its `Controller(init, step,
prepare)` (`controllers.base`: the one interface, with the rule every step's result follows),
whether that step is elementwise over a stacked batch, what model it assumes, and whether it
works in a non-flat surface's frame. The object itself is what travels through `simulate`,
`simulate_batch`, `rollout`, sweeps, tuning and the worst-case search: jit and the compile
caches key on it (by identity in one process, by `ControllerKind.fingerprint` across
processes), never on its name.

Defining one from outside the package::

    from anfc_jax.controllers import Command, Controller, ControllerKind, register

    MY = register(ControllerKind(name="my_pd", gains_cls=MyGains,
                                 presets={"default": MyGains},
                                 controller=Controller(init=my_init, step=my_step)))

A step that is not elementwise (`ControllerKind.elementwise` False, the default) runs one
member at a time through `vmap` in a stacked batch (slower than the built-ins, which are
elementwise). Names resolve to the object once, where a command line or a config is read
(`resolve`):

- a registered name ("anfc", "ctm", ... or one `register`ed by the user);
- an import string "package.module:attribute" (the attribute a `ControllerKind`);
- the name of an entry point in the group ``anfc_jax.controllers`` of an installed package
  (``[project.entry-points."anfc_jax.controllers"] my_pd = "my_pkg.control:MY"``).

An import string or an entry point runs that package's code. `resolve(..., allow_plugins=False)`
or the environment variable ``ANFC_BUILTIN_CONTROLLERS_ONLY=1`` refuses both, so that a config
from elsewhere can name only the registered (built-in) controllers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.metadata
import inspect
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.controllers.base import Controller

KNOWLEDGE = ("none", "nominal model", "model structure")
ENTRY_POINT_GROUP = "anfc_jax.controllers"
BUILTIN_ONLY_ENV = "ANFC_BUILTIN_CONTROLLERS_ONLY"


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerKind:
    """One controller, as a value (hashable and equal by identity).

    Attributes:
      name: its name ("anfc", "ctm", ...): how a command line or a config refers to it.
      gains_cls: its gains class (a `pytree_dataclass`: its array fields are the gains).
      presets: named constructors of gains; the first is the default.
      controller: its `Controller(init, step, prepare)` (`controllers.base`).
      elementwise: whether `controller.step` is elementwise over a stacked batch (every
        per-member scalar a (B,) array, no reduction across members): the loop then runs it
        once on the whole batch, else once per member through `vmap`.
      knows: what it assumes about the plant: "none", "nominal model" or "model structure".
      summary: one line for --help and the docs.
      supports_surface_frame: whether its step works in the nominal surface frame it is given
        (`controllers.base.SurfaceFrame` in `Reference.frame`); the simulator refuses a
        non-flat surface for a controller without it.
    """

    name: str
    gains_cls: type
    presets: dict[str, Callable[[], Any]]
    controller: Controller
    elementwise: bool = False
    knows: str = "none"
    summary: str = ""
    supports_surface_frame: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or ":" in self.name:
            raise ValueError(f"controller name {self.name!r}: allowed a non-empty str without ':'")
        if not self.presets:
            raise ValueError(f"controller kind {self.name!r} needs at least one preset")
        if self.knows not in KNOWLEDGE:
            raise ValueError(f"controller kind {self.name!r}: knows must be one of {KNOWLEDGE}")
        if not isinstance(self.controller, Controller):
            raise ValueError(
                f"controller kind {self.name!r}: controller must be a Controller(init, step, "
                f"prepare), got {type(self.controller).__name__}"
            )
        if not all(callable(f) for f in self.controller):
            raise ValueError(
                f"controller kind {self.name!r}: controller's init, step and prepare must be "
                "callable"
            )

    def __repr__(self) -> str:
        return f"ControllerKind({self.name!r})"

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

    def check_gains(self, gains: Any) -> Any:
        """The gains (the default preset for None), checked to be of this kind's class."""
        if gains is None:
            return self.default_gains()
        if not isinstance(gains, self.gains_cls):
            raise ValueError(
                f"gains for controller {self.name!r} must be {self.gains_cls.__name__}, "
                f"got {type(gains).__name__}"
            )
        return gains

    def gains_from_fields(self, fields: dict[str, Any]) -> Any:
        """The default preset with `fields` replaced (a nested dict for a nested gains
        dataclass); ValueError naming an unknown key."""
        base = self.default_gains()
        names = {f.name for f in dataclasses.fields(base)}
        kwargs: dict[str, Any] = {}
        for k, v in fields.items():
            if k not in names:
                raise ValueError(
                    f"gains.{k} is not a field of {type(base).__name__}: allowed {sorted(names)}"
                )
            if dataclasses.is_dataclass(getattr(base, k)):
                sub = getattr(base, k)
                sub_names = {f.name for f in dataclasses.fields(sub)}
                for kk in v:
                    if kk not in sub_names:
                        raise ValueError(f"gains.{k}.{kk} is unknown: allowed {sorted(sub_names)}")
                kwargs[k] = dataclasses.replace(
                    sub, **{kk: np.asarray(vv, float) for kk, vv in v.items()}
                )
            else:
                kwargs[k] = np.asarray(v, float)
        return dataclasses.replace(base, **kwargs)

    def fingerprint(self) -> str | None:
        """A content hash of the code that defines this controller, stable across processes
        (the export cache's key), or None when some part has no stable content (a callable
        without source, a closure over an object whose repr is its address): such a kind is
        never cached across processes. Within a process jit keys on the object itself."""
        h = hashlib.sha256(self.name.encode())
        parts: list[Any] = [self.gains_cls, *self.controller, *self.presets.values()]
        for part in parts:
            token = _code_token(part)
            if token is None:
                return None
            h.update(token.encode())
        h.update(repr((self.knows, self.supports_surface_frame, self.elementwise,
                       tuple(self.presets))).encode())  # fmt: skip
        return h.hexdigest()


def _code_token(obj: Any) -> str | None:
    """The source of the module that defines obj, its qualified name and the reprs of its
    closure cells and defaults; None if any of these is not stable content."""
    if obj is None:
        return "None"
    fn = getattr(obj, "__func__", obj)
    try:
        source = Path(inspect.getsourcefile(fn) or "").read_bytes()
    except (OSError, TypeError):
        return None
    extra = [getattr(fn, "__qualname__", "")]
    for cell in getattr(fn, "__closure__", None) or ():
        extra.append(repr(cell.cell_contents))
    extra.append(repr(getattr(fn, "__defaults__", None)))
    text = "\n".join(extra)
    if " at 0x" in text:
        return None
    return hashlib.sha256(source).hexdigest() + text


_KINDS: dict[str, ControllerKind] = {}
# The names registered by `resolve` from an import string or an entry point: refused by name too
# when plug-ins are refused, so a foreign config cannot select plug-in code that an earlier
# config of the same process loaded. Kinds the user's own code registers stay allowed.
_ADOPTED: set[str] = set()
# Gains files shipped with the package, loadable as presets: `presets/KIND.PRESET.json` (e.g.
# `pid_force.tuned.json`, written by `anfc tune`); `load_packaged_presets` registers them.
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"


def register(kind: ControllerKind) -> ControllerKind:
    """Add a kind under its name; ValueError if the name or the gains class is taken (by any
    other kind)."""
    if not isinstance(kind, ControllerKind):
        raise ValueError(f"register takes a ControllerKind, got {type(kind).__name__}")
    if _KINDS.get(kind.name, kind) is not kind:
        raise ValueError(f"controller kind {kind.name!r} is registered already")
    for other in _KINDS.values():  # a gains file names its kind through the gains class
        if other is not kind and other.gains_cls is kind.gains_cls:
            raise ValueError(
                f"controller kind {kind.name!r}: gains class {kind.gains_cls.__name__} belongs "
                f"to {other.name!r} already; give the kind a gains class of its own (a subclass)"
            )
    _KINDS[kind.name] = kind
    return kind


def names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_KINDS)


def get(name: str) -> ControllerKind:
    """The registered kind of that name; ValueError listing the names for an unknown one."""
    if name not in _KINDS:
        raise ValueError(f"controller {name!r} is unknown: allowed {', '.join(_KINDS)}")
    return _KINDS[name]


def plugins_allowed(allow_plugins: bool | None = None) -> bool:
    """Whether import strings and entry points may be resolved: `allow_plugins` if given, else
    not when the environment sets ANFC_BUILTIN_CONTROLLERS_ONLY=1 (or true, yes)."""
    if allow_plugins is not None:
        return bool(allow_plugins)
    return os.environ.get(BUILTIN_ONLY_ENV, "").strip().lower() not in ("1", "true", "yes")


def plugin_names(allow_plugins: bool | None = None) -> tuple[str, ...]:
    """The names of the installed entry points of group ``anfc_jax.controllers`` (none when
    plug-ins are refused)."""
    if not plugins_allowed(allow_plugins):
        return ()
    return tuple(ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))


def available(allow_plugins: bool | None = None) -> tuple[str, ...]:
    """Every name `resolve` accepts without an import string: registered, then installed."""
    return names() + tuple(n for n in plugin_names(allow_plugins) if n not in _KINDS)


def resolve(controller: str | ControllerKind | Controller, allow_plugins: bool | None = None
            ) -> ControllerKind:  # fmt: skip
    """The `ControllerKind` a name, an import string or a kind stands for (module docstring).

    Args:
      controller: a `ControllerKind` (returned as it is), the `Controller` of a registered
        kind (its kind), a registered name, a "package.module:attribute" import string, or the
        name of an installed entry point of group ``anfc_jax.controllers``.
      allow_plugins: False refuses import strings and entry points, and the names of kinds an
        earlier call loaded from one (built-in kinds and those the caller's own code registered
        only); None (default) allows them unless ANFC_BUILTIN_CONTROLLERS_ONLY=1.

    A kind found by an import string or an entry point is registered under its name (a name
    taken by another kind is a ValueError), so gains files and labels find it by name later.
    """
    if isinstance(controller, ControllerKind):
        return controller
    if isinstance(controller, Controller):
        for kind in _KINDS.values():
            if kind.controller is controller:
                return kind
        raise ValueError(
            "controller = a Controller that no registered kind holds: allowed a ControllerKind "
            "(ControllerKind(name=..., gains_cls=..., presets=..., controller=...)), a name or "
            "'module:attribute'"
        )
    if not isinstance(controller, str):
        raise ValueError(
            f"controller = {controller!r}: allowed a ControllerKind, a name or 'module:attribute'"
        )
    allowed = plugins_allowed(allow_plugins)
    if controller in _KINDS and (allowed or controller not in _ADOPTED):
        return _KINDS[controller]
    if ":" in controller:
        if not allowed:
            raise ValueError(
                f"controller = {controller!r}: import strings are refused (built-in controllers "
                f"only: {BUILTIN_ONLY_ENV} or allow_plugins=False): allowed "
                f"{', '.join(_allowed_names())}"
            )
        return _adopt(_import_string(controller), controller)
    if allowed:
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            if ep.name == controller:
                return _adopt(ep.load(), f"entry point {ep.value!r}")
    if controller in _ADOPTED:
        raise ValueError(
            f"controller {controller!r} is a plug-in, refused (built-in controllers only: "
            f"{BUILTIN_ONLY_ENV} or allow_plugins=False): allowed {', '.join(_allowed_names())}"
        )
    raise ValueError(
        f"controller {controller!r} is unknown: allowed {', '.join(available(allowed))}"
        + (", or 'package.module:attribute'" if allowed else "")
    )


def _import_string(text: str) -> Any:
    module_name, _, attr = text.partition(":")
    if not module_name or not attr:
        raise ValueError(f"controller = {text!r}: allowed 'package.module:attribute'")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"controller = {text!r}: cannot import {module_name!r}: {e}") from e
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"controller = {text!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def _adopt(obj: Any, source: str) -> ControllerKind:
    if not isinstance(obj, ControllerKind):
        raise ValueError(f"controller {source}: {type(obj).__name__} is not a ControllerKind")
    known = _KINDS.get(obj.name) is obj  # a built-in reached through an entry point stays one
    kind = register(obj)
    if not known:
        _ADOPTED.add(kind.name)
    return kind


def _allowed_names() -> tuple[str, ...]:
    return tuple(n for n in _KINDS if n not in _ADOPTED)


def kind_of(gains: Any) -> str:
    """The registry name of a gains object; ValueError if no kind uses its class."""
    for kind in _KINDS.values():
        if type(gains) is kind.gains_cls:
            return kind.name
    raise ValueError(f"{type(gains).__name__} is not the gains class of any controller")


def check_gains(controller: str | ControllerKind, gains: Any) -> Any:
    """`ControllerKind.check_gains` of the kind `controller` resolves to."""
    return resolve(controller).check_gains(gains)


def _packaged(path: Path, kind: ControllerKind) -> Callable[[], Any]:
    def load() -> Any:
        try:
            fields = json.loads(path.read_text())
            fields.pop("controller", None)
            return kind.gains_from_fields(fields)
        except (OSError, ValueError, TypeError) as e:
            raise ValueError(f"gains file {path}: {e}") from e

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
        kind.presets[preset] = _packaged(path, kind)
        added.append(f"{kind_name}:{preset}")
    return tuple(added)
