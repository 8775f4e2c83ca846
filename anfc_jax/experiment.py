"""What the experiment configs of `anfc sweep`, `anfc tune` and `anfc falsify` share.

Each tool reads a TOML file (or a dict), applies ``--set KEY=VALUE`` overrides and validates
every key before anything is traced; this module holds the parts that must behave the same in
all three:

- reading the source (`read_source`) and the overrides (`apply_overrides`): KEY is a dotted
  path into the table; a run of its segments may name a quoted dotted key of the file
  (``space.surface.stiffness.high`` reaches ``[space] "surface.stiffness" = {...}``), and a
  number segment indexes an array of tables (``stages.0.steps``); VALUE is a TOML value, or a
  bare string when it does not parse as one;
- the validators of config values (`anfc_jax.validate`: `check_int`, `check_float`,
  `check_transient`, `check_choice`, `check_bool`, `check_table`), whose ValueError names the
  key and the allowed values;
- the controller name and its gains, given as a preset name or a gains file
  (`resolve_controller`, `resolve_gains`). A relative gains path is looked up in the config
  file's directory, then in the current directory (a config given as a dict has only the
  current directory), so a file beside the config and a path typed in ``--set`` both work;
- setting named fields on a (batched, possibly traced) `Scenario` (`set_fields`);
- the progress bar of a long run (`progress`).
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.controllers import registry
from anfc_jax.gains_io import load_gains

# ------------------------------------------------------------------------- source, --set


def read_source(source: str | Path | Mapping[str, Any], kind: str) -> tuple[dict, Path, str]:
    """(raw table, the config file's directory, name) of a config given as a TOML file or as a
    dict (then the directory is the cwd and the name is `kind`); a missing or malformed file is
    a ValueError naming it as a `kind` config."""
    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), Path.cwd(), kind
    path = Path(source)
    if not path.is_file():
        raise ValueError(f"{kind} config {str(path)!r} does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{kind} config {str(path)!r} is not valid TOML: {e}") from None
    return raw, path.resolve().parent, path.stem


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b=VALUE"`` -> (["a", "b"], value); VALUE is parsed as TOML, else kept as a string."""
    key, sep, text = item.partition("=")
    if not sep:
        raise ValueError(f"--set {item!r}: expected KEY=VALUE")
    parts = key.strip().split(".")
    if any(not p for p in parts):
        raise ValueError(f"--set {item!r}: the key must be dotted names, e.g. space.noise.high")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return parts, value


def _index(item: str, where: str, node: list, part: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        allowed = f"0 to {len(node) - 1}" if node else "none (the array is empty)"
        raise ValueError(
            f"--set {item!r}: {where} has no entry {part!r}: allowed indices {allowed}"
        )
    return int(part)


def apply_overrides(raw: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of `raw` with each ``KEY=VALUE`` applied (see the module docstring).

    Tables missing on the way are created (the config's own validation then refuses unknown
    keys); a segment that names an existing value, or an index outside an array, is refused.
    """
    out = copy.deepcopy(dict(raw))
    for item in overrides:
        parts, value = parse_override(item)
        node: Any = out
        i = 0
        while True:
            where = ".".join(parts[:i]) or "the config"
            if isinstance(node, list):
                j = _index(item, where, node, parts[i])
                if i == len(parts) - 1:
                    node[j] = value
                    break
                node, i = node[j], i + 1
                continue
            if not isinstance(node, dict):
                raise ValueError(f"--set {item!r}: {where} is a value, not a table")
            # the longest run of segments that names an existing key (a quoted dotted key)
            for j in range(len(parts), i, -1):
                k = ".".join(parts[i:j])
                if k in node and (j == len(parts) or isinstance(node[k], dict | list)):
                    break
            else:
                j, k = i + 1, parts[i]
            if j == len(parts):
                node[k] = value
                break
            if k in node and not isinstance(node[k], dict | list):
                raise ValueError(f"--set {item!r}: {'.'.join(parts[:j])} is a value, not a table")
            node, i = node.setdefault(k, {}), j
    return out


# ---------------------------------------------------------------------- controllers, gains


def resolve_controller(key: str, name: Any) -> str:
    """The controller a config names, checked by `anfc_jax.controllers.resolve` (a registered
    name, "package.module:attribute" or an installed entry point's name; the built-in-only
    switch refuses the last two), else a ValueError naming `key`. The name is kept as written,
    so that other processes resolve it again."""
    try:
        registry.resolve(name)
    except ValueError as e:
        raise ValueError(f"{key} = {name!r}: {e}") from e
    return name


def presets_of(controller: str) -> tuple[str, ...]:
    """The preset names of a controller."""
    return tuple(registry.resolve(controller).presets)


def default_preset(controller: str) -> str:
    """The name of a controller's default preset."""
    return registry.resolve(controller).default_preset


def resolve_gains(key: str, controller: str, value: Any, root: Path) -> tuple[Any, str | None]:
    """(gains, absolute file path or None) of a preset name or a gains file.

    Args:
      key: the config key, for messages.
      controller: the (resolved) controller the gains are for.
      value: a preset name of `controller`, or a gains file (JSON/TOML; absolute, or relative
        to `root`, then to the cwd).
      root: the config file's directory.

    Raises:
      ValueError: naming `key` and the presets, if `value` is neither, or if the file holds
        another controller's gains.
    """
    presets = presets_of(controller)
    if not isinstance(value, str):
        raise ValueError(
            f"{key} = {value!r} must be a preset name ({', '.join(presets)}) or a gains file"
        )
    if value in presets:
        return registry.resolve(controller).preset(value), None
    tried = [Path(value)] if Path(value).is_absolute() else [root / value, Path.cwd() / value]
    path = next((p for p in tried if p.is_file()), None)
    if path is None:
        where = " or ".join(dict.fromkeys(repr(str(p)) for p in tried))
        raise ValueError(
            f"{key} = {value!r} is neither a preset of {controller!r} (allowed "
            f"{', '.join(presets)}) nor a gains file (no such file: {where})"
        )
    gains = load_gains(path)
    got = registry.kind_of(gains)
    if got != controller:
        raise ValueError(
            f"{key} = {value!r} holds {got} gains, but the controller is {controller!r}"
        )
    return gains, str(path.resolve())


# ----------------------------------------------------------------------- scenario fields


def field_names(sc: Any) -> tuple[str, ...]:
    """The dotted names of a Scenario's array fields ("mass_factor", "arm.l2", ...)."""
    leaves = jax.tree_util.tree_flatten_with_path(sc)[0]
    return tuple(".".join(str(getattr(k, "name", k)) for k in path) for path, _ in leaves)


def set_fields(sc: Any, values: Mapping[str, Any], *, validate: bool = False) -> Any:
    """`sc` with each named field (dotted, e.g. "surface.stiffness") set to its value.

    A value's axes line up with the leading axes of the field, and it is broadcast over the
    rest: a scalar fills a field, a (B,) column fills a batched field row by row, and a vector
    field (the joint frictions) takes the value on every joint. Values may be traced; the
    Scenario is rebuilt through its pytree, so no validation sees a tracer, and a numpy value
    stays numpy. Unknown names raise ValueError listing the allowed ones.

    Args:
      sc: a Scenario, or a stack of them.
      values: field name -> value.
      validate: rebuild the result through its constructors, so that each group's and the
        Scenario's own checks (ranges, reach) run on the new values, which must then be
        concrete; the fields come back as JAX arrays, as from any constructor.
    """
    names = field_names(sc)
    for n in values:
        if n not in names:
            raise ValueError(f"Scenario field {n!r} is unknown: allowed {', '.join(names)}")
    leaves, treedef = jax.tree_util.tree_flatten(sc)
    out = []
    for name, leaf in zip(names, leaves, strict=True):
        if name not in values:
            out.append(leaf)
            continue
        v = values[name]
        xp = jnp if isinstance(v, jax.Array) or isinstance(leaf, jax.Array) else np
        v = xp.asarray(v)
        shape = np.shape(leaf)
        v = v.reshape(*v.shape, *[1] * (len(shape) - v.ndim))
        out.append(xp.broadcast_to(v, shape).astype(v.dtype))
    sc = jax.tree_util.tree_unflatten(treedef, out)
    return _rebuilt(sc) if validate else sc


def _rebuilt(obj: Any) -> Any:
    """`obj` through its constructor, nested dataclasses first, so every __post_init__ runs."""
    groups = {
        f.name: _rebuilt(getattr(obj, f.name))
        for f in dataclasses.fields(obj)
        if dataclasses.is_dataclass(getattr(obj, f.name))
    }
    return dataclasses.replace(obj, **groups)


# ------------------------------------------------------------------------------ progress


class _NoBar:
    """What a run calls on its progress bar, where tqdm is not installed: the counts go
    nowhere, a message line is printed as tqdm would print it."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **values: Any) -> None:
        pass

    def write(self, line: str) -> None:
        print(line)

    def close(self) -> None:
        pass


def progress(total: int, initial: int, quiet: bool, desc: str, unit: str = "it") -> Any:
    """A tqdm bar on stderr (with the time left); off when `quiet` or stderr is not a
    terminal. Without tqdm, an object with the same `update`, `set_postfix`, `write` and
    `close` that shows no bar."""
    try:
        # optional: tqdm comes with the 'sweep' extra
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - depends on the environment
        if not quiet:
            print("(install tqdm, the 'sweep' extra, for a progress bar)", file=sys.stderr)
        return _NoBar()
    return tqdm(
        total=total,
        initial=initial,
        unit=unit,
        desc=desc,
        disable=quiet or not sys.stderr.isatty(),
        smoothing=0.1,
        dynamic_ncols=True,
    )
