"""XLA:CPU multi-output fusion for the closed loop: on by default, set through `XLA_FLAGS`.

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
  environment variable `ANFC_XLA_FUSION=0` is set, or `XLA_FLAGS` already sets
  `xla_backend_extra_options` (the user's own choice wins), or JAX's backends are already
  initialised (the flags were read; changing the variable then would only mislead). It affects
  every CPU program of the process, ours and the user's; GPU and TPU backends ignore it.
- The `anfc` command does the same before it imports JAX; `anfc --no-fusion` turns it off.
- `fusion_enabled()` says whether the option is in force in this process; the export cache
  (`anfc_jax.export_cache`) keys its programs on it.
"""

from __future__ import annotations

import os

FUSION_OPTION = "xla_cpu_use_multi_output_fusion"
FUSION_FLAG = f"--xla_backend_extra_options={FUSION_OPTION}"
ENV_SWITCH = "ANFC_XLA_FUSION"


def _backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without the probe: assume the worst
        return True


def configure(enable: bool | None = None) -> bool:
    """Put `FUSION_FLAG` into `XLA_FLAGS` (enable True) or take it out (False) while that can
    still take effect; `enable` None reads `ANFC_XLA_FUSION` ("0" is off). A user's own
    `xla_backend_extra_options` is left alone. Returns whether the option will be in force."""
    if enable is None:
        enable = os.environ.get(ENV_SWITCH, "1").strip() != "0"
    if _backends_initialised():
        return fusion_enabled()
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if f != FUSION_FLAG]
    if enable and not any("xla_backend_extra_options" in f for f in flags):
        flags.append(FUSION_FLAG)
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return fusion_enabled()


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
