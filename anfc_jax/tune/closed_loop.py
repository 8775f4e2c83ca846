"""The closed loop (`anfc_jax.loop.rollout`) with the loss terms and gradient controls tuning needs.

`closed_loop_metrics` runs the simulator's own loop (`loop.rollout` with a `loop.LoopSpec` whose
`loop.Checkpoint` is built from the remat names `loop.REMATS`) and chooses what reverse mode stores:
- ``remat="none"``: every step's residuals, O(T) memory;
- ``remat="step"``: `jax.checkpoint` on the step, so only the per-step carry is stored;
- ``remat="segment"``: `jax.checkpoint` on each segment of S steps, so only the carry at
  segment boundaries is stored and one segment is recomputed at a time: O(T / S + S) memory
  (the remainder of T / S runs as one short last segment);
- ``remat="nested"``: both: segments checkpointed, and within a segment each step, so a
  segment's backward pass stores S carries instead of S steps' residuals (one more forward
  pass, far less memory traffic);
- ``truncate=True``: the plant and controller state are cut from the gradient at segment
  boundaries (truncated backpropagation through time); the metric sums still carry it.

It also accumulates the loss terms (`loop.LOSS_TERMS`), the only outputs that carry a gradient: the
mean squared position (m^2) and force (N^2) errors, summed as squares (the metrics' sqrt has an
infinite derivative at zero error), the mean squared joint torque (N^2 m^2) and the mean squared
contact gap (k_e max(0, x3))^2 (N^2), a smooth stand-in for contact loss (the normal force is
exactly 0 off the surface, so it has no gradient there; the gap does). The metrics equal
`loop.rollout`'s whatever the remat (tested): the same model, the same code.
"""

from __future__ import annotations

from typing import Any

import jax

from anfc_jax.loop import Checkpoint, LoopSpec, rollout
from anfc_jax.scenario import Scenario

Array = jax.Array

__all__ = ["closed_loop_metrics"]


def closed_loop_metrics(
    sc: Scenario,
    gains: Any,
    key: Array,
    dt: float,
    transient: float,
    *,
    controller: str,
    n_steps: int,
    integrator: str,
    noisy: bool,
    remat: str = "segment",
    segment_steps: int = 100,
    truncate: bool = False,
) -> dict[str, Array]:
    """Metrics of one closed-loop run (unbatched; vmap it), differentiable w.r.t. the gains.

    Returns `loop.rollout`'s metrics dict plus ``mean_square_position_error`` (m^2),
    ``mean_square_force_error`` (N^2), ``mean_square_torque`` (N^2 m^2) and
    ``mean_square_contact_gap`` (N^2), each a mean over the steps with t >= transient before any
    divergence (finite even when the run diverged: check ``diverged``).
    """
    spec = LoopSpec(controller, n_steps, integrator=integrator, noisy=noisy, loss_terms=True,
                    checkpoint=Checkpoint(remat, segment_steps, truncate))  # fmt: skip
    metrics, _ = rollout(sc, gains, key, dt, transient, spec)
    return metrics
