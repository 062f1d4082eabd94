"""A nonlinear problem's plan as the engines simulate it (notes §10): the deviation
plan's tables, each with the model's own functions and the nominal on its grid
([`stochplan_jax.ModelTable`][]), and the plan the run's statistics are measured against."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .._augmented import coefficient_source
from .._jit import filter_jit
from .._nonlinear._iteration import NonlinearPlan
from .._policies import AbstractPolicy
from .._solution import RESULTS, Plan
from ._engine.base import AbstractEngine
from ._tables import ModelTable, StageTable


def simulated_plan(plan: NonlinearPlan) -> Plan:
    """The deviation plan in the model's coordinates: its problem's initial state,
    constraints and penalties are the nonlinear problem's.

    The run's waypoint statistics and residuals are then those of the model's state
    $X$ against the targets $\\alpha_k$ (not of the deviation against
    $\\alpha_k - C_k \\bar x(t_k)$), and the tabulated penalties $w |C X - \\beta|^2$ are
    the problem's. The plan's policy (its gains and multiplier maps) is unchanged.

    **Arguments:**

    - `plan`: a successful [`stochplan_jax.NonlinearPlan`][].

    **Returns:**

    The [`stochplan_jax.Plan`][].
    """
    model, deviation = plan.problem, plan.deviation.problem
    stages = tuple(
        eqx.tree_at(
            lambda s: (s.constraint, s.penalty),
            stage,
            (own.constraint, own.penalty),
            is_leaf=lambda x: x is None,
        )
        for stage, own in zip(deviation.stages, model.stages, strict=True)
    )
    problem = eqx.tree_at(lambda p: (p.x0, p.stages), deviation, (model.x0, stages))
    return eqx.tree_at(lambda p: p.problem, plan.deviation, problem)


def check_nonlinear_run(plan: NonlinearPlan, engine: AbstractEngine) -> None:
    """Refuse a nonlinear plan that did not converge, or an engine that cannot simulate
    a nonlinear model (`supports_nonlinear` False).

    **Arguments:**

    - `plan`: the [`stochplan_jax.NonlinearPlan`][].
    - `engine`: the run's engine.
    """
    if not engine.supports_nonlinear:
        raise ValueError(
            "`engine` must simulate a nonlinear model (`supports_nonlinear`, as "
            f"`stochplan_jax.EulerMaruyama()`) for a NonlinearPlan; got {engine.name}."
        )
    if plan.result != RESULTS.successful:
        raise ValueError(
            "`plan` did not converge, so its policy is not simulated: "
            f"{RESULTS[plan.result]} (see `plan.history`)."
        )


def model_tables(
    plan: NonlinearPlan, tables: tuple[StageTable, ...], policy: AbstractPolicy
) -> tuple[StageTable, ...]:
    """The tables of [`simulated_plan`][] with each stage's [`stochplan_jax.ModelTable`][].

    **Arguments:**

    - `plan`: the [`stochplan_jax.NonlinearPlan`][].
    - `tables`: the tables of its simulated plan, one per stage.
    - `policy`: the policy tabulated (its `loop` gives the control map at each stage's
      end, for the trapezoidal rule of the running cost).

    **Returns:**

    The tables, each with its `model`.
    """
    arrays = _nominal_on_grid(plan, tuple(t.ts for t in tables), policy)
    d = max(plan.problem.d, 1)
    out = []
    for stage, table, (xbar, ubar, Uu_end) in zip(plan.problem.stages, tables, arrays, strict=True):
        model = ModelTable(
            drift=stage.drift,
            diffusion=stage.diffusion,
            cost=stage.cost,
            args=plan.problem.args,
            xbar=xbar,
            ubar=ubar,
            Uu_end=Uu_end,
            d=d,
        )
        out.append(dataclasses.replace(table, model=model))
    return tuple(out)


@filter_jit
def _nominal_on_grid(plan: NonlinearPlan, grids: tuple, policy: AbstractPolicy) -> list:
    """Per stage, the nominal $(\\bar x, \\bar u)$ at its grid's step starts and its end,
    and the control map at its end (None for a policy without `bounded_gain`)."""
    problem, deviation = plan.problem, plan.deviation
    out = []
    for k, ts in enumerate(grids):
        sol = deviation.stages[k]
        grid = jnp.concatenate([ts, sol.t1[None]])
        xbar = jax.vmap(plan.nominal.state(problem, k))(grid)
        ubar = jax.vmap(plan.nominal.control(problem, k))(grid)
        Uu_end = None
        if policy.bounded_gain:
            source = coefficient_source(deviation.problem.stages[k])
            Uu_end = policy.loop(sol, source(sol.t1), sol.t1 - sol.t0).Uu
        out.append((xbar, ubar, Uu_end))
    return out
