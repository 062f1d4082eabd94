"""The simulation grid and the policy tabulated on it, formed once for all paths."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._augmented import coefficient_source
from .._checks import concrete_numpy
from .._closed_loop import closed_loop, replanning_loop
from .._custom_types import Scalar, is_function
from .._solution import Plan


class StageTable(eqx.Module):
    """One stage's closed loop on its fixed-step grid (left points $t_j = t_k + j h$).

    **Fields:**

    - `ts`: the step start times, `(steps,)`; `h`: the step size.
    - `F`, `Uu`, `cost`: the [`ClosedLoop`][] at each `ts`, stacked.
    - `cost_end`: the running-cost matrix at the stage end $t_{k+1}$ (for the
      trapezoidal rule), or None under the re-planning policy (its gain is unbounded at
      a constrained waypoint; it keeps the left-point rule on every stage).
    - `G`: the noise matrices, `(n, n, d)` if constant, else `(steps, n, n, d)`.
    - `multiplier_map`: $\\Lambda_k$ if a multiplier is computed at $t_k$ and a
      constraint lies ahead, else None; `resets`: whether the stage starts a segment.
    - `penalty`: `(weight, C, beta)` at $t_{k+1}$, or None.
    - `noise_pattern`: for a constant, concrete `G`, the `(i, a, c)` of its nonzero
      entries (the simulation skips the rest); None otherwise (e.g. under `grad`, where
      a zero entry still has a derivative).
    """

    ts: Float[Array, " steps"]
    h: Scalar
    F: Float[Array, "steps n nz"]
    Uu: Float[Array, "steps m nz"]
    cost: Float[Array, "steps nz nz"]
    cost_end: Float[Array, "nz nz"] | None
    G: Float[Array, "..."]
    multiplier_map: Float[Array, "p n+1"] | None
    penalty: tuple | None
    resets: bool = eqx.field(static=True)
    constant_noise: bool = eqx.field(static=True)
    noise_pattern: tuple[tuple[int, int, int], ...] | None = eqx.field(static=True)


def stage_steps(plan: Plan, dt: float) -> list[int]:
    """Per stage, the whole number of steps nearest to its length / `dt`, at least one.

    **Arguments:**

    - `plan`: the plan (its stage times must be concrete).
    - `dt`: the nominal step size, positive.

    **Returns:**

    The step counts, one per stage.
    """
    steps = []
    for k, sol in enumerate(plan.stages):
        a, b = concrete_numpy(sol.t0), concrete_numpy(sol.t1)
        if a is None or b is None:
            raise ValueError(
                "Monte Carlo needs concrete stage times to lay out its grid; got traced "
                f"times for stage {k} (differentiate with respect to other leaves, or "
                "call `monte_carlo` outside `jit`)."
            )
        length = float(b) - float(a)
        if dt > length * (1 + 1e-9):
            raise ValueError(
                f"`dt` must not exceed any stage's length; got dt={dt} but stage {k} "
                f"([{float(a)}, {float(b)}]) has length {length:.6g}."
            )
        steps.append(max(1, math.floor(length / dt + 0.5)))
    return steps


def stage_tables(plan: Plan, steps: list[int], policy: str = "optimal") -> tuple[StageTable, ...]:
    """Tabulate the closed loop of every stage on its grid.

    **Arguments:**

    - `plan`: a successful dense plan.
    - `steps`: per stage, its number of steps (see [`stage_steps`][]).
    - `policy`: `"optimal"`, or `"replanning"`: the multiplier re-solved from the
      current state at every step's left end (see [`stochplan_jax.moments`][]).

    **Returns:**

    One [`StageTable`][] per stage.
    """
    patterns = []
    for stage in plan.problem.stages:
        G = None if is_function(stage.G) else concrete_numpy(stage.G)
        patterns.append(None if G is None else tuple(map(tuple, np.argwhere(G != 0).tolist())))
    return _tables(plan, tuple(steps), tuple(patterns), policy)


@eqx.filter_jit
def _tables(
    plan: Plan, steps: tuple[int, ...], patterns: tuple, policy: str
) -> tuple[StageTable, ...]:
    replanning = policy == "replanning"
    loop_fn = replanning_loop if replanning else closed_loop
    tables = []
    for stage, sol, n_steps, pattern in zip(
        plan.problem.stages, plan.stages, steps, patterns, strict=True
    ):
        h = (sol.t1 - sol.t0) / n_steps
        ts = sol.t0 + h * jnp.arange(n_steps, dtype=h.dtype)
        source = coefficient_source(stage)

        def at(t, sol=sol, source=source):
            return loop_fn(sol, source(t), t)

        loop = jax.vmap(at)(ts)
        constant = source.frozen is not None
        G = source.frozen.G if constant else jax.vmap(lambda t, s=source: s(t).G)(ts)
        penalty = None
        if stage.penalty is not None:
            penalty = (stage.penalty.weight, stage.penalty.C, stage.penalty.beta)
        tables.append(
            StageTable(
                ts=ts,
                h=h,
                F=loop.F,
                Uu=loop.Uu,
                cost=loop.cost,
                cost_end=None if replanning else at(sol.t1).cost,
                G=G,
                multiplier_map=None
                if replanning
                else (sol.multiplier_map if sol.segment_start else None),
                penalty=penalty,
                resets=replanning or sol.segment_start,
                constant_noise=constant,
                noise_pattern=pattern if constant else None,
            )
        )
    return tuple(tables)
