"""The example plug-in examples/pd_force, end to end through every tool, never installed.

Two routes load it, as a user's would: the import string "anfc_pd_force:CONTROLLER" (its
source folder on sys.path / PYTHONPATH) and the entry point "pd_force_example", declared by a
hand-written ``anfc_pd_force-0.1.0.dist-info/entry_points.txt`` in a temporary folder on the
path, which `importlib.metadata` reads exactly as it reads an installed package's. The
built-in-only switch refuses both, in a fresh process (a kind once loaded is registered).
Each tool runs it: simulate and tune by the entry point, sweep (one and two processes) and
falsify by the import string, compare and paper by both.

Sizes are tiny (0.2 s horizons, 4 plants, budgets of 4): compilation dominates.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import anfc_jax as anfc
from anfc_jax import cli
from anfc_jax.compare.run import file_label
from anfc_jax.controllers import registry
from anfc_jax.sweep.store import read_table

ROOT = Path(__file__).resolve().parents[1]
PLUGIN_SRC = ROOT / "examples" / "pd_force" / "src"
IMPORT_STRING = "anfc_pd_force:CONTROLLER"
ENTRY_POINT = "pd_force_example"
DUR = 0.2
TIMEOUT = 400  # s, per subprocess (compilation on a loaded machine)

SWEEP = f"""
n = 4
seed = 3
chunk_size = 2
tile = 2
duration = {DUR}
dt = 1e-3
transient = 0.05
controllers = ["{IMPORT_STRING}"]
report = false

[space]
"surface.stiffness" = {{ dist = "uniform", low = 2000.0, high = 20000.0 }}
mass_factor = {{ dist = "uniform", low = 0.5, high = 3.0 }}
change_time = {{ dist = "uniform", low = 0.05, high = 0.15 }}
"""

TUNE = f"""
controller = "{ENTRY_POINT}"
start = "default"
dt = 0.001

[params]
kp = {{ transform = "log", lo = 100.0, hi = 1.0e5 }}
ki = {{ transform = "log", lo = 0.1, hi = 1000.0 }}

[space]
mass_factor = {{ dist = "uniform", low = 0.5, high = 2.0 }}
change_time = {{ dist = "uniform", low = 0.05, high = 0.15 }}

[batch]
train = 2
validation = 2
heldout = 2
scale_change_time = false

[grad]
mode = "reverse"

[optimizer]
learning_rate = 0.05

[loop]
checkpoint_every = 2
validate_every = 2

[[stages]]
duration = {DUR}
steps = 2
transient = 0.05

[evaluate]
durations = [{DUR}]
transient = 0.05
"""

FALSIFY = f"""
controller = "{IMPORT_STRING}"
gains = "soft"
duration = {DUR}
dt = 1e-3
transient = 0.05
tile = 4

[success]
rms_force_error = 1.0
rms_position_error = 0.01

[space]
mass_factor = {{ dist = "uniform", low = 0.5, high = 3.0 }}
change_time = {{ dist = "uniform", low = 0.05, high = 0.15 }}

[falsify]
methods = ["random"]
budget = 4
trials = 1
batch_trials = 1
"""

# In a fresh process with the switch on: neither route may run the plug-in's code, and the
# CLI says so in one line.
REFUSE = f"""
import sys
from anfc_jax import cli
from anfc_jax.compare.run import file_label
from anfc_jax.controllers import resolve
for spec in ({IMPORT_STRING!r}, {ENTRY_POINT!r}):
    try:
        resolve(spec)
    except ValueError as e:
        print("refused:", e)
    else:
        sys.exit("resolved " + spec)
assert "anfc_pd_force" not in sys.modules
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """The plug-in importable and its entry point declared (sys.path here, PYTHONPATH in
    subprocesses); yields (work dir, PYTHONPATH, the kind)."""
    root = tmp_path_factory.mktemp("plugin")
    dist = root / "site" / "anfc_pd_force-0.1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: anfc-pd-force\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{registry.ENTRY_POINT_GROUP}]\n{ENTRY_POINT} = {IMPORT_STRING}\n"
    )
    for name, text in (("sweep.toml", SWEEP), ("tune.toml", TUNE), ("falsify.toml", FALSIFY)):
        (root / name).write_text(text)
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(root / "site"))
    mp.syspath_prepend(str(PLUGIN_SRC))
    mp.delenv(registry.BUILTIN_ONLY_ENV, raising=False)
    pythonpath = os.pathsep.join([str(PLUGIN_SRC), str(root / "site")])
    from anfc_pd_force import CONTROLLER

    yield root, pythonpath, CONTROLLER
    mp.undo()


def _env(pythonpath: str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.pop(registry.BUILTIN_ONLY_ENV, None)
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=pythonpath, **extra)
    return env


def _cli(root: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "anfc_jax.cli", "--cache-dir", str(root / "cache"), *args]


def test_both_routes_resolve_to_the_one_object(plugin):
    _, _, kind = plugin
    assert ENTRY_POINT in registry.plugin_names()
    assert anfc.resolve(IMPORT_STRING) is kind
    assert anfc.resolve(ENTRY_POINT) is kind
    assert not kind.elementwise and kind.fingerprint() is not None  # cacheable across processes


def test_simulate_runs_the_plain_step_and_matches_pid_force(plugin):
    """Its default gains and law are pid_force's (rate limit off): its vmapped matrix-form step
    must give pid_force's elementwise torques to float32 rounding."""
    _, _, kind = plugin
    sc = anfc.paper_scenario("nominal")
    r = anfc.simulate(sc, ENTRY_POINT, duration=DUR)
    assert r.tau.shape == (200, 3) and r.extras["force_integral"].shape == (200,)
    ref = anfc.simulate(sc, "pid_force", duration=DUR)
    np.testing.assert_allclose(r.tau, ref.tau, rtol=1e-4, atol=1e-4)
    soft = anfc.simulate(sc, kind, kind.preset("soft"), duration=DUR)
    assert float(jnp.max(jnp.abs(soft.tau - r.tau))) > 1e-3


@pytest.fixture(scope="module")
def swept(plugin):
    root, _, _ = plugin
    out = root / "sweep"
    args = ["--cache-dir", str(root / "cache"), "sweep", str(root / "sweep.toml")]
    assert cli.main([*args, "--out", str(out), "--quiet"]) == 0
    return read_table(out / "results.parquet")


def test_anfc_sweep(swept):
    assert len(swept["rms_position_error"]) == 4
    assert set(swept["controller"]) == {IMPORT_STRING}
    assert np.all(np.isfinite(swept["rms_position_error"]))


def test_two_process_sweep_gives_the_single_process_rows(plugin, swept):
    root, pythonpath, _ = plugin
    out = root / "dist"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        addr = f"127.0.0.1:{s.getsockname()[1]}"
    args = ["sweep", str(root / "sweep.toml"), "--out", str(out), "--quiet",
            "--coordinator", addr, "--num-processes", "2"]  # fmt: skip
    procs = [
        subprocess.Popen(
            _cli(root, *args, "--process-id", str(i)),
            env=_env(pythonpath),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in (1, 0)
    ]
    logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log
    assert json.loads((out / "summary.json").read_text())["processes"] == 2
    got = read_table(out / "results.parquet")
    assert sorted(got) == sorted(swept)
    for k in swept:
        if swept[k].dtype.kind == "f":
            assert np.array_equal(got[k], swept[k], equal_nan=True), k
        else:
            assert (got[k] == swept[k]).all(), k


def test_anfc_tune_through_the_entry_point(plugin):
    root, _, kind = plugin
    out = root / "tune"
    args = ["--no-cache", "tune", str(root / "tune.toml"), "--out", str(out), "--quiet"]
    assert cli.main(args) == 0
    tuned = json.loads((out / "tuned_gains.json").read_text())
    assert tuned["controller"] == ENTRY_POINT
    start = kind.default_gains()
    assert float(tuned["kp"]) != float(start.kp) and float(tuned["kd"]) == float(start.kd)


def test_anfc_falsify_through_the_import_string(plugin):
    root, _, _ = plugin
    out = root / "falsify"
    args = ["--no-cache", "falsify", str(root / "falsify.toml"), "--out", str(out), "--quiet"]
    assert cli.main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["controller"], summary["gains"]) == (IMPORT_STRING, "soft")
    random = summary["methods"]["random"]
    assert random["n_evaluations"] == 4 and np.isfinite(random["worst_value"])
    # the witness, simulated again on its own, gives the value the search found
    assert random["resim_objective"] == pytest.approx(random["worst_value"], rel=1e-4, abs=1e-5)


def test_anfc_compare_ranks_the_plugin_beside_a_built_in(plugin):
    root, _, _ = plugin
    out = root / "compare"
    args = [
        "--no-cache", "compare", "--out", str(out),
        "--controllers", f"{ENTRY_POINT},{IMPORT_STRING}:soft,pid_force",
        "--parts", "paper,mc", "--cases", "nominal,mass", "--duration", str(DUR),
        "--mc-config", str(root / "sweep.toml"), "--mc-plants", "4", "--quiet",
    ]  # fmt: skip
    assert cli.main(args) == 0
    doc = json.loads((out / "results.json").read_text())
    assert list(doc["controllers"]) == [ENTRY_POINT, f"{IMPORT_STRING}:soft", "pid_force"]
    ours, theirs = doc["paper_cases"][ENTRY_POINT], doc["paper_cases"]["pid_force"]
    for case in ("nominal", "mass"):  # the same law and gains as pid_force
        assert ours[case]["rms_position_error"] == pytest.approx(
            theirs[case]["rms_position_error"], rel=1e-3
        )
    assert doc["monte_carlo"]["controllers"][ENTRY_POINT]["success"]["n"] == 4
    table = (out / "table.md").read_text()
    assert f"| {ENTRY_POINT} | nominal model |" in table


def test_anfc_paper_by_both_routes(plugin, capsys):
    """The entry point (its default gains) and the import string with a preset, in one study;
    the labels as written name the rows and, made safe for a file, the figures."""
    root, _, _ = plugin
    out = root / "paper"
    labels = [ENTRY_POINT, f"{IMPORT_STRING}:soft"]
    args = ["--no-cache", "paper", "--out", str(out), "--controllers", ",".join(labels),
            "--cases", "nominal", "--duration", str(DUR), "--transient", "0.05"]  # fmt: skip
    assert cli.main(args) == 0
    rows = json.loads((out / "metrics.json").read_text())
    assert [(r["case"], r["controller"]) for r in rows] == [("nominal", c) for c in labels]
    assert all(np.isfinite(r["rms_position_error"]) for r in rows)
    assert rows[0]["rms_position_error"] != rows[1]["rms_position_error"]  # default vs soft
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert figs == sorted(["nominal_comparison.png", f"nominal_{ENTRY_POINT}.png",
                           f"nominal_{file_label(labels[1])}.png"])  # fmt: skip
    assert f"| nominal | {IMPORT_STRING}:soft |" in capsys.readouterr().out


def test_the_built_in_only_switch_refuses_both_routes(plugin, capsys):
    root, pythonpath, _ = plugin
    r = subprocess.run(
        [sys.executable, "-c", REFUSE, "sweep", str(root / "sweep.toml"), "--out",
         str(root / "refused"), "--quiet"],
        env=_env(pythonpath, **{registry.BUILTIN_ONLY_ENV: "1"}),
        capture_output=True, text=True, timeout=TIMEOUT,
    )  # fmt: skip
    refused = [line for line in r.stdout.splitlines() if line.startswith("refused:")]
    assert len(refused) == 2, r.stdout + r.stderr
    assert "import strings are refused" in refused[0]
    assert f"{ENTRY_POINT!r} is unknown" in refused[1]
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr.strip()
    assert "\n" not in err and "import strings are refused" in err
    assert not (root / "refused" / "results.parquet").exists()


def test_the_switch_as_an_argument(plugin):
    """`allow_plugins=False` refuses an import string even after the kind was loaded, and
    lists no entry points."""
    with pytest.raises(ValueError, match="import strings are refused"):
        anfc.resolve(IMPORT_STRING, allow_plugins=False)
    assert registry.plugin_names(allow_plugins=False) == ()


def test_the_package_declares_the_entry_point_the_test_fakes():
    text = (ROOT / "examples" / "pd_force" / "pyproject.toml").read_text()
    assert f'[project.entry-points."{registry.ENTRY_POINT_GROUP}"]' in text
    assert f'{ENTRY_POINT} = "{IMPORT_STRING}"' in text
