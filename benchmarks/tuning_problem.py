"""The tuning problem the gradient benchmarks share: sweeps/tune_rivals_anfc.toml (ANFC, noisy
plants of the robustness box, CVaR 0.8, float32) at `batch` training plants over `horizon` s,
the metrics window from 0.2 x horizon, its start gains and their parameters (also put on every
local device, as the tuning loop's are). Imported by the scripts beside it (run as
``python benchmarks/<script>.py``, which puts this directory on the path)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

CONFIG = Path(__file__).resolve().parents[1] / "sweeps" / "tune_rivals_anfc.toml"


class TuningProblem(NamedTuple):
    cfg: Any  # the loaded tuning config
    plants: Any  # `tune.plants.plant_batch`: scenarios, keys, noisy
    sim: Any  # `tune.loss.SimSpec`
    base: Any  # the start gains, float32
    u: Any  # their parameters
    gains: Any  # `space.to_gains(u, base)`, what the forward pass runs
    u_r: Any  # u and base replicated over the local devices (`batching.replicate`)
    base_r: Any
    kw: dict  # space, loss, sim and grad (the config's) for `tune.loss`'s functions
    transient: float  # s


def tuning_problem(batch: int, horizon: float, config: Path = CONFIG) -> TuningProblem:
    """The problem at `batch` plants and `horizon` s (module docstring)."""
    import jax.numpy as jnp

    from anfc_jax._pytree import cast_floats
    from anfc_jax.batching import replicate
    from anfc_jax.tune.config import load_config
    from anfc_jax.tune.loss import SimSpec
    from anfc_jax.tune.plants import plant_batch

    cfg = load_config(str(config), [f"batch.train={batch}"])
    plants = plant_batch(cfg, "train", horizon)
    transient = 0.2 * horizon
    sim = SimSpec(cfg["controller"], cfg["dt"], int(round(horizon / cfg["dt"])), transient,
                  cfg["integrator"], plants.noisy)  # fmt: skip
    base = cast_floats(cfg.start_gains, jnp.float32)
    u = cfg.space.from_gains(cfg.start_gains, jnp.float32)
    u_r, base_r = replicate((u, base))
    kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=cfg.grad)
    return TuningProblem(cfg, plants, sim, base, u, cfg.space.to_gains(u, base), u_r, base_r, kw,
                         transient)  # fmt: skip
