"""The simulation grid and the policy tabulated on it: what a Monte Carlo engine reads.

A [`stochplan_jax.StageTable`][] is the whole interface between a plan (or a route's kept tails) and
an engine: the grid, the closed loop on it, the noise, the multiplier map, the penalty,
and for engines that integrate in continuous time the policy as a function of time. A
table may hold several *branches* (alternative closed loops on one stage, stacked on a
leading axis), of which every path follows one, chosen at the stage's start by the
table's [`stochplan_jax.AbstractBranching`][] rule: the routes' feedback re-selection is written so.
"""

import abc
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._augmented import Coefficients, CoefficientSource, coefficient_source
from .._checks import concrete_numpy
from .._closed_loop import ClosedLoop
from .._custom_types import Scalar, is_function
from .._jit import filter_jit
from .._policies import AbstractPolicy, Optimal
from .._runs import scan_trees, structure_runs
from .._solution import Plan, StageSolution


class AbstractBranching(eqx.Module):
    """How each path picks a branch of a branched [`stochplan_jax.StageTable`][] at its start."""

    @abc.abstractmethod
    def select(self, xhat: Float[Array, "n1 P"], previous: Int[Array, " P"]) -> Int[Array, " P"]:
        """The branch index of every path.

        **Arguments:**

        - `xhat`: the paths' augmented states $(x, 1)$ at the stage's start.
        - `previous`: the branch each path followed on the previous stage (zeros on the
          first stage).

        **Returns:**

        The branch indices, `(P,)`.
        """


class WaypointPenalty(eqx.Module):
    """The penalty $w |C x - \\beta|^2$ added at a stage's end (`beta`: `(B, p)` if branched)."""

    weight: Scalar
    C: Float[Array, "p n"]
    beta: Float[Array, "*B p"]


def _waypoint_penalty(stage) -> WaypointPenalty:
    """The stage's penalty as a [`WaypointPenalty`][]: a matrix weight $W = L L^T$ as the
    weight 1 on the output $L^T C$ about $L^T \\beta$ (the same form, which the engines
    add as $w |C x - \\beta|^2$)."""
    weight = stage.penalty.weight
    C, beta = stage.penalised_output()
    if weight.ndim == 0:
        return WaypointPenalty(weight, C, beta)
    e, U = jnp.linalg.eigh(0.5 * (weight + weight.T))
    L = U * jnp.sqrt(jnp.maximum(e, 0.0))[None, :]
    return WaypointPenalty(jnp.ones((), weight.dtype), L.T @ C, L.T @ beta)


class StagePolicy(eqx.Module):
    """The policy of one stage in continuous time, for engines that step adaptively.

    Its methods take the time as `offset` $= t - t_k$, the time since the stage's start,
    as an engine carries it: integrating in the absolute $t$ would keep only a few digits
    of the stage's time at a large $t_k$. The coefficients are evaluated at
    $t_k + $ `offset`.

    **Fields:**

    - `solution`: the stage's dense [`stochplan_jax.StageSolution`][].
    - `source`: its coefficients as a function of time (a `CoefficientSource`).
    - `rule`: the [`stochplan_jax.AbstractPolicy`][] whose closed loop is simulated
      (default [`stochplan_jax.Optimal`][]`()`, the plan's own); one with
      `bounded_gain` (the tables give other policies no `StagePolicy`).
    """

    solution: StageSolution
    source: CoefficientSource
    rule: AbstractPolicy = Optimal()

    def coefficients(self, offset: Scalar) -> Coefficients:
        """The stage's coefficients at `offset` into the stage."""
        return self.source(self.solution.t0 + offset)

    def closed_loop(self, offset: Scalar) -> ClosedLoop:
        """The `ClosedLoop` at `offset` into the stage."""
        return self.rule.loop(self.solution, self.coefficients(offset), offset)

    def G(self, offset: Scalar) -> Float[Array, "n n d"]:
        """The state-dependent noise matrices at `offset` into the stage."""
        return self.coefficients(offset).G

    def diffusion(self, offset: Scalar, x: Float[Array, " n"], u: Float[Array, " m"] | None):
        """$\\sigma(x, u) = \\sum_i x_i G_i + \\sum_j u_j H_j + G_0$ at `offset` into the
        stage, `(n, d)`."""
        c = self.coefficients(offset)
        b = jnp.einsum("i,iac->ac", x, c.G)
        if c.H is not None:
            b = b + jnp.einsum("j,jac->ac", u, c.H)
        if c.G0 is not None:
            b = b + c.G0
        return b


class ModelTable(eqx.Module):
    """A nonlinear model on one stage's grid, for a plan of a
    [`stochplan_jax.NonlinearProblem`][]: the engine simulates the model's own drift,
    diffusion and running cost, not the linearisation the plan was made on.

    The control is $u = \\bar u_j + U_u z$ in $z = (x - \\bar x_j, \\lambda, 1)$ (the
    deviation plan's closed loop around the nominal), and the multiplier at a segment
    start is computed from $(x - \\bar x_0, 1)$. The paths carry the states $x$ of the
    model (`(n, P)`, paths last); the methods evaluate the model for all of them.

    **Fields:**

    - `drift`, `diffusion`, `cost`: the stage's functions `(t, x, u, args)` of a
      [`stochplan_jax.NonlinearStage`][] (`diffusion` or `cost` may be None: no noise,
      no running cost).
    - `args`: the problem's `args`.
    - `xbar`, `ubar`: the nominal state and control at the grid's step starts and the
      stage's end, `(steps + 1, n)` and `(steps + 1, m)`.
    - `Uu_end`: the control map $U_u$ at the stage's end (the trapezoidal rule's last
      point), or None with a policy without `bounded_gain`.
    - `d`: the noise dimension (the diffusion's columns; 1 without a diffusion).
    """

    drift: Callable = eqx.field(static=True)
    diffusion: Callable | None = eqx.field(static=True)
    cost: Callable | None = eqx.field(static=True)
    args: Any
    xbar: Float[Array, "steps1 n"]
    ubar: Float[Array, "steps1 m"]
    Uu_end: Float[Array, "m nz"] | None
    d: int = eqx.field(static=True)

    def deviation(self, x: Float[Array, "n P"], xbar: Float[Array, " n"]) -> Float[Array, "n P"]:
        """$x - \\bar x$ for every path (the deviation plan's state)."""
        return x - xbar[:, None]

    def rate(
        self, t: Scalar, x: Float[Array, "n P"], u: Float[Array, "m P"]
    ) -> Float[Array, "n P"]:
        """The drift $f(t, x, u)$ of every path."""
        return jax.vmap(self.drift, in_axes=(None, 1, 1, None), out_axes=1)(t, x, u, self.args)

    def noise(
        self, t: Scalar, x: Float[Array, "n P"], u: Float[Array, "m P"], dZ: Float[Array, "d P"]
    ) -> Float[Array, "n P"]:
        """$\\sigma(t, x, u)\\, dZ$ of every path (zeros without a diffusion)."""
        if self.diffusion is None:
            return jnp.zeros_like(x)
        sigma = jax.vmap(self.diffusion, in_axes=(None, 1, 1, None), out_axes=2)(
            t, x, u, self.args
        )
        return jnp.einsum("adp,dp->ap", sigma, dZ)

    def running_cost(self, t: Scalar, x: Float[Array, "n P"], u: Float[Array, "m P"]):
        """The running cost $\\ell(t, x, u)$ of every path, `(P,)` (zeros without one)."""
        if self.cost is None:
            return jnp.zeros(x.shape[1:], x.dtype)
        return jax.vmap(self.cost, in_axes=(None, 1, 1, None))(t, x, u, self.args)


class StageTable(eqx.Module):
    """One stage's closed loop on its fixed-step grid (left points $t_j = t_k + j h$).

    **Fields:**

    - `ts`: the step start times, `(steps,)`; `h`: the step size.
    - `F`, `Uu`, `cost`: the `ClosedLoop` at each `ts`, stacked: the drift
      $F z$, the control $U_u z$ and the running cost $z^T \\Sigma_z z$ in
      $z = (x, \\lambda, 1)$, with `nz = n + p + 1` ($\\lambda$ the held multiplier).
      Branched: `(steps, B, ...)`.
    - `cost_end`: the running-cost matrix at the stage end $t_{k+1}$ (for the
      trapezoidal rule), or None for a policy without `bounded_gain` (the re-planning
      policy, whose gain is unbounded at a constrained waypoint; it keeps the
      left-point rule on every stage).
    - `G`: the state-dependent noise matrices, `(n, n, d)` if constant, else
      `(steps, n, n, d)`; `H` and `G0`: the control-dependent noise `(m, n, d)` and the
      additive noise `(n, d)` likewise (with a leading `steps` axis if not constant), or
      None. The engine simulates $\\sigma(x, u) = \\sum_i x_i G_i + \\sum_j u_j H_j + G_0$
      with the tabulated control $u = U_u z$.
    - `multiplier_map`: $\\Lambda_k$, `(p, n+1)` (branched: `(B, p, n+1)`), if a
      multiplier is computed at $t_k$ and a constraint lies ahead, else None;
      `segment_start`: whether the stage starts a segment (the multiplier is then
      computed from the path's $\\hat x(t_k)$; otherwise the previous one is held;
      under a policy that holds no multiplier, such as the re-planning policy, every
      stage starts one, with no multiplier).
    - `penalty`: a [`stochplan_jax.WaypointPenalty`][] at $t_{k+1}$, or None.
    - `policy`: the stage's [`stochplan_jax.StagePolicy`][] in continuous time: the
      plan's own policy, for engines that step adaptively (None for branched tables and
      under any other policy, which such an engine then cannot run: see
      `AbstractEngine.supports_replanning`).
    - `branching`: None, or the rule by which each path picks a branch.
    - `constant_noise`: whether `G` is constant; `noise_pattern`: for a constant,
      concrete `G`, the `(i, a, c)` of its nonzero entries (the simulation skips the
      rest); None otherwise (e.g. under `grad`, where a zero entry has a derivative).
    - `model`: None for a linear problem's plan; for a nonlinear problem's, its
      [`stochplan_jax.ModelTable`][]: the paths' drift, noise and running cost are then the model's
      own functions, under the control $\\bar u + U_u z$ with $z$ built from the
      deviation $x - \\bar x$ (`F`, `cost`, `cost_end` and the noise fields describe
      the linearisation and are not simulated). An engine without `supports_nonlinear`
      is refused such tables.
    """

    ts: Float[Array, " steps"]
    h: Scalar
    F: Float[Array, "steps *B n nz"]
    Uu: Float[Array, "steps *B m nz"]
    cost: Float[Array, "steps *B nz nz"]
    cost_end: Float[Array, "*B nz nz"] | None
    G: Float[Array, "..."]
    multiplier_map: Float[Array, "*B p n1"] | None
    penalty: WaypointPenalty | None
    policy: StagePolicy | None
    branching: AbstractBranching | None
    segment_start: bool = eqx.field(static=True)
    constant_noise: bool = eqx.field(static=True)
    noise_pattern: tuple[tuple[int, int, int], ...] | None = eqx.field(static=True)
    H: Float[Array, "..."] | None = None
    G0: Float[Array, "..."] | None = None
    model: ModelTable | None = None


def noise_tables(source: CoefficientSource, ts: Float[Array, " steps"]) -> tuple:
    """The noise coefficients `(G, H, G0)` of a stage on its grid (see [`StageTable`][]).

    **Arguments:**

    - `source`: the stage's coefficients as a function of time.
    - `ts`: the grid's step start times.

    **Returns:**

    `(G, H, G0)`: each constant if the stage's coefficients are, else one per step; `H`
    and `G0` None where the stage has no such noise.
    """
    if source.constant:
        c = source.frozen
        return c.G, c.H, c.G0
    c = jax.vmap(source)(ts)
    return c.G, c.H, c.G0


def grid_steps(starts, ends, dt: float) -> list[int]:
    """Per stage, the whole number of steps nearest to its length / `dt`, at least one.

    The one grid rule of the library's simulations.

    **Arguments:**

    - `starts`, `ends`: the stages' start and end times (concrete).
    - `dt`: the nominal step size, positive.

    **Returns:**

    The step counts, one per stage.
    """
    steps = []
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        length = float(b) - float(a)
        if dt > length * (1 + 1e-9):
            raise ValueError(
                f"`dt` must not exceed any stage's length; got dt={dt} but stage {k} "
                f"([{float(a)}, {float(b)}]) has length {length:.6g}."
            )
        count = length / dt + 0.5
        if not math.isfinite(count):
            raise ValueError(
                f"`dt` must be a step size that divides stage {k} (length {length:.6g}) "
                f"into a countable number of steps; got dt={dt}."
            )
        steps.append(max(1, math.floor(count)))
    return steps


def stage_steps(plan: Plan, dt: float) -> list[int]:
    """[`grid_steps`][] for the stages of `plan` (its stage times must be concrete).

    **Arguments:**

    - `plan`: the plan.
    - `dt`: the nominal step size, positive.

    **Returns:**

    The step counts, one per stage.
    """
    starts, ends = [], []
    for k, sol in enumerate(plan.stages):
        a, b = concrete_numpy(sol.t0), concrete_numpy(sol.t1)
        if a is None or b is None:
            raise ValueError(
                "Monte Carlo needs concrete stage times to lay out its grid; got traced "
                f"times for stage {k} (differentiate with respect to other leaves, or "
                "call `monte_carlo` outside `jit`)."
            )
        starts.append(a)
        ends.append(b)
    return grid_steps(starts, ends, dt)


def noise_pattern(G) -> tuple[tuple[int, int, int], ...] | None:
    """The `(i, a, c)` of the nonzero entries of a concrete, constant `G`, else None."""
    G = None if is_function(G) else concrete_numpy(G)
    return None if G is None else tuple(map(tuple, np.argwhere(G != 0).tolist()))


def table_runs(tables) -> list[list[int]]:
    """The runs of consecutive tables that an engine may simulate by one scan.

    A run's tables share one structure (shapes, grid length, noise pattern; see
    `_runs.structure_runs`; their `policy` is not compared), are unbranched, and each
    starts a segment, so that a stage reads nothing of the previous one but the paths.

    **Arguments:**

    - `tables`: the [`StageTable`][]s of a run, first to last.

    **Returns:**

    Lists of consecutive indices, first to last; every other table alone.
    """
    keys = [dataclasses.replace(t, policy=None) for t in tables]
    out = []
    for run in structure_runs(keys):
        if all(tables[k].segment_start and tables[k].branching is None for k in run):
            out.append(run)
        else:
            out.extend([k] for k in run)
    return out


def scan_run(f, carry, xs: list):
    """`lax.scan` of `f(carry, x)` over a run of [`table_runs`][] (each `x` a table, or
    a tuple holding one), its outputs stacked on a leading axis.

    **Arguments:**

    - `f`: `(carry, x) -> (carry, out)`, `out` a pytree of arrays and None.
    - `carry`: the initial carry.
    - `xs`: one element per table of the run.

    **Returns:**

    `(carry, outs)`: the outputs' arrays, stacked.
    """
    carry, outs = scan_trees(f, carry, xs, stacked=True)
    return carry, eqx.combine(outs.arrays, outs.static)


def stage_tables(
    plan: Plan, steps: list[int], policy: AbstractPolicy = Optimal()
) -> tuple[StageTable, ...]:
    """Tabulate the closed loop of every stage of `plan` on its grid.

    **Arguments:**

    - `plan`: a successful dense plan.
    - `steps`: per stage, its number of steps (see [`stage_steps`][]).
    - `policy`: the policy tabulated, read through its traits: the plan's own
      (`Optimal()`), or one that holds no multiplier such as `Replanning()`, the
      multiplier re-solved from the current state at every step's left end (see
      [`stochplan_jax.moments`][]); every stage then starts a segment. Its
      `waypoint_cutoff` is not used: the grid reads the gain at each step's left end,
      at most one step before the waypoint, where it is finite.

    **Returns:**

    One [`stochplan_jax.StageTable`][] per stage.
    """
    patterns = tuple(noise_pattern(stage.G) for stage in plan.problem.stages)
    held = policy.holds_multiplier
    # the program computes the arrays that depend on the grid; what a table takes from
    # the stage and its solution as they are (the dense solution for `policy`, the
    # penalty, the multiplier map) is added here, not passed through the program, whose
    # compile time would then grow with every leaf of every stage
    arrays = _plan_tables(plan, tuple(steps), policy)
    tables = []
    for stage, sol, pattern, a in zip(
        plan.problem.stages, plan.stages, patterns, arrays, strict=True
    ):
        frozen = a["frozen"]
        constant = frozen is not None
        source = CoefficientSource(stage, frozen)  # None: evaluated at each time
        # constant: the frozen coefficients' (no work); else as the program tabulated them
        G, H, G0 = (frozen.G, frozen.H, frozen.G0) if constant else (a["G"], a["H"], a["G0"])
        penalty = None if stage.penalty is None else _waypoint_penalty(stage)
        tables.append(
            StageTable(
                ts=a["ts"],
                h=a["h"],
                F=a["F"],
                Uu=a["Uu"],
                cost=a["cost"],
                cost_end=a["cost_end"],
                G=G,
                multiplier_map=sol.multiplier_map if held and sol.segment_start else None,
                penalty=penalty,
                # in continuous time only a gain bounded to the stage's end is finite
                policy=StagePolicy(sol, source, policy) if policy.bounded_gain else None,
                branching=None,
                segment_start=not held or sol.segment_start,
                constant_noise=constant,
                noise_pattern=pattern if constant else None,
                H=H,
                G0=G0,
            )
        )
    return tuple(tables)


@filter_jit
def _plan_tables(plan: Plan, steps: tuple[int, ...], policy: AbstractPolicy) -> list[dict]:
    """Per stage, the arrays of its table that the program computes (`_table_arrays`)."""
    stages, solutions = plan.problem.stages, plan.stages
    arrays = [None] * len(stages)
    # a run of stages of one structure and grid is tabulated by one scan, so that the
    # program's compile time does not grow with the number of stages
    items = [(stages[k], solutions[k], steps[k]) for k in range(len(stages))]
    for run in structure_runs(items):
        xs = [(stages[k], solutions[k]) for k in run]
        n_steps = steps[run[0]]

        def one(carry, x, n_steps=n_steps):
            return carry, _table_arrays(*x, n_steps, policy)

        if len(run) == 1:
            outs = [one(None, xs[0])[1]]
        else:
            outs = scan_trees(one, None, xs)[1]
        for k, out in zip(run, outs, strict=True):
            arrays[k] = out
    return arrays


def _table_arrays(stage, sol: StageSolution, n_steps: int, policy: AbstractPolicy) -> dict:
    """The arrays of one stage's table that depend on its grid (the grid, the closed
    loop on it, the noise where it varies in time), and the stage's coefficients
    evaluated once if they are constant (`frozen`, else None)."""
    h = (sol.t1 - sol.t0) / n_steps
    # the policy is read at the steps' offsets into the stage; the absolute times (the
    # grid reported, the coefficients) are t_k + offset, whose rounding at a large t_k
    # must not reach the plan's time
    offsets = h * jnp.arange(n_steps, dtype=h.dtype)
    ts = sol.t0 + offsets
    source = coefficient_source(stage)

    def at(offset, t):
        return policy.loop(sol, source(t), offset)

    loop = jax.vmap(at)(offsets, ts)
    out = dict(
        ts=ts,
        h=h,
        F=loop.F,
        Uu=loop.Uu,
        cost=loop.cost,
        cost_end=at(sol.t1 - sol.t0, sol.t1).cost if policy.bounded_gain else None,
        frozen=source.frozen if source.constant else None,
    )
    if not source.constant:
        out["G"], out["H"], out["G0"] = noise_tables(source, ts)
    return out
