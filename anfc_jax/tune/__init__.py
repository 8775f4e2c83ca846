"""Gain tuning by gradient descent through the closed loop, robust over plant variations.

`ParamSpace` (params.py) maps a flat vector to the gains; `batch_value_and_grad` (loss.py)
is the batch loss and its gradient (reverse mode with checkpointed segments, or forward mode);
`tune` (loop.py) is the optax loop with its curriculum, validation and checkpoints;
`evaluate_run` (evaluate.py) the held-out evaluation with the exact model; `run_tuning`
(run.py) all of it from a config (`load_config`, config.py), as `anfc tune` does. With
``loss.objective = "worst_case"`` the loop is min-max (minmax.py): a worst-case search at the
current gains feeds a pool of adversarial plants that each step trains on with the batch.
"""

from anfc_jax.tune.closed_loop import closed_loop_metrics
from anfc_jax.tune.config import TuneConfig, build_config, load_config
from anfc_jax.tune.evaluate import batch_metrics, evaluate_run
from anfc_jax.tune.loop import tune
from anfc_jax.tune.loss import GradSpec, LossSpec, SimSpec, batch_value_and_grad, tracking_cost
from anfc_jax.tune.params import ParamSpace, ParamSpec
from anfc_jax.tune.run import run_tuning

__all__ = [
    "GradSpec",
    "LossSpec",
    "ParamSpace",
    "ParamSpec",
    "SimSpec",
    "TuneConfig",
    "batch_metrics",
    "batch_value_and_grad",
    "build_config",
    "closed_loop_metrics",
    "evaluate_run",
    "load_config",
    "run_tuning",
    "tracking_cost",
    "tune",
]
