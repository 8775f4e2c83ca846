"""The plant batches of a tuning run: training, validation and held-out variations.

Each set is drawn from the config's ``[space]`` with its own seed (`ParameterSpace.sample`,
scenario i from ``fold_in(seed, i)``), so the three never share a plant and a resumed run sees
the same ones. The change times of the space are meant for the longest evaluation horizon; with
``batch.scale_change_time`` a shorter horizon (a curriculum stage) scales them in proportion, so
that a 0.3 s stage still sees the plant change.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.scenario import PAPER_CASES, Scenario, paper_scenario, stack_scenarios

SETS = ("train", "validation", "heldout")


@dataclasses.dataclass(frozen=True)
class PlantBatch:
    """A stacked Scenario, its (B, 2) noise keys and whether any member is noisy (static)."""

    scenarios: Scenario
    keys: jax.Array
    noisy: bool
    labels: tuple[str, ...]


def _finish(sc: Scenario, keys: Any, dtype: Any, labels: tuple[str, ...]) -> PlantBatch:
    noisy = bool(np.any(np.asarray(sc.noise) > 0))
    return PlantBatch(cast_floats(sc, dtype), jnp.asarray(keys, jnp.uint32), noisy, labels)


def plant_batch(cfg: Any, which: str, duration: float) -> PlantBatch:
    """Set `which` (train, validation, heldout) for a horizon of `duration` (s)."""
    if which not in SETS:
        raise ValueError(f"plant set {which!r} is unknown: allowed {', '.join(SETS)}")
    b = cfg["batch"]
    seed, n = b[f"{which}_seed"], b[which]
    idx = np.arange(n)
    sc, _ = cfg.plants.sample(seed, idx)
    if b["scale_change_time"]:
        ref = max(cfg["evaluate"]["durations"])
        sc = dataclasses.replace(sc, change_time=np.asarray(sc.change_time) * (duration / ref))
    dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32
    return _finish(sc, cfg.plants.keys(seed, idx), dtype, tuple(f"{which}[{i}]" for i in idx))


def paper_batch(dtype: Any, seed: int = 0) -> PlantBatch:
    """The six paper cases, with the one noise key `anfc paper --seed` uses for all of them."""
    sc = stack_scenarios([paper_scenario(c) for c in PAPER_CASES])
    keys = jnp.broadcast_to(jax.random.PRNGKey(seed), (len(PAPER_CASES), 2))
    return _finish(sc, keys, dtype, PAPER_CASES)
