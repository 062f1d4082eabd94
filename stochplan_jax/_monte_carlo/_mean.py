"""The true mean on the waypoints (notes §10): a nonlinear plan's targets shifted, by
Monte Carlo on the nonlinear SDE with common random numbers, until the mean of each
constrained output meets its target."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .._checks import checked_count, is_nonnegative_real
from .._nonlinear._iteration import NonlinearPlan, solve_nonlinear
from .._solution import RESULTS
from ._engine.base import AbstractEngine
from ._engine.euler import EulerMaruyama
from ._run import monte_carlo


class MeanCorrection(eqx.Module):
    """What [`stochplan_jax.correct_mean`][] did, round by round.

    **Fields:**

    - `plan`: the corrected [`stochplan_jax.NonlinearPlan`][] (its `shift` is the
      targets' shift).
    - `stages`: the constrained stages' indices, in the order of the columns below.
    - `miss`: per round, per constrained stage, the Monte Carlo mean of
      $C_k X(t_k) - \\alpha_k$ on the nonlinear SDE; round 0 is the uncorrected plan's.
    - `stderr`: their standard errors.
    - `converged`: whether every miss of the last round is within `tolerance` standard
      errors.
    """

    plan: NonlinearPlan
    stages: tuple[int, ...] = eqx.field(static=True)
    miss: tuple[tuple[Float[Array, " p"], ...], ...]
    stderr: tuple[tuple[Float[Array, " p"], ...], ...]
    converged: bool = eqx.field(static=True)

    def __str__(self) -> str:
        rows = ["round  stage  miss of the mean (standard errors)"]
        for i, (miss, se) in enumerate(zip(self.miss, self.stderr, strict=True)):
            for k, m, s in zip(self.stages, miss, se, strict=True):
                z = " ".join(f"{a:+.3e} ({a / b:+.1f})" for a, b in zip(m, s, strict=True))
                rows.append(f"{i:5d}  {k:5d}  {z}")
        return "\n".join(rows)


def correct_mean(
    plan: NonlinearPlan,
    key: PRNGKeyArray,
    *,
    n_paths: int,
    dt: float,
    tolerance: float = 0.5,
    max_rounds: int = 6,
    engine: AbstractEngine = EulerMaruyama(),
    chunk: int | None = None,
    options: dict | None = None,
) -> MeanCorrection:
    """Shift a nonlinear plan's targets until the nonlinear SDE's mean meets them.

    The noise-free nominal of [`stochplan_jax.solve_nonlinear`][] sits on the
    waypoints, but under the nonlinear SDE the mean $E\\{C_k X(t_k)\\}$ misses
    $\\alpha_k$ at second order in the noise (notes §10). Each round simulates the plan
    on the nonlinear SDE ([`stochplan_jax.monte_carlo`][], `n_paths` paths, step
    `dt`), measures each constrained output's miss $m_k$, and re-solves with the
    nominal aimed at $\\alpha_k + s_k$, $s_k \\leftarrow s_k - m_k$, warm-started from
    the previous nominal. Every round uses the same `key` (common random numbers), so
    that the misses of successive rounds differ by the plan's change, not by sampling
    noise; the rounds stop when every miss is within `tolerance` standard errors.

    What it guarantees: the Monte Carlo mean, under this `engine` and `dt`, on these
    paths. Check it on independent paths (another key): the miss there is within a
    few standard errors, the plan's own Euler bias in `dt` aside. The corrected plan
    is the plan that is optimal for the shifted targets, not the optimum over all plans
    whose mean meets the targets.

    **Arguments:**

    - `plan`: a converged [`stochplan_jax.NonlinearPlan`][].
    - `key`: the PRNG key of every round's paths.
    - `n_paths`, `dt`, `engine`, `chunk`: as for `monte_carlo`.
    - `tolerance`: the largest miss accepted, in standard errors (> 0).
    - `max_rounds`: the most re-solves.
    - `options`: keywords for each re-solve by `solve_nonlinear` (its
      `max_iterations`, `tolerance`, ODE options, ...); the formulation and the knots
      are the plan's.

    **Returns:**

    A [`stochplan_jax.MeanCorrection`][]: the corrected plan and each round's misses.
    """
    if not isinstance(plan, NonlinearPlan):
        raise ValueError(
            "`plan` must be a stochplan_jax.NonlinearPlan from `solve_nonlinear`; got "
            f"{type(plan).__name__}."
        )
    if not is_nonnegative_real(tolerance) or not tolerance > 0:
        raise ValueError(f"`tolerance` must be a finite real number > 0; got {tolerance!r}.")
    rounds = checked_count(max_rounds, "max_rounds")
    options = {} if options is None else dict(options)
    for name in ("nominal", "shift", "formulation", "knots_per_stage"):
        if name in options:
            raise ValueError(
                f"`options` must not set `{name}`: the correction sets it (the plan's own "
                f"formulation and knots, the previous nominal, the shift); got {name!r}."
            )
    stages = tuple(k for k, s in enumerate(plan.problem.stages) if s.constraint is not None)
    if not stages:
        raise ValueError("`plan` has no constrained waypoint whose mean could be corrected.")

    def measure(plan):
        mc = monte_carlo(plan, key, n_paths=n_paths, dt=dt, engine=engine, chunk=chunk)
        miss = tuple(jnp.asarray(mc.residuals[k]) for k in stages)
        se = tuple(jnp.asarray(mc.output_mean_stderr[k]) for k in stages)
        return miss, se

    miss, se = measure(plan)
    misses, errors = [miss], [se]
    shift = [None if s is None else jnp.asarray(s) for s in plan.shift]
    converged = _within(miss, se, tolerance)
    done = 0
    while not converged and done < rounds:
        done += 1
        for k, m in zip(stages, miss, strict=True):
            shift[k] = (jnp.zeros_like(m) if shift[k] is None else shift[k]) - m
        plan = solve_nonlinear(
            plan.problem,
            nominal=plan.nominal,
            shift=tuple(shift),
            formulation=plan.formulation,
            knots_per_stage=plan.nominal.s.shape[0],
            **options,
        )
        if plan.result != RESULTS.successful:  # with options' throw=False
            break
        miss, se = measure(plan)
        misses.append(miss)
        errors.append(se)
        converged = _within(miss, se, tolerance)
    return MeanCorrection(
        plan=plan,
        stages=stages,
        miss=tuple(misses),
        stderr=tuple(errors),
        converged=bool(converged),
    )


def _within(miss, se, tolerance: float) -> bool:
    return all(
        bool(np.all(np.abs(np.asarray(m)) <= tolerance * np.asarray(s)))
        for m, s in zip(miss, se, strict=True)
    )
