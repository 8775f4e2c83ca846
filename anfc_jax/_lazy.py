"""Names of a package that load their module on first use (a PEP 562 module ``__getattr__``).

`anfc` imports every subcommand's package to build its parser; the packages whose runners
pull in heavy dependencies (scipy, optax, pyarrow) name those runners here instead of
importing them, so that start-up loads none of them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_getattr(package: str, modules: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for `package`: name -> the attribute of that name of the
    submodule ``package.modules[name]``, imported when the name is first asked for."""

    def __getattr__(name: str) -> Any:  # noqa: N807 (the module hook's name)
        if name in modules:
            return getattr(importlib.import_module(f"{package}.{modules[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
