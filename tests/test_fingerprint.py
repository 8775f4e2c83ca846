"""The controller fingerprint (the export cache's key): array contents, the sources the code
reaches, module constants by value; uncacheable when something has no stable content."""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import fingerprint as fp
from anfc_jax.controllers import CTM, Controller, ControllerKind, CtmGains, registry

ROOT = Path(__file__).resolve().parents[1]


def _kind(step, name: str = "fp_test", init=CTM.controller.init) -> ControllerKind:  # noqa: ANN001
    return ControllerKind(name=name, gains_cls=CtmGains, presets={"default": CtmGains},
                          controller=Controller(init=init, step=step))  # fmt: skip


def _closure(table):  # noqa: ANN001, ANN202
    def step(state, meas, ref, gains, ctx):  # noqa: ANN001, ANN202
        return CTM.controller.step(state, meas, ref, gains, ctx._replace(dt=ctx.dt * table[-1]))

    return step


def _default(table):  # noqa: ANN001, ANN202
    def step(state, meas, ref, gains, ctx, table=table):  # noqa: ANN001, ANN202
        return CTM.controller.step(state, meas, ref, gains, ctx._replace(dt=ctx.dt * table[-1]))

    return step


def _scaled(state, meas, ref, gains, ctx, table):  # noqa: ANN001, ANN202
    return CTM.controller.step(state, meas, ref, gains, ctx._replace(dt=ctx.dt * table[-1]))


@dataclasses.dataclass(frozen=True)
class _Holder:
    table: object

    def step(self, state, meas, ref, gains, ctx):  # noqa: ANN001, ANN201
        return CTM.controller.step(
            state, meas, ref, gains, ctx._replace(dt=ctx.dt * self.table[-1])
        )


class _Pair(NamedTuple):
    table: object
    label: str


def _in_namedtuple(table):  # noqa: ANN001, ANN202
    pair = _Pair(table, "x")

    def step(state, meas, ref, gains, ctx):  # noqa: ANN001, ANN202
        return CTM.controller.step(
            state, meas, ref, gains, ctx._replace(dt=ctx.dt * pair.table[-1])
        )

    return step


@pytest.mark.parametrize("array", [np.asarray, jnp.asarray], ids=["numpy", "jax"])
@pytest.mark.parametrize(
    "make",
    [_closure, _default, lambda t: functools.partial(_scaled, table=t),
     lambda t: _Holder(t).step, _in_namedtuple, lambda t: jax.jit(_closure(t)),
     lambda t: jax.vmap(_closure(t))],
    ids=["closure", "default", "partial", "bound method", "namedtuple", "jitted", "vmapped"],
)  # fmt: skip
def test_arrays_differing_in_one_of_5000_elements_give_different_fingerprints(array, make):
    a = np.linspace(0.0, 1.0, 5000, dtype=np.float32)
    b = a.copy()
    b[2500] += 1e-3  # repr elides the middle: both print alike
    assert repr(a) == repr(b)
    ka, kb, ka2 = (_kind(make(array(t))) for t in (a, b, a.copy()))
    assert fp.fingerprint(ka) is not None and fp.fingerprint(kb) is not None
    assert fp.fingerprint(ka) != fp.fingerprint(kb)
    assert fp.fingerprint(ka2) == fp.fingerprint(ka)  # equal contents, equal fingerprints
    # dtype and shape are part of an array's content
    kc = _kind(make(array(a.astype(np.float16))))
    kd = _kind(make(array(a.reshape(50, 100))))
    assert len({fp.fingerprint(k) for k in (ka, kc, kd)}) == 3


_HELPER_MODULES = (
    "fp_helper_pkg.control",
    "fp_helper_pkg.helper",
    "fp_helper_pkg",
    "fp_helper_mod",
)


def _write_package(root: Path, helper: str, where: str) -> None:
    """fp_helper_pkg.control's step calls `helper.scale`, the helper either a module of its
    package (fp_helper_pkg.helper) or a top-level module of its own beside it (fp_helper_mod)."""
    pkg = root / "fp_helper_pkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    path = pkg / "helper.py" if where == "package" else root / "fp_helper_mod.py"
    path.write_text(textwrap.dedent(helper))
    imported = "from fp_helper_pkg import helper" if where == "package" else (
        "import fp_helper_mod as helper")  # fmt: skip
    (pkg / "control.py").write_text(
        textwrap.dedent(f"""
        from anfc_jax.controllers import CTM
        {imported}

        def step(state, meas, ref, gains, ctx):
            ctx = ctx._replace(dt=helper.scale(ctx.dt))
            return CTM.controller.step(state, meas, ref, gains, ctx)
    """)
    )


def _import_kind() -> ControllerKind:
    for name in _HELPER_MODULES:
        sys.modules.pop(name, None)
    importlib.invalidate_caches()
    control = importlib.import_module("fp_helper_pkg.control")
    return _kind(control.step, "fp_helper")


@pytest.mark.parametrize("where", ["package", "beside it"])
def test_a_changed_helper_module_or_constant_changes_the_fingerprint(tmp_path, monkeypatch,
                                                                     where):  # fmt: skip
    """The step's own module is unchanged throughout: only what it reaches changes."""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    base = """
        GAIN = 2.0

        def scale(x):
            return x * GAIN
    """
    _write_package(tmp_path, base, where)
    first = fp.fingerprint(_import_kind())
    assert first is not None and fp.fingerprint(_import_kind()) == first  # re-import alone

    _write_package(tmp_path, base.replace("x * GAIN", "x * GAIN * GAIN"), where)  # its code
    changed_code = fp.fingerprint(_import_kind())

    _write_package(tmp_path, base.replace("2.0", "3.0"), where)  # its constant, in source
    changed_constant = fp.fingerprint(_import_kind())

    _write_package(tmp_path, base, where)
    kind = _import_kind()
    assert fp.fingerprint(kind) == first
    sys.modules[kind.controller.step.__globals__["helper"].__name__].GAIN = 5.0  # at run time
    changed_at_run_time = fp.fingerprint(_kind(kind.controller.step, "fp_helper"))
    assert fp.fingerprint(kind) == first  # memoised: once per kind object
    assert len({first, changed_code, changed_constant, changed_at_run_time}) == 4
    for name in _HELPER_MODULES:
        sys.modules.pop(name, None)


def _module(tmp_path: Path, monkeypatch, name: str, source: str):  # noqa: ANN001, ANN202
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(name, None)
    importlib.invalidate_caches()
    return importlib.import_module(name)


@pytest.mark.parametrize(
    ("body", "names"),
    [("os.environ.get('FP_GAIN', '1')", "environ"), ("os.getenv('FP_GAIN', '1')", "getenv"),
     ("reads_env()", "environ")],
    ids=["os.environ", "os.getenv", "in code it reaches"],
)  # fmt: skip
def test_a_step_reading_the_environment_is_uncacheable(tmp_path, monkeypatch, body, names):
    mod = _module(
        tmp_path,
        monkeypatch,
        "fp_env_step",
        f"""
        import os

        from anfc_jax.controllers import CTM

        def reads_env():
            return os.environ["FP_GAIN"]

        def step(state, meas, ref, gains, ctx):
            ctx = ctx._replace(dt=ctx.dt * float({body}))
            return CTM.controller.step(state, meas, ref, gains, ctx)
    """,
    )
    kind = _kind(mod.step, "fp_env")
    assert fp.fingerprint(kind) is None and kind.fingerprint() is None
    reason = fp.uncacheable_reason(kind)
    assert reason.startswith("controller 'fp_env': controller -> step")
    assert f"reads the environment ({names})" in reason
    sys.modules.pop("fp_env_step", None)


def test_a_value_without_stable_content_makes_the_kind_uncacheable(tmp_path):
    class Plain:
        pass

    ns: dict = {}
    exec("def step(state, meas, ref, gains, ctx):\n    return None", ns)  # noqa: S102
    with open(tmp_path / "f.txt", "w") as handle:
        cases = {
            "a builtins.object object has no stable content": _closure(object()),
            f"a {__name__}.{Plain.__qualname__} object has no stable content": _closure(Plain()),
            "a _io.TextIOWrapper object has no stable content": _closure(handle),
            "has no source file (<string>)": ns["step"],
            "an object array has no stable content": _closure(np.array([object()])),
            "reads the environment (os.environ / os.getenv)": _closure(os.environ),
        }
        for expected, step in cases.items():
            kind = _kind(step, "fp_plain")
            assert fp.fingerprint(kind) is None, expected
            assert expected in fp.uncacheable_reason(kind)
    # the same closure over contents it can hash is cacheable
    assert fp.fingerprint(_kind(_closure((1.0, "a", None)))) is not None


def test_every_built_in_kind_is_cacheable_and_each_has_its_own_fingerprint():
    kinds = [registry.get(n) for n in registry.names()]
    prints = [k.fingerprint() for k in kinds]
    assert None not in prints, [fp.uncacheable_reason(k) for k in kinds]
    assert len(set(prints)) == len(kinds)
    assert all(fp.uncacheable_reason(k) is None for k in kinds)


_CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from anfc_jax.controllers import registry
import fp_twice
print(json.dumps([registry.get("anfc").fingerprint(), fp_twice.KIND.fingerprint()]))
"""


def test_the_same_kind_has_the_same_fingerprint_in_a_fresh_process(tmp_path, monkeypatch):
    mod = _module(
        tmp_path,
        monkeypatch,
        "fp_twice",
        """
        import functools

        import jax
        import jax.numpy as jnp
        import numpy as np

        from anfc_jax.controllers import CTM, Controller, ControllerKind, CtmGains

        TABLE = {"gain": np.arange(5000.0), "names": frozenset({"a", "b", "c"})}
        _batched = jax.vmap(lambda x: x * TABLE["gain"][-1])

        def _step(state, meas, ref, gains, ctx, scale):
            ctx = ctx._replace(dt=ctx.dt * scale * jnp.sum(_batched(ctx.dt)))
            return CTM.controller.step(state, meas, ref, gains, ctx)

        KIND = ControllerKind(name="fp_twice", gains_cls=CtmGains,
                              presets={"default": CtmGains},
                              controller=Controller(init=CTM.controller.init,
                                                    step=functools.partial(_step, scale=2.0)))
    """,
    )
    here = [registry.get("anfc").fingerprint(), mod.KIND.fingerprint()]
    assert None not in here
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONHASHSEED": "12345",
           "JAX_PLATFORMS": "cpu"}  # fmt: skip
    out = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path)], env=env, check=True,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert json.loads(out.stdout.strip().splitlines()[-1]) == here
    sys.modules.pop("fp_twice", None)


def test_a_library_function_as_a_field_counts_by_name_and_is_not_walked():
    plain = _kind(CTM.controller.step)
    # a library function in a field (never called here): counted by its name, never walked
    summed = dataclasses.replace(plain, controller=plain.controller._replace(prepare=jnp.sum))
    maxed = dataclasses.replace(plain, controller=plain.controller._replace(prepare=jnp.max))
    prints = [fp.fingerprint(k) for k in (plain, summed, maxed)]
    assert None not in prints and len(set(prints)) == 3
