"""XLA:CPU code generation for the closed loop (multi-output fusion, 512-bit vectors) and one
host device per core: on by default, set through `XLA_FLAGS`.

XLA on CPU fuses an elementwise producer with all of its consumers into one kernel with several
outputs only behind a backend option (`xla_cpu_use_multi_output_fusion`, off by default in XLA
and marked experimental there). Without it, the closed loop's step (hundreds of scalar
operations per scenario, elementwise over the batch) is split into ~265 loop kernels that
stream their intermediates through memory; with it, and the batch sharded over one host device
per core, the same step runs about 3x faster (`benchmarks/RESULTS.md`).

The option is a map entry of XLA's debug options, which `jax.jit(..., compiler_options=...)`
cannot set (it accepts scalar fields only: "not a valid message value"), so it goes into
`XLA_FLAGS`, which XLA reads once, when JAX first initialises its backends. Hence:

- `import anfc_jax` appends `FUSION_FLAG` to `XLA_FLAGS` (`configure`) unless the
  environment variable `ANFC_XLA_FUSION` is off (``0``, ``false``, ``no``, ``off``, ...: the
  spellings of `anfc_jax.switches`; a value that is neither on nor off is an error), or
  `XLA_FLAGS` already sets `xla_backend_extra_options` (the user's own choice wins), or JAX's
  backends are already initialised (the flags were read; changing the variable then would
  only mislead). It affects every CPU program of the process, ours and the user's; GPU and
  TPU backends ignore it.
- The `anfc` command does the same before it imports JAX; `anfc --no-fusion` turns it off.
- `fusion_enabled()` says whether the option is in force in this process; the export cache
  (`anfc_jax.export_cache`) keys its programs on it.

A second option rides with it, `VECTOR_FLAG` (``--xla_cpu_prefer_vector_width=512``): LLVM, and
so XLA:CPU, vectorise for 256-bit registers by default even where the CPU has 512-bit ones (a
choice made for older Intel CPUs, which slowed their clock for 512-bit instructions). On the
AVX-512 Xeon of benchmarks/RESULTS.md the closed loop runs 1.2x faster with it (float32 and
float64); on a CPU without AVX-512 it changes nothing (the preference cannot exceed the registers
the CPU has). `configure` adds and takes out both together (`FUSION_FLAGS`), by the same switches
as the fusion option (a user's own backend options keep both out); a vector width the user's
`XLA_FLAGS` set stays as it is.

One host device per core, likewise: XLA:CPU runs a process as one device by default, and a
batch spread over one device per core (`anfc_jax.batching.shard_batch`, `map_members`) runs
faster than on one device using XLA's intra-op threads (1.3x for `simulate_batch` on 2 shared
cores, 2.4x for the tuning gradient: benchmarks/RESULTS.md). So the first
`configure` (at `import anfc_jax`) also appends `host_device_flags(n)`: n host devices, n the
cores this process may run on, each device running its kernels on one thread
(``--xla_cpu_multi_thread_eigen=false``; XLA's intra-op pool is shared by all host devices).
For a user's own JAX code in the same process this means: ``jax.devices("cpu")`` lists n
devices; unsharded arrays and jitted functions still live on the first one, as before, and get
the same results, but a single big CPU kernel (a large matmul) no longer splits over threads.
Not done when the environment variable `ANFC_HOST_DEVICES` is "0" (leave XLA alone) or "1" (one
device), when it is N >= 2 (N devices instead; anything but a whole number from 0 to 4096, or
empty, is an error), when `XLA_FLAGS` already sets a device count
(the user's wins), or when JAX's backends already started. GPU and TPU devices are unaffected;
the `anfc` command takes the flags out again and decides the count itself (``--host-devices``).

A malformed switch raises `anfc_jax.switches.SwitchError` (a ValueError, its message one line)
from `import anfc_jax` (`configure_at_import`); in the `anfc` command the import lets it pass
and the command, which checks every switch before it acts, ends with it as its one-line error.
"""

from __future__ import annotations

import os

from anfc_jax import switches

FUSION_OPTION = "xla_cpu_use_multi_output_fusion"
FUSION_FLAG = f"--xla_backend_extra_options={FUSION_OPTION}"
VECTOR_OPTION = "xla_cpu_prefer_vector_width"
VECTOR_FLAG = f"--{VECTOR_OPTION}=512"
FUSION_FLAGS = (FUSION_FLAG, VECTOR_FLAG)  # what `configure` adds and takes out together
ENV_SWITCH = "ANFC_XLA_FUSION"
HOST_DEVICE_OPTION = "xla_force_host_platform_device_count"
HOST_DEVICES_ENV = "ANFC_HOST_DEVICES"


def _backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without the probe: assume the worst
        return True


def host_device_flags(n: int) -> str:
    """The XLA_FLAGS that split the CPU into n host devices, each running its kernels on its own
    thread."""
    return f"--{HOST_DEVICE_OPTION}={n} --xla_cpu_multi_thread_eigen=false"


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_HOST_ADDED: str | None = None  # the host-device flags the first `configure` appended
_HOST_DONE = False


def default_host_devices() -> int:
    """How many host devices `configure` asks for: `ANFC_HOST_DEVICES` if set (0 and 1: none
    added), else `cores()`. A value that is not a whole number in its range
    (`anfc_jax.switches.INTEGERS`) is a `anfc_jax.switches.SwitchError`."""
    n = switches.integer(HOST_DEVICES_ENV, None, *switches.INTEGERS[HOST_DEVICES_ENV])
    return cores() if n is None else n


def configure_host_devices(n: int | None = None) -> bool:
    """Append `host_device_flags(n)` to `XLA_FLAGS` (n None: `default_host_devices()`) while
    that can still take effect: not if n < 2, `XLA_FLAGS` already sets a device count or JAX's
    backends started. Returns whether it did."""
    global _HOST_ADDED
    n = default_host_devices() if n is None else n
    flags = os.environ.get("XLA_FLAGS", "")
    if n < 2 or HOST_DEVICE_OPTION in flags or _backends_initialised():
        return False
    _HOST_ADDED = host_device_flags(n)
    os.environ["XLA_FLAGS"] = (flags + " " + _HOST_ADDED).strip()
    return True


def release_host_devices() -> bool:
    """Take the host-device flags `configure` added out of `XLA_FLAGS` again (for a caller that
    sets the count itself, as the `anfc` command does), while that can still take effect."""
    global _HOST_ADDED
    if _HOST_ADDED is None or _backends_initialised():
        return False
    os.environ["XLA_FLAGS"] = without_added_host_devices(os.environ.get("XLA_FLAGS", ""))
    _HOST_ADDED = None
    return True


def without_added_host_devices(flags: str) -> str:
    """`flags` (an `XLA_FLAGS` value) without the host-device flags this process's `configure`
    added: what a child process that chooses its own device count should start from."""
    if _HOST_ADDED is None:
        return flags
    return " ".join(flags.replace(_HOST_ADDED, " ").split())


def configure_at_import() -> None:
    """`configure()` for `import anfc_jax`: a malformed switch raises its SwitchError, except
    in the `anfc` command (`anfc_jax.switches.in_anfc_command`), which checks every switch
    itself (`anfc_jax.switches.check_all`) and reports a bad one as its one-line error."""
    try:
        configure()
    except switches.SwitchError as e:
        if not switches.in_anfc_command():
            raise e.with_traceback(None) from None


def configure(enable: bool | None = None) -> bool:
    """Put `FUSION_FLAG` and `VECTOR_FLAG` into `XLA_FLAGS` (enable True) or take them out
    (False) while that can still take effect; `enable` None reads `ANFC_XLA_FUSION` (on by
    default; `anfc_jax.switches.flag`). A user's own `xla_backend_extra_options` or vector
    width is left alone. The first call also asks for one host device per core
    (`configure_host_devices`). Returns whether the fusion option will be in force. A
    malformed switch is a `anfc_jax.switches.SwitchError`."""
    global _HOST_DONE
    if not _HOST_DONE:
        _HOST_DONE = True
        configure_host_devices()
    if enable is None:
        enable = switches.flag(ENV_SWITCH, True)
    if _backends_initialised():
        return fusion_enabled()
    flags = without_fusion_flags(os.environ.get("XLA_FLAGS", "")).split()
    if enable and not any("xla_backend_extra_options" in f for f in flags):
        flags.append(FUSION_FLAG)
        if not any(VECTOR_OPTION in f for f in flags):
            flags.append(VECTOR_FLAG)
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return fusion_enabled()


def without_fusion_flags(flags: str) -> str:
    """`flags` (an `XLA_FLAGS` value) without `FUSION_FLAGS`: XLA's own code generation."""
    return " ".join(f for f in flags.split() if f not in FUSION_FLAGS)


_SEEN: bool | None = None


def fusion_enabled() -> bool:
    """Whether XLA:CPU multi-output fusion is in force for this process's programs: what
    `XLA_FLAGS` said when first asked after JAX's backends started (XLA reads it once)."""
    global _SEEN
    if _SEEN is not None:
        return _SEEN
    on = FUSION_OPTION in os.environ.get("XLA_FLAGS", "")
    if _backends_initialised():
        _SEEN = on
    return on
