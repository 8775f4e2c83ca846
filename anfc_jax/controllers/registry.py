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

Whatever fails on the way (a module that is missing or raises on import, an entry point whose
value is malformed or whose module lacks the attribute, an object that is no `ControllerKind`, a
name taken by another kind, two installed entry points of one name) is a
`anfc_jax.controllers.errors.ControllerError`: one line naming the controller, its route and
the cause. A name is one kind's: a second kind of a taken name is refused with "name X is
taken, by <kind> of module M from <where it came from>".
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import json
import re
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax import switches
from anfc_jax.controllers.base import Controller
from anfc_jax.controllers.errors import ControllerError, describe, module_of, note_route, route_of
from anfc_jax.fingerprint import fingerprint as _fingerprint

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
        """A content hash of everything that decides the program this controller traces to,
        stable across processes (the export cache's key), or None when some part has no stable
        content: such a kind is never cached across processes. Within a process jit keys on the
        object itself. The rule (what is hashed, what makes a kind uncacheable, what it cannot
        see): `anfc_jax.fingerprint`."""
        return _fingerprint(self)


_KINDS: dict[str, ControllerKind] = {}
# The names registered by `resolve` from an import string or an entry point: refused by name too
# when plug-ins are refused, so a foreign config cannot select plug-in code that an earlier
# config of the same process loaded. Kinds the user's own code registers stay allowed.
_ADOPTED: set[str] = set()
# Gains files shipped with the package, loadable as presets: `presets/KIND.PRESET.json` (e.g.
# `pid_force.tuned.json`, written by `anfc tune`); `load_packaged_presets` registers them.
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"


def register(kind: ControllerKind) -> ControllerKind:
    """Add a kind under its name; a `ControllerError` (a ValueError) if the name or the gains
    class is taken by another kind, naming that kind and where it came from."""
    if not isinstance(kind, ControllerKind):
        raise ValueError(f"register takes a ControllerKind, got {type(kind).__name__}")
    return _register(kind, _default_route(kind))


def _default_route(kind: ControllerKind) -> str:
    module = module_of(kind)
    if module.startswith("anfc_jax."):
        return "anfc-jax (built in)"
    return f"register() of module {module}"


def _register(kind: ControllerKind, route: str, spec: str | None = None) -> ControllerKind:
    """Register `kind`, reached by `route` (`spec`: as the user wrote it, for messages)."""
    spec = kind.name if spec is None else spec
    taken = _KINDS.get(kind.name, kind)
    if taken is not kind:
        raise ControllerError(spec, route, f"name {kind.name!r} is {_taken_by(taken)}")
    for other in _KINDS.values():  # a gains file names its kind through the gains class
        if other is not kind and other.gains_cls is kind.gains_cls:
            raise ControllerError(
                spec, route,
                f"gains class {kind.gains_cls.__name__} is {_taken_by(other)}; give the kind a "
                "gains class of its own (a subclass)",
            )  # fmt: skip
    _KINDS[kind.name] = kind
    note_route(kind, route)
    return kind


def _taken_by(kind: ControllerKind) -> str:
    return f"taken, by {kind!r} of module {module_of(kind)} from {route_of(kind)}"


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
    not when the environment switch ANFC_BUILTIN_CONTROLLERS_ONLY is on (1, true, yes, on,
    enable, enabled; a value neither on nor off is a ValueError: `anfc_jax.switches`)."""
    if allow_plugins is not None:
        return bool(allow_plugins)
    return not switches.flag(BUILTIN_ONLY_ENV, False)


def plugin_names(allow_plugins: bool | None = None) -> tuple[str, ...]:
    """The names of the installed entry points of group ``anfc_jax.controllers`` (none when
    plug-ins are refused)."""
    if not plugins_allowed(allow_plugins):
        return ()
    return tuple(ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))


def available(allow_plugins: bool | None = None) -> tuple[str, ...]:
    """Every name `resolve` accepts without an import string: registered, then installed."""
    return tuple(dict.fromkeys(names() + plugin_names(allow_plugins)))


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

    Raises:
      ControllerError: (a ValueError) for an import string or an entry point that cannot give
        a kind (module docstring), naming the controller, its route and the cause.
      ValueError: for an unknown name, or a plug-in refused.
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
        obj = _import_string(controller, "import string")
        return _adopt(obj, controller, f"import string {controller!r}")
    if allowed:
        found = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
                 if ep.name == controller]  # fmt: skip
        if found:
            return _load_entry_point(controller, found)
    if controller in _ADOPTED:
        raise ValueError(
            f"controller {controller!r} is a plug-in, refused (built-in controllers only: "
            f"{BUILTIN_ONLY_ENV} or allow_plugins=False): allowed {', '.join(_allowed_names())}"
        )
    raise ValueError(
        f"controller {controller!r} is unknown: allowed {', '.join(available(allowed))}"
        + (", or 'package.module:attribute'" if allowed else "")
    )


# what an import string or an entry point's value must look like: module path, ':', attribute
# path (an entry point may add extras in brackets, which play no part here)
_TARGET = re.compile(r"\s*(?P<module>[A-Za-z_]\w*(\.[A-Za-z_]\w*)*)\s*:\s*"
                     r"(?P<attr>[A-Za-z_]\w*(\.[A-Za-z_]\w*)*)\s*(\[[^\]]*\])?\s*")  # fmt: skip


def _import_string(text: str, route: str, name: str | None = None) -> Any:
    """The object "module:attribute" names; ControllerError naming `name` (default `text`)
    and `route` for a malformed text, a module that is missing or raises on import, or a
    missing attribute."""
    name = text if name is None else name
    match = _TARGET.fullmatch(text)
    if match is None:
        raise ControllerError(name, route, f"{text!r} is malformed: allowed "
                              "'package.module:ATTRIBUTE'")  # fmt: skip
    module_name, attr = match["module"], match["attr"]
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        missing = e.name or module_name
        if module_name == missing or module_name.startswith(missing + "."):  # it, or a parent
            hint = "" if name != text else f"; nor is it a name: allowed {', '.join(available())}"
            raise ControllerError(name, route, f"no module named {missing!r}{hint}") from e
        raise ControllerError(name, route, f"importing module {module_name!r} raised "
                              f"{describe(e)}{_where(e, module_name)}") from e  # fmt: skip
    except Exception as e:  # the plug-in's own code raised while its module ran
        raise ControllerError(name, route, f"importing module {module_name!r} raised "
                              f"{describe(e)}{_where(e, module_name)}") from e  # fmt: skip
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ControllerError(name, route, f"module {module_name!r} has no attribute "
                                  f"{attr!r}")  # fmt: skip
        obj = getattr(obj, part)
    return obj


def _where(e: BaseException, module_name: str) -> str:
    """' (FILE:LINE in FUNCTION)' of the innermost frame of e's traceback in the package of
    `module_name` (the plug-in's own line, not the check it called), else of the innermost
    frame ('' without a traceback)."""
    frames = list(traceback.walk_tb(e.__traceback__))
    top = module_name.partition(".")[0]
    own = [(f, n) for f, n in frames
           if str(f.f_globals.get("__name__", "")).partition(".")[0] == top]  # fmt: skip
    if not (own or frames):
        return ""
    frame, line = (own or frames)[-1]
    return f" ({frame.f_code.co_filename}:{line} in {frame.f_code.co_name})"


def _load_entry_point(name: str, found: list[Any]) -> ControllerKind:
    """The kind of the one entry point of that name; ControllerError when two installed
    distributions declare it with different values, or when it cannot give a kind."""
    first, *others = {ep.value.strip(): ep for ep in found}.values()
    if others:
        raise ControllerError(
            name, "entry point",
            f"name {name!r} is taken, by entry point {first.value.strip()!r} from "
            f"{_dist_of(first) or 'one distribution'}; {_dist_of(others[0]) or 'another'} "
            f"declares it as {others[0].value.strip()!r} too: uninstall one of them",
        )  # fmt: skip
    dist = _dist_of(first)
    route = f"entry point {first.value.strip()!r}" + (f" of {dist}" if dist else "")
    return _adopt(_import_string(first.value.strip(), route, name), name, route)


def _dist_of(ep: Any) -> str:
    """'NAME VERSION' of an entry point's distribution ('' when not known)."""
    try:
        return f"{ep.dist.name} {ep.dist.version}"
    except Exception:  # no distribution, or one without readable metadata
        return ""


def _adopt(obj: Any, name: str, route: str) -> ControllerKind:
    if not isinstance(obj, ControllerKind):
        raise ControllerError(name, route, f"{type(obj).__name__} is not a ControllerKind")
    known = _KINDS.get(obj.name) is obj  # a built-in reached through an entry point stays one
    kind = _register(obj, route, name)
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
