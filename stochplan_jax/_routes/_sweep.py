"""One stage of the stagewise sweep for a batch of (target, terminal form) pairs.

The route search builds tails backward one stage at a time: a tail from stage $k$ is a
candidate $j$ of stage $k$ followed by a tail from stage $k+1$ with cost-to-go form
$\\hat J_{k+1}$ at $t_{k+1}$. Its own form at $t_k$ comes from sweeping stage $k$ alone
with the terminal value $\\hat J_{k+1} + w_k \\hat C(\\alpha_{k,j})^T \\hat C(\\alpha_{k,j})$
and the constraint $E\\{C_k X(t_{k+1})\\} = \\alpha_{k,j}$: exactly what the full
sweep of [`stochplan_jax.solve`][] does at that waypoint (`_sweep.terminal_values`).
"""

import dataclasses

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._augmented import coefficients
from .._closed_loop import optimal_loop
from .._jit import filter_jit
from .._ode_options import ODEOptions
from .._precision import check_tolerances
from .._problem import Stage
from .._solution import RESULTS
from .._sweep import sweep_stage, terminal_values
from ._problem import RouteProblem, with_target

# solve()'s defaults, so that route values agree with solve() on the sequence problems;
# no dense output, and failures are flagged per target instead of raised
ROUTE_OPTIONS = ODEOptions(dense=False, throw=False)


def route_options(
    route: RouteProblem,
    solver: dfx.AbstractSolver,
    stepsize_controller: dfx.AbstractStepSizeController,
    adjoint: dfx.AbstractAdjoint,
    dt0: float | None,
    max_steps: int | None,
    throw: bool = ODEOptions.throw,
    /,
) -> ODEOptions:
    """The options of a route entry point's one-stage sweeps, from its ODE arguments.

    Both entry points ([`stochplan_jax.search_route`][], [`stochplan_jax.reselect_route`][])
    take the same ODE keywords, with `ODEOptions`' defaults, and build their options here
    alone: the arguments are passed in the order of their signatures (that of
    [`ODEOptions`][]' fields). Each argument is checked here, before anything is traced:
    by `ODEOptions` (a `ValueError` naming it), and `stepsize_controller`'s tolerances
    against the route's dtype, as [`stochplan_jax.solve`][] checks them.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][] (its floating dtype).
    - `solver`, `stepsize_controller`, `adjoint`, `dt0`, `max_steps`, `throw`: as for
      [`stochplan_jax.solve`][].

    **Returns:**

    The [`ODEOptions`][], without dense output. Their `throw` is the caller's: the
    sweeps themselves never raise (see [`stage_forms`][]), and the entry point raises
    or reports what they flag.
    """
    # the five diffrax arguments are ODEOptions' first five fields, in this order
    options = ODEOptions(
        solver, stepsize_controller, adjoint, dt0, max_steps, dense=False, throw=throw
    )
    check_tolerances(route.x0.dtype, stepsize_controller)
    return options


def flagging(options: ODEOptions) -> ODEOptions:
    """`options` with `throw=False`: a vmapped sweep that raised would stop the batch
    at its first failure, without the stage and candidate, so each failure is flagged
    instead (set before the compiled program, which then does not depend on `throw`)."""
    return dataclasses.replace(options, throw=False) if options.throw else options


_MIN_BATCH = 32  # batches are padded to a power of two >= this: few distinct compiles


def padded_size(size: int) -> int:
    """The batch size a batch of `size` is padded to."""
    return max(_MIN_BATCH, 1 << max(size - 1, 0).bit_length())


def _pad(x: np.ndarray, size: int) -> np.ndarray:
    """Repeat the last entry of `x` up to `size` rows (real data: no spurious failures)."""
    return np.concatenate([x, np.repeat(x[-1:], size - len(x), axis=0)]) if size > len(x) else x


def _batched(fn, stage, t_start, alphas, terminals, options, *extra):
    """`fn` on the batch padded to [`padded_size`][] (few distinct compiles), cut back."""
    B = len(alphas)
    size = padded_size(B)
    out = fn(
        stage,
        jnp.asarray(t_start),
        jnp.asarray(_pad(np.asarray(alphas), size)),
        jnp.asarray(_pad(np.asarray(terminals), size)),
        flagging(options),
        *extra,
    )
    return jax.tree.map(lambda o: o[:B], out)


def _one_stage(stage: Stage, t_start, alpha, Pi, options: ODEOptions):
    st = with_target(stage, alpha)
    y1 = terminal_values(st, (Pi, None, None, None), stage.n, Pi.dtype)
    return st, sweep_stage(st, t_start, y1, True, options, (0, ("",), ("",)))


@filter_jit
def _forms(stage, t_start, alphas, terminals, options):
    def one(alpha, Pi):
        sol = _one_stage(stage, t_start, alpha, Pi, options)[1]
        return sol.Jhat, sol.result != RESULTS.successful, sol.result

    return jax.vmap(one)(alphas, terminals)


def stage_forms(
    stage: Stage,
    t_start,
    alphas: Float[Array | np.ndarray, "B p"],
    terminals: Float[Array | np.ndarray, "B n1 n1"],
    options: ODEOptions = ROUTE_OPTIONS,
) -> tuple[np.ndarray, np.ndarray, RESULTS]:
    """The cost-to-go forms $\\hat J_k(t_k)$ of one stage for a batch of targets.

    **Arguments:**

    - `stage`: the stage (any target; it is replaced by each of `alphas`).
    - `t_start`: the stage's start time $t_k$.
    - `alphas`: the targets, `(B, p)`.
    - `terminals`: the next stage's forms $\\hat J_{k+1}(t_{k+1})$, `(B, n+1, n+1)`
      (zeros after the last stage); the stage's penalty is added here.
    - `options`: the [`ODEOptions`][] of the sweep (default [`ROUTE_OPTIONS`][]:
      `solve`'s, without dense output or raising); the sweeps run with `throw=False`
      whatever their `throw` (see [`flagging`][]).

    **Returns:**

    `(forms, failed, results)`: the forms `(B, n+1, n+1)`, a boolean `(B,)` that flags
    a singular Gramian or a failed ODE solve, and each sweep's
    [`stochplan_jax.RESULTS`][] code (one code of shape `(B,)`).
    """
    forms, failed, results = _batched(_forms, stage, t_start, alphas, terminals, options)
    return np.asarray(forms), np.asarray(failed), results


@filter_jit
def _loop_tables(stage, t_start, alphas, terminals, options, grid):
    options = dataclasses.replace(options, dense=True)

    def one(alpha, Pi):
        st, sol = _one_stage(stage, t_start, alpha, Pi, options)
        # the coefficients at their times, the plan in the stage's own time
        loop = jax.vmap(lambda s: optimal_loop(sol, coefficients(st, t_start + s), s))(grid)
        return loop, sol.multiplier_map, sol.Jhat, sol.result != RESULTS.successful

    return jax.vmap(one)(alphas, terminals)


def stage_loop_tables(
    stage: Stage,
    t_start,
    alphas: Float[Array | np.ndarray, "B p"],
    terminals: Float[Array | np.ndarray, "B n1 n1"],
    grid: Float[Array | np.ndarray, " T"],
    options: ODEOptions = ROUTE_OPTIONS,
):
    """The stagewise closed loop of one stage for a batch of targets, on a time grid.

    **Arguments:**

    - `stage`, `t_start`, `alphas`, `terminals`, `options`: as for [`stage_forms`][]
      (the sweeps are dense whatever `options.dense`).
    - `grid`: the offsets in $[0, t_{k+1} - t_k]$ from the stage's start at which to
      tabulate the closed loop.

    **Returns:**

    `(loop, Lam, forms, failed)`: the [`ClosedLoop`][] with leaves `(B, T, ...)`, the
    multiplier maps $\\Lambda$ `(B, p, n+1)` ($\\lambda = \\Lambda \\hat x(t_k)$), the
    forms `(B, n+1, n+1)` and the failure flags `(B,)`.
    """
    return _batched(_loop_tables, stage, t_start, alphas, terminals, options, jnp.asarray(grid))
