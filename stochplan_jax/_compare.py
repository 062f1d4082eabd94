"""The three policies side by side: stagewise, precommitted and re-planning."""

import numpy as np

from ._moments import moments
from ._policies import Replanning
from ._problem import Problem
from ._sweep import solve

# the rows of the comparison: a formulation's optimal policy, or the re-planning policy
ROWS = ("stagewise", "precommitted", "replanning")


def compare_policies(
    problem: Problem, *, replanning: Replanning = Replanning()
) -> list[dict]:
    """Solve `problem` both ways and evaluate the three policies by exact moments.

    - `stagewise`: the optimal policy of the paper's dynamic programme (each constraint
      holds given the state at the previous constrained waypoint);
    - `precommitted`: the optimum of the printed problem (each constraint holds for the
      mean from $(t_0, x_0)$; multipliers fixed at $t_0$);
    - `replanning`: the stagewise multiplier re-solved from the current state at every
      instant (not optimal under noise), evaluated with
      [`stochplan_jax.moments`][]`(..., policy=replanning)`.

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `replanning`: the [`stochplan_jax.Replanning`][] policy to evaluate, with its
      cutoff $\\delta$ (default `Replanning()`'s, $10^{-2}$).

    **Returns:**

    One dict per policy: `"policy"`, `"value"` (the optimum it attains; None for the
    re-planning policy, which solves no optimisation problem), `"expected_cost"`
    (exact moments), `"energy"` ($E\\int |u|^2 dt$), `"waypoint_variance"` (per
    constrained stage, the diagonal of $\\mathrm{Cov}\\{C X(t_k)\\}$) and
    `"max_residual"` ($\\max_k |C E\\{X(t_k)\\} - \\alpha_k|$).
    """
    if not isinstance(replanning, Replanning):
        raise ValueError(
            f"`replanning` must be a `stochplan_jax.Replanning(cutoff)`; got {replanning!r}."
        )
    stagewise = solve(problem)
    precommitted = solve(problem, formulation="precommitted")
    rows = []
    evaluated = (
        (stagewise, moments(stagewise)),
        (precommitted, moments(precommitted)),
        (None, moments(stagewise, policy=replanning)),
    )
    for name, (plan, mom) in zip(ROWS, evaluated, strict=True):
        residuals = [np.abs(np.asarray(r)).max() for r in mom.residuals if r is not None]
        rows.append(
            {
                "policy": name,
                "value": None if plan is None else float(plan.value),
                "expected_cost": float(mom.expected_cost),
                "energy": float(np.sum(np.asarray(mom.energy))),
                "waypoint_variance": [
                    None if v is None else np.diag(np.asarray(v)).tolist()
                    for v in mom.output_variance
                ],
                "max_residual": float(max(residuals)) if residuals else 0.0,
            }
        )
    return rows
