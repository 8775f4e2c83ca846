"""What `anfc compare` compares: entries "CONTROLLER" or "CONTROLLER:PRESET", resolved once.

An entry's CONTROLLER is a registered name ("anfc", "slotine_li", ...), a
"package.module:attribute" import string or an installed entry point's name (whatever
`anfc_jax.controllers.resolve` accepts); PRESET is one of its presets
(default: its first) or a gains file. The entry's label is the spec as written, e.g.
"anfc:robust", and names it in every table, figure and stored result.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from anfc_jax.controllers import registry
from anfc_jax.controllers.errors import ControllerError
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.gains_io import gains_to_dict, load_gains


def resolve_controller(name: str) -> ControllerKind:
    """The controller a name, an import string or an entry point stands for; ValueError for an
    unknown one, `anfc_jax.controllers.errors.ControllerError` for a plug-in that fails (see
    `anfc_jax.controllers.resolve`)."""
    return registry.resolve(name)


def known_controllers() -> str:
    """The spellings an entry accepts, for error messages and --help."""
    return (
        f"{', '.join(registry.names())}, package.module:attribute or an installed entry point "
        "(each also as NAME:PRESET or NAME:GAINS_FILE)"
    )


@dataclasses.dataclass(frozen=True)
class Entry:
    """One compared controller with its gains.

    Attributes:
      label: the spec as written ("anfc", "anfc:robust", "mypkg.mod:ctrl:tuned").
      controller: the controller reference the configs and the simulator are given.
      kind: the resolved controller.
      gains_ref: a preset name of `kind`, or the absolute path of a gains file.
    """

    label: str
    controller: str
    kind: ControllerKind
    gains_ref: str

    @property
    def knows(self) -> str:
        """What the controller assumes about the plant: "none", "nominal model" or "model
        structure" (see `anfc_jax.controllers.ControllerKind`)."""
        return self.kind.knows

    def gains(self) -> Any:
        """The gains object of this entry."""
        if self.gains_ref in self.kind.presets:
            return self.kind.preset(self.gains_ref)
        return load_gains(self.gains_ref)

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description: controller, preset or file, what it knows, the gains."""
        return {
            "controller": self.controller,
            "preset": self.gains_ref,
            "knows": self.knows,
            "gains": gains_to_dict(self.gains()),
        }


def _with_gains(label: str, controller: str, kind: ControllerKind, ref: str) -> Entry:
    if ref in kind.presets:
        return Entry(label, controller, kind, ref)
    path = Path(ref)
    if not path.is_file():
        raise ValueError(
            f"controller {label!r}: {ref!r} is neither a preset of {controller!r} "
            f"({', '.join(kind.presets)}) nor a gains file"
        )
    entry = Entry(label, controller, kind, str(path.resolve()))
    got = registry.kind_of(entry.gains())
    if got != kind.name:
        raise ValueError(f"controller {label!r}: {ref} holds {got} gains, not {kind.name}")
    return entry


def parse_entry(spec: str | ControllerKind, allowed: str | None = None) -> Entry:
    """The entry of "CONTROLLER" or "CONTROLLER:PRESET" (PRESET may be a gains file), or of a
    `ControllerKind` object with its default preset (registered under its name, so that the
    sweep and search configs, which name controllers, find it; a name taken by another kind
    is a ValueError).

    A spec that names no controller is a ValueError listing `allowed` (default
    `known_controllers()`); one that reaches a plug-in which fails (a module that is missing
    or raises, an attribute that is not there, a taken name) is that plug-in's
    `anfc_jax.controllers.errors.ControllerError`: the spec's head when it reaches one (so
    "my_entry_point:soft" reports the entry point), else the spec as a whole. A head that is a
    controller name (registered or an installed entry point's) makes the spec NAME:PRESET or
    NAME:GAINS_FILE at once: "anfc:robust" never imports a module called "anfc".
    """
    if isinstance(spec, ControllerKind):
        kind = registry.register(spec)
        return Entry(kind.name, kind.name, kind, kind.default_preset)
    spec = spec.strip()
    head, sep, ref = spec.rpartition(":")
    if sep and head in registry.available():  # NAME:PRESET of a name: never tried as an import
        return _with_gains(spec, head, resolve_controller(head), ref)
    whole: ControllerError | None = None
    try:
        kind = resolve_controller(spec)
    except ControllerError as e:
        whole = e
    except ValueError:
        pass
    else:
        return Entry(spec, spec, kind, kind.default_preset)
    if sep and head:
        try:
            kind = resolve_controller(head)
        except ControllerError:
            raise
        except ValueError:
            pass
        else:
            return _with_gains(spec, head, kind, ref)
    if whole is not None:
        raise whole
    raise ValueError(f"controller {spec!r} is unknown: allowed {allowed or known_controllers()}")


def parse_entries(specs: str | ControllerKind | list[str | ControllerKind]) -> list[Entry]:
    """Entries of a comma-separated list (or a list of such lists and `ControllerKind`
    objects); labels must be unique."""
    items = [specs] if isinstance(specs, str | ControllerKind) else list(specs)
    kinds = [item for item in items if isinstance(item, ControllerKind)]
    items = [item for item in items if not isinstance(item, ControllerKind)]
    names = [s.strip() for item in items for s in item.split(",") if s.strip()]
    names += [k.name for k in kinds]
    if not names:
        raise ValueError(f"--controllers names no controller: allowed {known_controllers()}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--controllers lists {', '.join(dup)} twice")
    for k in kinds:
        registry.register(k)
    return [parse_entry(n) for n in names]


def default_specs() -> list[str]:
    """Every registered controller with its default preset, then its robust and tuned ones."""
    out = []
    for name in registry.names():
        kind = resolve_controller(name)
        out.append(name)
        out += [f"{name}:{p}" for p in ("robust", "tuned") if p in kind.presets]
    return out
