"""Gain tuning by gradient descent through the closed loop, robust over plant variations.

`ParamSpace` (params.py) maps a flat vector to the gains; `batch_value_and_grad` (loss.py)
is the batch loss and its gradient (reverse mode with checkpointed segments, or forward mode);
`tune` (loop.py) is the optax loop with its curriculum, validation and checkpoints;
`evaluate_run` (evaluate.py) the held-out evaluation with the exact model; `run_tuning`
(run.py) all of it from a config (`load_config`, config.py), as `anfc tune` does. With
``loss.objective = "worst_case"`` the loop is min-max (minmax.py): a worst-case search at the
current gains feeds a pool of adversarial plants that each step trains on with the batch.
"""

from anfc_jax._lazy import lazy_getattr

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

# Each name loads its module on first use, so that `anfc` (which imports every subcommand's
# module to build its parser, this package's `cli` among them) does not load the tuner, the
# worst-case search and their dependencies (scipy) at start-up.
_LAZY = {
    "GradSpec": "loss",
    "LossSpec": "loss",
    "ParamSpace": "params",
    "ParamSpec": "params",
    "SimSpec": "loss",
    "TuneConfig": "config",
    "batch_metrics": "evaluate",
    "batch_value_and_grad": "loss",
    "build_config": "config",
    "closed_loop_metrics": "closed_loop",
    "evaluate_run": "evaluate",
    "load_config": "config",
    "run_tuning": "run",
    "tracking_cost": "loss",
    "tune": "loop",
}

__getattr__ = lazy_getattr(__name__, _LAZY)
