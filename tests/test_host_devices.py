"""`import anfc_jax` asks for one host device per core (`anfc_jax.xla_flags`), leaves a user's
own device count and JAX code alone, and `ANFC_HOST_DEVICES` turns it off. Fresh processes:
XLA reads its flags once per process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from anfc_jax import xla_flags

PROBE = """
import json, os
import anfc_jax, jax, jax.numpy as jnp
x = jnp.arange(4.0)
y = jax.jit(lambda a: a @ a)(x)  # a user's own code: on the first device, the same result
print(json.dumps({"devices": len(jax.devices("cpu")), "flags": os.environ.get("XLA_FLAGS", ""),
                  "placed": [d.id for d in x.devices()], "y": float(y)}))
"""


def _probe(**env: str) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ANFC_HOST_DEVICES")}
    base.update(JAX_PLATFORMS="cpu", **env)
    r = subprocess.run([sys.executable, "-c", PROBE], env=base, capture_output=True, text=True,
                       timeout=120, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(xla_flags.cores() < 2, reason="one core: one device either way")
def test_a_plain_process_gets_one_host_device_per_core():
    r = _probe()
    assert r["devices"] == xla_flags.cores()
    assert xla_flags.host_device_flags(xla_flags.cores()) in r["flags"]
    assert r["placed"] == [0] and r["y"] == 14.0


@pytest.mark.parametrize("value", ["0", "1"])
def test_the_switch_leaves_one_device(value):
    r = _probe(ANFC_HOST_DEVICES=value)
    assert r["devices"] == 1 and xla_flags.HOST_DEVICE_OPTION not in r["flags"]


def test_a_users_device_count_wins():
    r = _probe(XLA_FLAGS="--xla_force_host_platform_device_count=3", ANFC_HOST_DEVICES="2")
    assert r["devices"] == 3 and r["flags"].count(xla_flags.HOST_DEVICE_OPTION) == 1


def test_release_takes_out_only_what_configure_added(monkeypatch):
    """White-box: `xla_flags._backends_initialised` is stubbed False, the state of a process
    whose JAX backend has not started (this test process's has), the only one in which the
    flag may change."""
    monkeypatch.setattr(xla_flags, "_backends_initialised", lambda: False)
    monkeypatch.setattr(xla_flags, "_HOST_ADDED", None)  # restored after the test
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert xla_flags.configure_host_devices(4)
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x " + xla_flags.host_device_flags(4)
    assert not xla_flags.configure_host_devices(2)  # a count is set
    assert xla_flags.release_host_devices()
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
    assert not xla_flags.release_host_devices()
