"""A persistent cache of exported programs: a warm start skips tracing and lowering.

JAX's persistent compilation cache is keyed on the lowered program, so a new process still
traces and lowers the whole unrolled closed-loop step (about 1.3 s for the paper run; about
2.7 s for the tuning gradient, `anfc_jax.tune.loss.batch_value_and_grad`) before it can load the
compiled executable. This cache keeps the lowered program itself, serialised with
`jax.export`, keyed on everything that determines it: the static arguments (by content,
`_static_token`: a controller by the content hash of its code, `anfc_jax.fingerprint`;
the tuning loss's frozen settings field by field), the argument tree,
every leaf's shape, dtype and device count, the backend, 64-bit mode, XLA:CPU multi-output
fusion on or off (`anfc_jax.xla_flags`), and the contents of this package's source files and
the JAX version (any code change starts a new entry). A hit deserialises the
program and compiles it, which the compilation cache then serves. A program whose inputs are
spread over several devices (a batch sharded over the local devices, `shard_map` inside) is
exported with those shardings and runs on the same number of devices (part of the key).

Off unless `enable(directory)` is called (the `anfc` command does, next to the compilation
cache). Calls with traced arguments (under `jit`, `grad`, `vmap`) bypass it, so `simulate` stays
differentiable; so do calls when `flatbuffers` (needed by `jax.export` serialisation) is missing.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import fingerprint, xla_flags

_DIR: Path | None = None
_LOADED: dict[str, Callable[..., Any]] = {}
# programs read from the directory and programs exported (and written) in this process
_COUNTS = {"loaded": 0, "exported": 0}


def enable(directory: Path | None) -> None:
    """Keep exported programs in `directory` (None turns the cache off)."""
    global _DIR
    if directory is not None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
    _DIR = directory


def directory() -> Path | None:
    """The cache directory, or None when the cache is off."""
    return _DIR


def counts() -> dict[str, int]:
    """How many programs this process has read from the cache directory ("loaded": hits) and
    exported and written to it ("exported": misses)."""
    return dict(_COUNTS)


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    return hashlib.sha256(f"{jax.__version__} {fingerprint.package_digest()}".encode()).hexdigest()


@functools.lru_cache(maxsize=1)
def _serialisation_available() -> bool:
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        return False
    return True


def cached_call(fn: Callable[..., Any], args: tuple, statics: dict[str, Any]) -> Any:
    """fn(*args, **statics), through the cache when it is on and every argument is concrete.

    fn must be a pure (jittable) function of the array leaves of `args`; `statics` are hashable
    static arguments. The result is the same as calling fn directly.
    """
    if _DIR is None:
        return fn(*args, **statics)
    leaves, treedef = jax.tree_util.tree_flatten(args)
    if any(isinstance(x, jax.core.Tracer) for x in leaves) or not _serialisation_available():
        return fn(*args, **statics)
    arrays = _committed([jnp.asarray(x) for x in leaves])
    if any(jax.dtypes.issubdtype(a.dtype, jax.dtypes.extended) for a in arrays):
        return fn(*args, **statics)  # typed PRNG keys: not handled here
    tokens = {k: _static_token(v) for k, v in statics.items()}
    if any(t is None for t in tokens.values()):
        return fn(*args, **statics)  # a static without stable content (see `_static_token`)
    signature = repr((
        getattr(fn, "__qualname__", repr(fn)), sorted(tokens.items()), str(treedef),
        [(a.shape, str(a.dtype), bool(a.weak_type), len(a.devices())) for a in arrays],
        jax.default_backend(), bool(jax.config.jax_enable_x64), xla_flags.fusion_enabled(),
        _source_digest(),
    ))  # fmt: skip
    key = hashlib.sha256(signature.encode()).hexdigest()[:40]
    # in this process the statics themselves key the program too: two objects with equal
    # content hashes (say, two copies of one controller) still never share a loaded program
    loaded_key = (key, tuple(sorted((k, _identity(v)) for k, v in statics.items())))
    call = _LOADED.get(loaded_key)
    if call is None:
        call = jax.jit(_exported(fn, treedef, arrays, statics, _DIR / f"{key}.jaxexport").call)
        _LOADED[loaded_key] = call
    return call(*arrays)


def _static_token(value: Any) -> str | None:
    """A static argument's part of the persistent key, built from its content; None when some
    part has no stable content across processes (the call is then never cached).

    - an object with a `fingerprint()` (a `ControllerKind`: a content hash of its code, None
      when that has none): its type's name and the digest;
    - None, bools, numbers, strings, bytes and enum members: their repr (a float's repr is
      exact, so two different floats never share a token);
    - a numpy array or scalar: its dtype, shape and a hash of its bytes (its repr rounds and
      elides, so two arrays could print alike);
    - a dataclass (a frozen `LossSpec`, a `ParamSpace` of `ParamSpec`s), a tuple or list, a
      dict or a (frozen) set: its type's name and the tokens of its fields, items or members,
      recursively;
    - anything else (a function, an object whose repr may be its address): None.
    """
    fingerprint = getattr(value, "fingerprint", None)
    if callable(fingerprint):
        digest = fingerprint()
        return None if digest is None else f"{type(value).__qualname__}:{digest}"
    if value is None or isinstance(value, bool | int | float | complex | str | bytes | enum.Enum):
        return repr(value)
    if isinstance(value, np.ndarray | np.generic):
        a = np.asarray(value)
        if a.dtype.hasobject:
            return None
        digest = hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
        return f"ndarray({a.dtype.str}, {a.shape}, {digest})"
    name = f"{type(value).__module__}.{type(value).__qualname__}"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        items = [(f.name, getattr(value, f.name)) for f in dataclasses.fields(value)]
    elif isinstance(value, tuple | list):
        items = list(enumerate(value))
    elif isinstance(value, dict):
        items = list(value.items())
    elif isinstance(value, frozenset | set):
        items = [(None, v) for v in value]
    else:
        return None
    parts = []
    for k, v in items:
        kt, vt = _static_token(k), _static_token(v)
        if kt is None or vt is None:
            return None
        parts.append(f"{kt}={vt}")
    if isinstance(value, frozenset | set):
        parts.sort()  # a set's iteration order is not its content
    return f"{name}({', '.join(parts)})"


def _spread(a: Any) -> bool:
    """Whether an array lives on more than one device."""
    sharding = getattr(a, "sharding", None)
    return sharding is not None and len(sharding.device_set) > 1


def _committed(arrays: list) -> list:
    """The arguments, those on no device in particular (uncommitted: made by `jnp.asarray`)
    committed to the one device the others are on (where they are if none is committed).
    A call with an earlier call's outputs (committed: a tuning step's updated parameters)
    then runs the program the first call compiled, not a second one for the new placement.
    Left as they are when an argument is spread over several devices (the others then go
    where it is) or when committed ones lie on different devices (the call refuses that)."""
    if not arrays or any(_spread(a) for a in arrays):
        return arrays
    devices = {d for a in arrays if a.committed for d in a.devices()}
    if len(devices) > 1:
        return arrays
    target = devices.pop() if devices else next(iter(arrays[0].devices()))
    return [a if a.committed else jax.device_put(a, target) for a in arrays]


def _identity(value: Any) -> Any:
    return id(value) if callable(getattr(value, "fingerprint", None)) else repr(value)


def _exported(fn: Callable[..., Any], treedef: Any, arrays: list, statics: dict[str, Any],
              path: Path) -> Any:  # fmt: skip
    if path.exists():
        try:
            exp = jax.export.deserialize(bytearray(path.read_bytes()))
            _COUNTS["loaded"] += 1
            return exp
        except Exception:  # noqa: BLE001 (a torn or stale file: export it again)
            pass

    def flat(*xs: Any) -> Any:
        return fn(*jax.tree_util.tree_unflatten(treedef, xs), **statics)

    # an array sharded over several devices (a batch split over the local devices) keeps its
    # sharding; one on a single device (gains, keys: placed wherever the caller made them)
    # stays unspecified, so it goes where the sharded ones are instead of clashing with them
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type,
                                  sharding=a.sharding if _spread(a) else None)
             for a in arrays]  # fmt: skip
    exp = jax.export.export(jax.jit(flat))(*specs)
    _COUNTS["exported"] += 1
    tmp = None
    try:  # atomically: a reader sees the whole file or none (a failed write only costs speed)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(exp.serialize())
        os.replace(tmp, path)
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    return exp
