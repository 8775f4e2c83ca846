"""A controller's own errors in one line: `ControllerError`, `blame` and `explain`.

A controller from outside the package (an entry point, an import string, a kind the user's own
code registers) runs its own code at three moments: when its module is imported (resolving its
name), when its presets build gains (checking them), and when its `init` and `step` (or its fast
path) are traced into the closed loop. Whatever goes wrong there is a `ControllerError`, a
`ValueError` whose one-line message names the controller, the route it came by and the cause::

    controller 'my_pd' (entry point 'my_pkg:KIND' of my-pkg 0.1): importing module 'my_pkg'
    raised RuntimeError: no licence (/.../my_pkg/__init__.py:3 in <module>)

(one line in the terminal; the route is "import string 'my_pkg:KIND'" for an import string,
"register() of module M" for a kind the user's code registered).
`anfc_jax.controllers.resolve` raises it for the import and the lookup; `blame(kind)` turns
an exception raised inside the kind's own code while tracing or checking into one
(`anfc_jax.sim.simulate` and `anfc_jax.sim.simulate_batch` run under it); `explain(exc)` does
the same for whichever registered kind's code an exception passed through (the `anfc`
command: one line for any command, the traceback with ``--traceback`` or ``ANFC_DEBUG=1``).

A kind's own code is the source files of its functions (init, step, the fast path, record, its
presets, its gains class) and, when they belong to a package, every file of that package; the
files of `anfc_jax` itself never count, so a built-in controller's error stays a traceback (a
bug of this package). An exception is the kind's when a frame of those files is on its
traceback (or on that of an exception it was raised from). A wrong result that `step` returns
without raising is not seen here: the loop's own checks name it.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from anfc_jax.controllers.registry import ControllerKind

_PACKAGE_DIR = str(Path(__file__).resolve().parent.parent)
# kind -> how it came into the registry ("anfc-jax (built in)", "entry point ...", ...)
_ROUTES: dict[Any, str] = {}


class ControllerError(ValueError):
    """An error of one controller's code or of the way it was named, in one line.

    Attributes:
      controller: the controller as written (a name, an import string) or the kind's name.
      route: how it was reached: "import string 'm:A'", "entry point 'm:A' of DIST VERSION",
        "register() of module M", "anfc-jax (built in)".
      cause: what went wrong, one line.
    """

    def __init__(self, controller: str, route: str, cause: str) -> None:
        self.controller, self.route, self.cause = controller, route, one_line(cause)
        super().__init__(f"controller {controller!r} ({route}): {self.cause}")

    def __reduce__(self) -> tuple[Any, tuple[str, str, str]]:
        return type(self), (self.controller, self.route, self.cause)


def one_line(text: Any) -> str:
    """The first non-empty line of `text` (an exception's message may run over many)."""
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return lines[0] if lines else ""


def describe(exc: BaseException) -> str:
    """'TypeError: message' in one line."""
    message = one_line(exc)
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def note_route(kind: ControllerKind, route: str) -> None:
    """Record how `kind` was registered (the registry calls this)."""
    _ROUTES.setdefault(kind, route)


def route_of(kind: ControllerKind) -> str:
    """How `kind` was registered, or where it is defined when it never was."""
    return _ROUTES.get(kind) or f"defined in module {module_of(kind)}, not registered"


def module_of(kind: ControllerKind) -> str:
    """The module of the kind's gains class (a class of its own: `register` sees to it)."""
    return getattr(kind.gains_cls, "__module__", None) or "?"


def _unwrap(fn: Any) -> Any:
    while isinstance(fn, functools.partial):
        fn = fn.func
    fn = getattr(fn, "__func__", fn)
    with contextlib.suppress(ValueError):  # a cycle of __wrapped__
        fn = inspect.unwrap(fn)
    return fn


def _roles(kind: ControllerKind) -> dict[str, Any]:
    """{role: function} of the kind's own functions (what a user would call them)."""
    ctrl = kind.controller
    roles: dict[str, Any] = {"init": ctrl.init, "step": ctrl.step, "prepare": ctrl.prepare}
    for name, preset in kind.presets.items():
        roles[f"preset {name!r}"] = preset
    return {role: _unwrap(fn) for role, fn in roles.items() if fn is not None}


@functools.lru_cache(maxsize=4096)
def _real(filename: str) -> str:
    return os.path.realpath(filename)


def _own(path: str) -> bool:
    return path == _PACKAGE_DIR or path.startswith(_PACKAGE_DIR + os.sep)


def code_places(kind: ControllerKind) -> tuple[frozenset[str], tuple[str, ...]]:
    """(files, package directories) of the kind's own code, none inside `anfc_jax`."""
    fns = list(_roles(kind).values())
    modules = {getattr(fn, "__module__", None) for fn in fns} | {kind.gains_cls.__module__}
    files = {getattr(getattr(fn, "__code__", None), "co_filename", "") for fn in fns}
    dirs: set[str] = set()
    for name in filter(None, modules):
        module = sys.modules.get(name)
        files.add(getattr(module, "__file__", None) or "")
        top = sys.modules.get(name.partition(".")[0])
        for d in getattr(top, "__path__", None) or ():  # a package: all of its files
            dirs.add(_real(d))
    real = {_real(f) for f in files if f and not f.startswith("<")}
    # neither this package nor a folder that holds it (a namespace package around it)
    dirs = {d for d in dirs if not _own(d) and not _PACKAGE_DIR.startswith(d + os.sep)}
    return frozenset(f for f in real if not _own(f)), tuple(sorted(dirs))


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    todo = [exc]
    while todo and len(seen) < 32:
        e = todo.pop(0)
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]


def culprit(exc: BaseException, kind: ControllerKind) -> str | None:
    """What `kind`'s own code did wrong in `exc`, in one line ("step raised TypeError: ... (FILE:
    LINE in FUNCTION)"), or None when no frame of its code is on the traceback."""
    files, dirs = code_places(kind)
    if not files and not dirs:
        return None
    codes = {getattr(fn, "__code__", None): role for role, fn in _roles(kind).items()}
    codes.pop(None, None)
    for e in _chain(exc):
        frames = [f for f, _ in traceback.walk_tb(e.__traceback__)]
        lines = [n for _, n in traceback.walk_tb(e.__traceback__)]
        mine = [i for i, f in enumerate(frames) if _is_in(_real(f.f_code.co_filename), files, dirs)]
        if not mine:
            continue
        role = next((codes[frames[i].f_code] for i in mine if frames[i].f_code in codes), None)
        last = frames[mine[-1]]
        where = f"{last.f_code.co_filename}:{lines[mine[-1]]} in {last.f_code.co_name}"
        doing = role or f"its code ({last.f_code.co_name})"
        return f"{doing} raised {describe(e)} ({where})"
    return None


def _is_in(path: str, files: frozenset[str], dirs: tuple[str, ...]) -> bool:
    return path in files or any(path.startswith(d + os.sep) for d in dirs)


def _named(exc: BaseException) -> bool:
    return any(isinstance(e, ControllerError) for e in _chain(exc))


def explain(exc: BaseException, kinds: Any = None) -> ControllerError | None:
    """A `ControllerError` for `exc` when it was raised in the code of one of `kinds` (default:
    every registered kind), None when not or when it already names its controller (it is, or
    was raised from, a `ControllerError`)."""
    if _named(exc):
        return None
    for kind in list(_ROUTES) if kinds is None else kinds:
        cause = culprit(exc, kind)
        if cause is not None:
            return ControllerError(kind.name, route_of(kind), cause)
    return None


@contextlib.contextmanager
def blame(kind: ControllerKind) -> Iterator[None]:
    """Re-raise an exception raised inside `kind`'s own code as a `ControllerError` naming it
    (from the original, whose traceback stays attached); any other exception passes as it is."""
    try:
        yield
    except Exception as e:
        err = explain(e, (kind,))
        if err is None:
            raise
        raise err from e
