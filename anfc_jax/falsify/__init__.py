"""Worst-case plant search: which plant in a box violates the spec worst, and how far the box
can grow around the nominal plant before the first violation.

A config (`anfc_jax.falsify.config`, ``sweeps/falsify_*.toml``) names a controller and its
gains, a horizon, the spec (``[success]``, as in sweeps) and the box (a sweep's ``[space]``,
each entry's low/high). `find_worst` runs seeded trials of several search methods
(plug-ins of `anfc_jax.falsify.registry`; the package's are the modules of
`anfc_jax.falsify.methods`: uniform random, Sobol', CMA-ES, projected gradient descent with
optax, a screen + CMA-ES hybrid, and those for rare failures, the default ``portfolio`` among
them) on equal budgets of simulation-equivalents,
minimising the spec margin rho (`anfc_jax.falsify.objective`: > 0 meets the spec, < 0 violates
it), and writes every evaluated plant, a summary, the witnesses and a report
(`anfc_jax.falsify.store`). `robustness_margin` bisects on the box scale
(`anfc_jax.falsify.margin`); its result is a bound found by search, not a proof.
`failure_probability` estimates the probability that a plant of the box fails
(`anfc_jax.falsify.probability`, subset simulation).

Gradients: every box field is searched by gradient except `BLACK_BOX_FIELDS` (the change time:
the step change makes the loss jump, so its gradient is zero almost everywhere); of the spec
metrics, the RMS position and force errors and the peak torque carry a gradient
(`GRADIENT_METRICS`), the max errors and the contact-loss fraction do not. A diverged plant
has a zero gradient (it is already the worst violation).

Python::

    from anfc_jax.falsify import find_worst, robustness_margin
    summary = find_worst("sweeps/falsify_smoke.toml", "runs/falsify_smoke")
    margin = robustness_margin("sweeps/falsify_ctm_50pct.toml", "runs/margin_ctm")

CLI: ``anfc falsify CONFIG --out DIR [--resume] [--quiet] [--set KEY=VALUE ...] [--margin]``.
"""

from anfc_jax._lazy import lazy_getattr
from anfc_jax.falsify.box import BLACK_BOX_FIELDS, Box, box_from_space
from anfc_jax.falsify.evaluate import Evaluator
from anfc_jax.falsify.objective import GRADIENT_METRICS, OBJECTIVES, Spec, spec_margin
from anfc_jax.falsify.registry import Method, register, setting

__all__ = [
    "BLACK_BOX_FIELDS",
    "CMAES",
    "GRADIENT_METRICS",
    "METHODS",
    "NOT_A_PROOF",
    "OBJECTIVES",
    "Box",
    "Evaluator",
    "FalsifyConfig",
    "Spec",
    "Method",
    "box_from_space",
    "failure_probability",
    "find_worst",
    "load_config",
    "make_evaluator",
    "register",
    "setting",
    "spec_margin",
    "resimulate",
    "robustness_margin",
    "summarise",
]

# The search methods (and every module built on them: the config reads their settings) load on
# first use, so that `anfc` (which imports every subcommand's module to build its parser, this
# package's `cli` among them) does not load scipy or optax at start-up.
_LAZY = {
    "CMAES": "methods",
    "METHODS": "methods",
    "FalsifyConfig": "config",
    "load_config": "config",
    "resimulate": "report",
    "failure_probability": "probability",
    "NOT_A_PROOF": "margin",
    "robustness_margin": "margin",
    "find_worst": "run",
    "make_evaluator": "run",
    "summarise": "run",
}

__getattr__ = lazy_getattr(__name__, _LAZY)
