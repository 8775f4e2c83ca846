"""Build the HTML API reference of `anfc_jax` from its docstrings (pdoc), strictly.

Usage (from the repository root, in the venv with the `docs` extra)::

    python docs/build_api.py                  # writes docs/_build/api/index.html
    python docs/build_api.py --out /tmp/api   # elsewhere

Exit status 1, with one line per problem, on any of:

1. a pdoc warning: a submodule that does not import, a name in an ``__all__`` that does not
   resolve, an annotation pdoc cannot evaluate. One pdoc limitation is tolerated: the
   constructor annotations of a ``NamedTuple`` under ``from __future__ import annotations``
   (pdoc evaluates them in the namespace `collections.namedtuple` generates, which has no
   imports); the rendered signature then shows the annotation as written.
2. a name in the ``__all__`` of a documented module that does not resolve, or has no entry
   (HTML anchor) on that module's page;
3. a docstring reference to an `anfc_jax` object that does not resolve: a dotted name in
   backticks (``anfc_jax.loop.rollout``, ``plant.RUNAWAY``, ``AnfcGains.working()``) whose first
   part is the package, one of its modules, or a name of the referring module that comes from
   `anfc_jax`;
4. in docs/ARCHITECTURE.md: a backticked ``anfc_jax.x.y`` that does not resolve, or a
   backticked repository path (``anfc_jax/sim.py``, ``sweeps/``) that does not exist;
5. a public module without a docstring, or a function or class in the ``__all__`` of a
   documented module (the package's, each subpackage's, each module's that has one) without a
   docstring of its own (a dataclass's or NamedTuple's generated ``Name(field, ...)`` does not
   count). Constants and type aliases in ``__all__`` are documented by their value and need an
   entry on the page only (kind 2).

Private modules (a name part starting with ``_``) are not documented. Members that a module
merely imports from outside `anfc_jax` (such as ``Array = jax.Array``) are hidden unless the
module lists them in ``__all__``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import pkgutil
import re
import sys
import tempfile
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "anfc_jax"
DEFAULT_OUT = ROOT / "docs" / "_build" / "api"

# Hides members imported from outside the package (not listed in __all__); the rest as default.
_MODULE_TEMPLATE = """{% extends "default/module.html.jinja2" %}
{% macro is_public(doc) %}
{%- if doc.taken_from and not doc.taken_from[0].startswith("anfc_jax")
      and (doc.qualname or doc.name) not in (module.obj.__all__ or []) -%}
{%- else -%}{{ default_is_public(doc) }}{%- endif -%}
{% endmacro %}
"""

_MISSING = object()
_TOLERATED = re.compile(r"Error parsing type annotation .* for (?P<obj>[\w.]+)\.__init__\.")
_CODE = re.compile(r"``?([^`\n]+?)``?")
_DOTTED = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+(\(\))?")
_PATH = re.compile(r"[\w./-]+(\.(py|toml|md|json)|/)")
# a backticked file name such as `report.md` is not an object reference
_FILE_SUFFIXES = {
    "csv",
    "html",
    "ipynb",
    "json",
    "jsonl",
    "md",
    "npy",
    "npz",
    "parquet",
    "pdf",
    "png",
    "py",
    "svg",
    "toml",
    "txt",
    "yaml",
    "yml",
}


def public_modules(package: str = PACKAGE) -> list[str]:
    """The package and all its submodules without a private (``_``) name part."""
    pkg = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, package + "."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def materialise_all(modules: list[str]) -> list[str]:
    """Bind every ``__all__`` name into its module's namespace; returns the unresolvable ones.

    pdoc looks ``__all__`` names up in the module's ``__dict__``, so a name that a module
    provides lazily (a module-level ``__getattr__``) would be reported as missing.
    """
    problems = []
    for name in modules:
        mod = importlib.import_module(name)
        for n in getattr(mod, "__all__", ()):
            if n in vars(mod):
                continue
            try:
                setattr(mod, n, getattr(mod, n))
            except Exception as err:  # AttributeError, or an ImportError of a lazy import
                problems.append(f"{name}.__all__: {n!r} does not resolve ({err!r})")
    return problems


def _lookup(path: str) -> Any:
    """The object at a dotted path starting with a module name, or _MISSING."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for p in parts[i:]:
            obj = getattr(obj, p, _MISSING)
            if obj is _MISSING:
                return _MISSING
        return obj
    return _MISSING


def _is_ours(obj: Any) -> bool:
    if isinstance(obj, ModuleType):
        return obj.__name__.split(".")[0] == PACKAGE
    mod = getattr(obj, "__module__", None) or ""
    return mod.split(".")[0] == PACKAGE


def resolve_reference(ref: str, modname: str) -> tuple[bool, bool]:
    """(is an anfc_jax reference, resolves) for the backticked `ref` written in `modname`."""
    ref = ref.removesuffix("()")
    head, *rest = ref.split(".")
    module = importlib.import_module(modname)
    roots: list[Any] = []
    if head == PACKAGE:
        roots.append(importlib.import_module(PACKAGE))
    roots.append(getattr(module, head, _MISSING))
    # a sibling or ancestor-level module name: `plant.RUNAWAY`, `controllers.anfc.step`
    parts = modname.split(".")
    for i in range(len(parts), 0, -1):
        roots.append(_lookup(".".join(parts[:i] + [head])))
    roots.append(getattr(importlib.import_module(PACKAGE), head, _MISSING))
    roots = [r for r in roots if r is not _MISSING]
    if not any(_is_ours(r) for r in roots):
        return False, True
    for root in roots:
        obj = root
        for p in rest:
            obj = getattr(obj, p, _MISSING)
            if obj is _MISSING:
                break
        if obj is not _MISSING:
            return True, True
    return True, False


def _docstrings(doc: Any) -> list[tuple[str, str, str]]:
    """(module name, qualified name, docstring) of a pdoc doc object and its members."""
    out = [(doc.modulename, doc.fullname, doc.docstring or "")]
    for member in getattr(doc, "own_members", []):
        if member.kind == "module":
            continue
        out.extend(_docstrings(member))
    return out


def check_references(modules: list[str]) -> list[str]:
    """Problems of kind 3 (see module docstring)."""
    import pdoc.doc

    problems = []
    seen = set()
    for name in modules:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pdoc's own warnings are collected in `build`
            mod_doc = pdoc.doc.Module(importlib.import_module(name))
        for modname, qualname, text in _docstrings(mod_doc):
            for span in _CODE.findall(text):
                ref = span.strip()
                if not _DOTTED.fullmatch(ref) or (modname, ref) in seen:
                    continue
                if ref.rsplit(".", 1)[-1] in _FILE_SUFFIXES:
                    continue
                seen.add((modname, ref))
                ours, ok = resolve_reference(ref, modname)
                if ours and not ok:
                    problems.append(f"{qualname}: docstring reference `{ref}` does not resolve")
    return problems


def check_all_names(modules: list[str], out: Path) -> list[str]:
    """Problems of kind 2: __all__ names that do not resolve or have no anchor on the page."""
    problems = []
    for name in modules:
        mod = importlib.import_module(name)
        names = getattr(mod, "__all__", None)
        if names is None:
            continue
        page = out.joinpath(*name.split(".")).with_suffix(".html")
        html = page.read_text() if page.exists() else ""
        if not html:
            problems.append(f"{name}: no page at {page}")
        for n in names:
            if getattr(mod, n, _MISSING) is _MISSING:
                problems.append(f"{name}.__all__: {n!r} does not resolve")
            elif html and f'id="{n}"' not in html:
                problems.append(f"{name}.__all__: {n!r} is not documented on {page.name}")
    return problems


def _own_docstring(obj: Any) -> str:
    """The docstring `obj` itself has: not one inherited, nor one `dataclasses` generates."""
    if inspect.isclass(obj):
        doc = obj.__dict__.get("__doc__") or ""
        if doc.startswith(obj.__name__ + "("):  # dataclass / NamedTuple signature, generated
            return ""
        return doc.strip()
    return (getattr(obj, "__doc__", None) or "").strip()


def check_docstrings(modules: list[str]) -> list[str]:
    """Problems of kind 5: a public module, or a function or class of an ``__all__``, with no
    docstring of its own."""
    problems = []
    for name in modules:
        mod = importlib.import_module(name)
        if not (mod.__doc__ or "").strip():
            problems.append(f"{name}: the module has no docstring")
        for n in getattr(mod, "__all__", ()):
            obj = getattr(mod, n, _MISSING)
            function = inspect.isfunction(obj) or hasattr(obj, "__wrapped__")  # jit-wrapped too
            if not (function or inspect.isclass(obj)):
                continue  # unresolvable names are kind 2; constants are documented by value
            if not _own_docstring(obj):
                problems.append(f"{name}.__all__: {n!r} has no docstring")
    return problems


def check_architecture(path: Path = ROOT / "docs" / "ARCHITECTURE.md") -> list[str]:
    """Problems of kind 4: stale object references or file paths in ARCHITECTURE.md."""
    if not path.exists():
        return [f"{path}: missing"]
    problems = []
    for span in sorted(set(_CODE.findall(path.read_text()))):
        ref = span.strip()
        if ref.startswith(PACKAGE + ".") and _DOTTED.fullmatch(ref):
            if _lookup(ref.removesuffix("()")) is _MISSING:
                problems.append(f"{path.name}: `{ref}` does not resolve")
        elif (
            "/" in ref
            and _PATH.fullmatch(ref)
            and not ref.startswith(("../", "/"))
            and not (ROOT / ref).exists()
        ):
            problems.append(f"{path.name}: path `{ref}` does not exist")
    return problems


def _tolerated(message: str) -> bool:
    m = _TOLERATED.match(message)
    if not m:
        return False
    cls = _lookup(m.group("obj"))
    return inspect.isclass(cls) and issubclass(cls, tuple) and hasattr(cls, "_fields")


def build(out: Path = DEFAULT_OUT, *, check_docs: bool = True) -> list[str]:
    """Write the HTML reference to `out`; returns the problems found (empty: all good)."""
    import pdoc
    import pdoc.render

    modules = public_modules()
    problems = materialise_all(modules)
    with tempfile.TemporaryDirectory() as tpl:
        Path(tpl, "module.html.jinja2").write_text(_MODULE_TEMPLATE)
        pdoc.render.configure(
            docformat="google",
            show_source=False,
            template_directory=Path(tpl),
            footer_text=f"{PACKAGE} API reference",
        )
        # pdoc hides (and warns about) a default value equal to an environment variable, in
        # case it is a secret: `xla_flags.FUSION_FLAG` is what the package puts in XLA_FLAGS
        flags = os.environ.pop("XLA_FLAGS", None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                pdoc.pdoc(*modules, output_directory=out)
            except Exception as err:  # an import error in a module, a template error
                return [f"pdoc failed: {type(err).__name__}: {err}"]
            finally:
                if flags is not None:
                    os.environ["XLA_FLAGS"] = flags
    for w in caught:
        msg = str(w.message)
        if not _tolerated(msg):
            problems.append(f"pdoc: {msg}")
    problems += check_all_names(modules, out)
    problems += check_docstrings(modules)
    problems += check_references(modules)
    if check_docs:
        problems += check_architecture()
    return problems


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    args = parser.parse_args(argv)
    problems = build(args.out)
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s); API reference written to {args.out}", file=sys.stderr)
        return 1
    print(f"API reference written to {args.out / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
