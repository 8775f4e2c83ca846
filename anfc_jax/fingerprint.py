"""The content hash of a controller: what the export cache keys a compiled program on.

`fingerprint(kind)` is a SHA-256 over everything that decides the program a `ControllerKind`
traces to, stable across processes, or None when some part has no stable content (the kind is
then never cached across processes; within one process jit keys on the object itself, so it
still runs, only without the persistent cache). `uncacheable_reason(kind)` says which part and
why. The walk starts at the kind's fields (its controller's init, step and prepare, its gains
class and presets) and follows what they reach:

What is hashed:
- functions of the walked code (below): module and qualified name, the contents of closure
  cells, defaults and keyword defaults, and every global name their code (nested functions,
  lambdas and comprehensions included) refers to, resolved in their module: a function or class
  is walked in turn, a module contributes the attributes the code names from it (``helper.f``,
  ``helper.GAIN``), anything else (a module-level constant) is hashed by value;
- the source of every module of the walked code that is reached, byte for byte; this package
  (``anfc_jax``) is versioned by its own sources, all of its ``.py`` files hashed once per process
  (`package_digest`), so a built-in controller changes its fingerprint with any edit of the
  package; its functions and classes then count by name (a closure it made by the values it
  holds);
- classes of the walked code: module, name, bases, the methods written in their source and their
  class-level constants by value (methods a decorator generates, a dataclass's ``__init__``, are
  determined by the hashed source and skipped);
- a module held as a value: its source and every name it defines, functions and classes
  walked, constants by value;
- values: None, bools, numbers, strings, bytes (their repr, exact for floats), enum members, NumPy
  and JAX arrays and scalars by dtype, shape and the bytes of their contents (never a repr: NumPy
  elides large arrays), tuples, lists, dicts, sets (sorted), NamedTuples, dataclass instances and
  registered JAX pytrees (their type, static data and children), ``functools.partial`` (function,
  arguments, keywords), bound methods (function and the object), a wrapper with ``__wrapped__``
  (a jitted function: the function it wraps), paths and dtypes by their text;
- code outside the walked code (NumPy, JAX, the standard library, any installed package) by its
  qualified name only (a function a library made at run time, ``jax.vmap(f)``, by its closure's
  contents too, a bare ``object()`` in it being the library's sentinel):
  their versions are the environment's, and the export cache keys on JAX's version.

The walked code: the modules of this package, of the top-level packages that define the kind's
own functions and classes (a plug-in's package; never the standard library, NumPy, SciPy, JAX or
optax, even for a kind whose ``record`` is ``jnp.sum``), and any module whose file lies outside
the Python installation's standard library and site-packages (a local helper package on the
path).

What makes a kind uncacheable (None):
- a function without a source file that is not a library's named function (a lambda from
  ``exec``, code typed at the interactive prompt);
- a value without stable content: an object of any other type (a plain instance whose repr is its
  address, an open file, a lock, a traced array, an object array);
- a read of the environment, whose result no static walk can see: the walked code naming
  ``environ``, ``environb``, ``getenv`` or ``getenvb`` (``os.environ[...]``, ``os.getenv(...)``,
  ``from os import environ``; conservatively, an attribute of that name of anything), or a value
  that is one of them (a closure over ``os.environ``).

What it cannot see (the rule's blind spots): the environment read any other way (through a
library, ``os.popen``, a file); files the code reads while tracing (a path is hashed by its text,
not the file's contents); state of the walked code changed after the kind was fingerprinted (the
result is memoised per kind object, `fingerprint` runs once per kind per process); attributes
read from an object the walk cannot resolve statically (``self.x`` of an object made at trace
time); a source file edited on disk after its module was imported (the file is read when the
kind is first fingerprinted, not when it was imported); and code of another installed package
(only its name, and JAX's version, are part of the key).
"""

from __future__ import annotations
import __future__

import dataclasses
import enum
import functools
import hashlib
import os
import site
import sys
import sysconfig
import types
import weakref
from pathlib import Path, PurePath
from typing import Any

import numpy as np

# Names whose appearance in the walked code is a read of the environment.
ENV_NAMES = frozenset({"environ", "environb", "getenv", "getenvb"})
_ENV_OBJECTS = tuple(getattr(os, n) for n in sorted(ENV_NAMES) if hasattr(os, n))
_OWN_PACKAGE = __name__.partition(".")[0]
# Never walked even when a kind's field is one of their functions (`record=jnp.sum`): the
# standard library and the numerical libraries this package is built on count by name.
_NEVER_WALKED = frozenset(sys.stdlib_module_names) | {
    "",
    "jax",
    "jaxlib",
    "numpy",
    "scipy",
    "optax",
    "ml_dtypes",
    "opt_einsum",
}
# A compound value's token longer than this is replaced by its digest (bounded memory).
_SHORT = 256


class _UncacheableError(Exception):
    """Raised inside the walk: some part of the kind has no stable content (the message says
    which part and why)."""


@dataclasses.dataclass(frozen=True)
class _Result:
    presets: tuple[tuple[str, int], ...]
    digest: str | None
    reason: str | None


_MEMO: weakref.WeakKeyDictionary[Any, _Result] = weakref.WeakKeyDictionary()


def fingerprint(kind: Any) -> str | None:
    """The content hash (hex SHA-256) of a `ControllerKind`, or None when it is uncacheable across
    processes (module docstring). Memoised per kind object."""
    return _result(kind).digest


def uncacheable_reason(kind: Any) -> str | None:
    """Why `fingerprint(kind)` is None (the part of the kind and the value or code that has no
    stable content), or None when the kind has a fingerprint."""
    return _result(kind).reason


def _result(kind: Any) -> _Result:
    # presets may be added after the kind was made (`load_packaged_presets`): part of the memo key
    presets = tuple((n, id(f)) for n, f in getattr(kind, "presets", {}).items())
    cached = _MEMO.get(kind)
    if cached is not None and cached.presets == presets:
        return cached
    walker = _Walker(_walked_packages(kind))
    try:
        digest, reason = walker.root(kind), None
    except _UncacheableError as e:
        digest, reason = None, f"controller {getattr(kind, 'name', kind)!r}: {e}"
    result = _Result(presets, digest, reason)
    _MEMO[kind] = result
    return result


@functools.cache
def package_digest(package: str = _OWN_PACKAGE) -> str:
    """A hash of every ``.py`` file of an importable package (relative paths and contents), read
    once per process."""
    module = sys.modules.get(package) or __import__(package)
    root = Path(module.__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _library_dirs() -> tuple[Path, ...]:
    names = ("stdlib", "platstdlib", "purelib", "platlib")
    dirs = {sysconfig.get_paths().get(n) for n in names}
    try:
        dirs.update(site.getsitepackages())
        dirs.add(site.getusersitepackages())
    except AttributeError:  # pragma: no cover - a virtualenv without site's helpers
        pass
    return tuple(Path(d).resolve() for d in dirs if d)


@functools.lru_cache(maxsize=4096)
def _is_user_file(filename: str) -> bool:
    """Whether a real file lies outside the standard library and site-packages."""
    path = Path(filename)
    if not path.is_file():
        return False
    path = path.resolve()
    return not any(path.is_relative_to(d) for d in _library_dirs())


@functools.lru_cache(maxsize=4096)
def _defined_in(module_name: Any, filename: str) -> bool:
    """Whether code of that file belongs to that module's top-level package (or is a user
    file): false for a library's wrapper that copied another function's ``__module__``."""
    if _is_user_file(filename):
        return True
    top = sys.modules.get(_top(module_name))
    places = list(getattr(top, "__path__", None) or [getattr(top, "__file__", None)])
    path = Path(filename).resolve()
    return any(p is not None and (path == Path(p).resolve() or path.is_relative_to(
        Path(p).resolve())) for p in places)  # fmt: skip


def _top(module_name: Any) -> str:
    return module_name.partition(".")[0] if isinstance(module_name, str) else ""


def _walked_packages(kind: Any) -> frozenset[str]:
    """This package and the top-level packages defining the kind's own functions and classes."""
    tops = {_OWN_PACKAGE}

    def add(v: Any, depth: int) -> None:
        v = getattr(v, "__func__", v)
        if isinstance(v, functools.partial):
            v = v.func
        if not isinstance(v, types.FunctionType | type | types.ModuleType):
            v = getattr(v, "__wrapped__", v)  # a jitted function: the one it wraps
        if isinstance(v, types.ModuleType):
            tops.add(_top(v.__name__))
        elif isinstance(v, types.FunctionType | type):
            tops.add(_top(v.__module__))
        if depth and isinstance(v, tuple | list):
            for x in v:
                add(x, depth - 1)
        elif depth and isinstance(v, dict):
            for x in v.values():
                add(x, depth - 1)

    for _, v in _fields(kind):
        add(v, 2)
    return frozenset(tops - _NEVER_WALKED)


def _fields(kind: Any) -> list[tuple[str, Any]]:
    """The kind's fields (a dataclass's, else its instance attributes by name)."""
    if dataclasses.is_dataclass(kind):
        return [(f.name, getattr(kind, f.name)) for f in dataclasses.fields(kind)]
    return sorted(vars(kind).items())


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', None)}.{getattr(obj, '__qualname__', None)}"


def _named(obj: Any) -> bool:
    """Whether obj is what its module's attribute of its qualified name is (a stable name)."""
    module = sys.modules.get(getattr(obj, "__module__", None) or "")
    qualname = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", None)
    if module is None or not isinstance(qualname, str) or "<" in qualname:
        return False
    found: Any = module
    for part in qualname.split("."):
        found = getattr(found, part, None)
    return found is obj


def _code_names(code: types.CodeType) -> set[str]:
    """The global and attribute names a code object and the code nested in it refer to."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _short(prefix: str, text: str) -> str:
    if len(text) <= _SHORT:
        return f"{prefix}({text})"
    return f"{prefix}#{hashlib.sha256(text.encode()).hexdigest()}"


def _dunder(name: str) -> bool:
    return name.startswith("__") and name.endswith("__")


class _Walker:
    """One fingerprint's walk: tokens by object identity (a repeat, or a cycle, becomes a
    reference to the first visit's index, so the result is the same in every process)."""

    def __init__(self, packages: frozenset[str]) -> None:
        self.packages = packages
        self.sources: dict[str, str] = {}  # module name (or file) -> digest of its source
        self.files: dict[str, str] = {}
        self.memo: dict[int, str] = {}
        self.active: dict[int, int] = {}
        self.keep: list[Any] = []  # memoised objects stay alive, so their ids stay theirs
        self.visits = 0
        self.trail: list[str] = []

    # -- the kind ---------------------------------------------------------------------------
    def root(self, kind: Any) -> str:
        self.active[id(kind)] = self.visits
        self.visits += 1
        parts = [f"kind:{_qualname(type(kind))}"]
        for name, v in _fields(kind):
            parts.append(f"{name}={self.at(name, v)}")
        h = hashlib.sha256("\n".join(parts).encode())
        for name, digest in sorted(self.sources.items()):
            h.update(f"\nsource {name} {digest}".encode())
        return h.hexdigest()

    def at(self, label: str, value: Any, how: Any = None) -> str:
        self.trail.append(label)
        try:
            return (how or self.value)(value)
        finally:
            self.trail.pop()

    def fail(self, why: str) -> _UncacheableError:
        return _UncacheableError(f"{' -> '.join(self.trail) or 'the kind'}: {why}")

    def compound(self, obj: Any, build: Any) -> str:
        key = id(obj)
        if key in self.memo:
            return self.memo[key]
        if key in self.active:
            return f"@{self.active[key]}"
        self.active[key] = self.visits
        self.visits += 1
        self.keep.append(obj)
        try:
            token = build(obj)
        finally:
            del self.active[key]
        self.memo[key] = token
        return token

    # -- sources ----------------------------------------------------------------------------
    def walks_module(self, name: Any, filename: Any) -> bool:
        return _top(name) in self.packages or (
            isinstance(filename, str) and _is_user_file(filename)
        )

    def add_source(self, module_name: Any, filename: Any) -> None:
        if _top(module_name) == _OWN_PACKAGE:
            self.sources[f"{_OWN_PACKAGE} (package)"] = package_digest(_OWN_PACKAGE)
            return
        if not isinstance(filename, str) or not Path(filename).is_file():
            raise self.fail(f"module {module_name} has no source file ({filename})")
        digest = self.files.get(filename)
        if digest is None:
            digest = hashlib.sha256(Path(filename).read_bytes()).hexdigest()
            self.files[filename] = digest
        key = str(module_name)
        previous = self.sources.get(key)
        if previous is not None and previous != digest:  # two files under one module name
            key = f"{module_name} {digest}"
        self.sources[key] = digest

    # -- values -----------------------------------------------------------------------------
    def value(self, v: Any) -> str:
        if v is None or isinstance(v, bool | int | float | complex | str | bytes):
            return f"{type(v).__name__}:{v!r}"
        if any(v is e for e in _ENV_OBJECTS):
            raise self.fail("reads the environment (os.environ / os.getenv): not cacheable")
        if isinstance(v, enum.Enum):
            return f"enum:{self.at('type', type(v))}.{v.name}"
        if isinstance(v, np.ndarray | np.generic):
            return self.array(np.asarray(v))
        if isinstance(v, np.dtype):
            return f"dtype:{v.str}:{v}"
        if isinstance(v, PurePath):
            return f"path:{v.as_posix()}"
        if isinstance(v, range | slice | __future__._Feature) or v is Ellipsis:
            return repr(v)
        if isinstance(v, types.ModuleType):
            return self.compound(v, self.module_value)
        if isinstance(v, type):
            return self.compound(v, self.cls)
        if isinstance(v, types.FunctionType):
            return self.compound(v, self.function)
        if isinstance(v, types.MethodType):
            return self.compound(
                v,
                lambda m: _short(
                    "method", f"{self.at('__func__', m.__func__)},{self.at('__self__', m.__self__)}"
                ),
            )
        if isinstance(v, functools.partial):
            return self.compound(v, self.partial)
        if isinstance(v, _BUILTIN_DESCRIPTORS):  # str.join, object.__init__
            return f"builtin:{_qualname(v.__objclass__)}.{v.__name__}"
        if isinstance(v, types.BuiltinFunctionType | types.MethodWrapperType):
            owner = getattr(v, "__self__", None)
            if owner is None or isinstance(owner, types.ModuleType):  # len, math.sin
                return f"builtin:{getattr(owner, '__name__', 'builtins')}.{v.__name__}"
            if isinstance(owner, type):  # tuple.__new__, dict.fromkeys
                return f"builtin:{_qualname(owner)}.{v.__name__}"
            return self.compound(
                v,
                lambda b: _short(  # a bound builtin ([].append)
                    f"builtin:{v.__name__}", self.at("__self__", b.__self__)
                ),
            )
        if _is_typing(v):
            text = repr(v)
            if " at 0x" in text:
                raise self.fail(f"{text} has no stable content")
            return f"typing:{text}"
        if _is_jax_array(v):
            try:
                a = np.asarray(v)
            except Exception as e:  # noqa: BLE001 (a tracer, a key array: no contents to hash)
                raise self.fail(f"a {type(v).__name__} without readable contents ({e})") from e
            return self.array(a)
        if isinstance(v, tuple | list | dict | set | frozenset):
            return self.compound(v, self.container)
        if dataclasses.is_dataclass(v):
            return self.compound(v, self.dataclass_value)
        pytree = self.pytree(v)
        if pytree is not None:
            return pytree
        if _named(v) and not self.walks_module(getattr(v, "__module__", None), None):
            return f"ref:{_qualname(v)}"  # a library's named object (a jitted function of jnp)
        wrapped = getattr(v, "__wrapped__", None)
        if wrapped is not None and wrapped is not v:
            return self.compound(
                v,
                lambda w: _short(
                    f"wrapped:{_qualname(type(w))}", self.at("__wrapped__", w.__wrapped__)
                ),
            )
        raise self.fail(
            f"a {type(v).__module__}.{type(v).__qualname__} object has no stable content "
            "(not a number, array, container, dataclass, pytree, function, class or module)"
        )

    def array(self, a: np.ndarray) -> str:
        if a.dtype.hasobject:
            raise self.fail("an object array has no stable content")
        digest = hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
        return f"array({a.dtype.str},{a.shape},{digest})"

    def container(self, v: Any) -> str:
        kind = _qualname(type(v))
        if isinstance(v, dict):
            items = [f"{self.value(k)}:{self.at(repr(k), x)}" for k, x in v.items()]
        elif isinstance(v, set | frozenset):
            items = sorted(self.value(x) for x in v)
        else:
            fields = getattr(type(v), "_fields", None)  # a NamedTuple: its fields by name
            labels = fields if isinstance(fields, tuple) and len(fields) == len(v) else None
            items = [self.at(labels[i] if labels else f"[{i}]", x) for i, x in enumerate(v)]
        if type(v) not in (tuple, list, dict, set, frozenset):  # a NamedTuple, a dict subclass
            kind = self.at("type", type(v))
        return _short(kind, ",".join(items))

    def dataclass_value(self, v: Any) -> str:
        items = [f"{f.name}={self.at(f.name, getattr(v, f.name, None))}"
                 for f in dataclasses.fields(v)]  # fmt: skip
        return _short(f"dc:{self.at('type', type(v))}", ",".join(items))

    def pytree(self, v: Any) -> str | None:
        jax = sys.modules.get("jax")
        if jax is None:
            return None
        try:
            children, treedef = jax.tree_util.tree_flatten(v, is_leaf=lambda x: x is not v)
        except Exception:  # noqa: BLE001 (a flatten rule that fails is no pytree of ours)
            return None
        if jax.tree_util.treedef_is_leaf(treedef):
            return None

        def build(node: Any) -> str:
            node_type, aux = treedef.node_data()
            kids = [self.at(f"[{i}]", c) for i, c in enumerate(children)]
            return _short(f"tree:{self.at('type', node_type)}",
                          f"{self.at('aux', aux)};{','.join(kids)}")  # fmt: skip

        return self.compound(v, build)

    def partial(self, p: functools.partial) -> str:
        args = ",".join(self.at(f"arg {i}", a) for i, a in enumerate(p.args))
        kw = ",".join(f"{k}={self.at(k, a)}" for k, a in sorted(p.keywords.items()))
        return _short("partial", f"{self.at('func', p.func)};{args};{kw}")

    # -- code -------------------------------------------------------------------------------
    def function(self, fn: types.FunctionType) -> str:
        code = fn.__code__
        name = _qualname(fn)
        if _top(fn.__module__) == _OWN_PACKAGE and _defined_in(fn.__module__, code.co_filename):
            # this package's code counts by name: its sources are hashed whole; a closure it
            # made still counts by the values it holds (a user's array, a user's function)
            self.add_source(fn.__module__, code.co_filename)
            return _short(f"own:{name}", self.cells(fn))
        walked = self.walks_module(fn.__module__, code.co_filename) and _defined_in(
            fn.__module__, code.co_filename
        )  # not a library's wrapper that copied a walked function's __module__ (jax.vmap)
        if not walked:
            if _named(fn):
                return f"ref:{name}"
            if not Path(code.co_filename).is_file():
                raise self.fail(f"{name} has no source file ({code.co_filename})")
            return _short(f"libfn:{name}", self.cells(fn, library=True))  # made at run time
        if not Path(code.co_filename).is_file():
            raise self.fail(f"{name} has no source file ({code.co_filename})")
        self.add_source(fn.__module__, code.co_filename)
        names = _code_names(code)
        env = sorted(names & ENV_NAMES)
        if env:
            raise self.fail(
                f"{name} reads the environment ({', '.join(env)}) while it runs: not cacheable "
                "(the value it reads is not part of the code)"
            )
        parts = [self.cells(fn)]
        g = fn.__globals__
        for n in sorted(names):
            if n not in g or _dunder(n):
                continue
            v = g[n]
            if isinstance(v, types.ModuleType):
                token = self.at(f"{name}: {n}", v, lambda m: self.module_ref(m, names, set()))
                parts.append(f"{n}={token}")
            else:
                parts.append(f"{n}={self.at(f'{name}: global {n}', v)}")
        return _short(f"fn:{name}", ";".join(parts))

    def cells(self, fn: types.FunctionType, library: bool = False) -> str:
        """Closure cells, defaults and keyword defaults by value; in a library's closure a bare
        ``object()`` is a sentinel (it has no contents, the library compares it by identity)."""
        parts = []
        for var, cell in zip(fn.__code__.co_freevars, fn.__closure__ or (), strict=True):
            try:
                contents = cell.cell_contents
            except ValueError:  # a cell not yet filled (a recursive inner function)
                parts.append(f"{var}=<empty>")
                continue
            if library and type(contents) is object:
                parts.append(f"{var}=<sentinel>")
                continue
            parts.append(f"{var}={self.at(f'{_qualname(fn)}: closure {var}', contents)}")
        parts.append(f"defaults={self.at(f'{_qualname(fn)}: defaults', fn.__defaults__)}")
        kw = fn.__kwdefaults__
        parts.append(f"kwdefaults={self.at(f'{_qualname(fn)}: keyword defaults', kw)}")
        return ",".join(parts)

    def module_ref(self, m: types.ModuleType, names: set[str], seen: set[int]) -> str:
        """A module a function's code names: its source and the attributes the code names."""
        filename = getattr(m, "__file__", None)
        if not self.walks_module(m.__name__, filename):
            return f"mod:{m.__name__}"
        if filename is not None:
            self.add_source(m.__name__, filename)
        seen = seen | {id(m)}
        parts = []
        for n in sorted(names):
            if _dunder(n) or n not in vars(m):
                continue
            v = vars(m)[n]
            if isinstance(v, types.ModuleType):
                if id(v) not in seen:
                    parts.append(f"{n}={self.at(n, v, lambda s: self.module_ref(s, names, seen))}")
            else:
                parts.append(f"{n}={self.at(f'{m.__name__}.{n}', v)}")
        return _short(f"mod:{m.__name__}", ";".join(parts))

    def module_value(self, m: types.ModuleType) -> str:
        """A module held as a value: its source and every name it defines."""
        filename = getattr(m, "__file__", None)
        if not self.walks_module(m.__name__, filename):
            return f"mod:{m.__name__}"
        if filename is not None:
            self.add_source(m.__name__, filename)
        parts = []
        for n, v in sorted(vars(m).items()):
            if _dunder(n):
                continue
            if isinstance(v, types.ModuleType):
                parts.append(f"{n}=mod:{v.__name__}")
            elif isinstance(v, types.FunctionType | type) and v.__module__ != m.__name__:
                parts.append(f"{n}=ref:{_qualname(v)}")  # imported: its users' code reaches it
            else:
                parts.append(f"{n}={self.at(f'{m.__name__}.{n}', v)}")
        return _short(f"modv:{m.__name__}", ";".join(parts))

    def cls(self, c: type) -> str:
        module = sys.modules.get(c.__module__)
        filename = getattr(module, "__file__", None)
        if not self.walks_module(c.__module__, filename):
            return f"cls:{_qualname(c)}"
        self.add_source(c.__module__, filename)
        if _top(c.__module__) == _OWN_PACKAGE:
            return f"cls:{_qualname(c)}"  # this package's classes: by name, sources hashed whole
        parts = [",".join(self.at(f"{c.__qualname__} base", b) for b in c.__bases__)]
        for n, raw in sorted(vars(c).items()):
            if n.startswith("_abc_"):
                continue  # the ABC machinery's cache
            v = raw.__func__ if isinstance(raw, staticmethod | classmethod) else raw
            label = f"{_qualname(c)}.{n}"
            if isinstance(v, property):
                accessors = [a for a in (v.fget, v.fset, v.fdel) if a is not None]
                parts.append(f"{n}=property({','.join(self.at(label, a) for a in accessors)})")
            elif isinstance(v, types.FunctionType):
                own = v.__module__ == c.__module__ and v.__code__.co_filename == filename
                if own or not _dunder(n):
                    parts.append(f"{n}={self.at(label, v)}")
            elif isinstance(v, functools.cached_property):
                parts.append(f"{n}=cached_property({self.at(label, v.func)})")
            elif _dunder(n) or (hasattr(type(v), "__get__") and not self.walks_module(
                    type(v).__module__, None)):  # fmt: skip
                continue  # a namedtuple's field getter, a slot: the class machinery's
            else:
                parts.append(f"{n}={self.at(label, v)}")
        return _short(f"cls:{_qualname(c)}", ";".join(parts))


_BUILTIN_DESCRIPTORS = (types.WrapperDescriptorType, types.MethodDescriptorType,
                        types.ClassMethodDescriptorType)  # fmt: skip


def _is_typing(v: Any) -> bool:
    return type(v).__module__ == "typing" or isinstance(v, types.GenericAlias | types.UnionType)


def _is_jax_array(v: Any) -> bool:
    module = type(v).__module__ or ""
    return module.partition(".")[0] in ("jax", "jaxlib") and hasattr(v, "__array__")
