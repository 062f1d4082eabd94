"""Feedback re-selection of the route at the waypoints, evaluated by Monte Carlo.

The open-loop route fixes the node sequence at $t_0$. Re-selection keeps the stagewise
policy on each stage but, at each waypoint $t_k$, given the realised $X(t_k)$ and the
node just targeted, switches to the kept tail (among those valid after that node) whose
cost-to-go $\\hat X(t_k)^T \\hat J_k \\hat X(t_k)$ is smallest, and follows that tail's
stage controller (its multiplier computed from $X(t_k)$). The open-loop tail is always
among those kept, so by induction backward over the waypoints the expected cost of
re-selection is never above the open-loop route's: at $t_k$ the cost-to-go of the chosen
tail is at most the open-loop tail's at every realised state.

Both policies run on a Monte Carlo engine that follows branches (`EulerMaruyama` by
default), through the Monte Carlo family's entry points: each stage is a branched
[`StageTable`][] (one branch per kept tail) whose branching rule is the
re-selection (or, for the open-loop route, the tail's fixed child). Both use the same
grid rule, cost rule (trapezoidal) and noise (the same keys, so the same normals path by
path) as [`stochplan_jax.monte_carlo`][]; the open-loop route's paths are exactly those
of `monte_carlo` on the sequence problem with the same key.

A route whose stages carry bounds is refused: its sequences' plans come from multipliers
that couple their stages (see `_search`), so its tails have no cost-to-go forms to
re-select by.
"""

import math
from types import SimpleNamespace

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._augmented import coefficient_source
from .._custom_types import on_device
from .._errors import raises_solve_error
from .._monte_carlo import (
    BLOCK,
    AbstractBranching,
    AbstractEngine,
    EulerMaruyama,
    StageTable,
    WaypointPenalty,
    available_bytes,
    check_dt,
    check_engine,
    check_key,
    check_n_paths,
    check_save_paths,
    first_block,
    grid_steps,
    noise_pattern,
    noise_tables,
    scalar_estimates,
    table_bytes,
)
from .._ode_options import ODEOptions, refuse_backsolve
from .._solution import RESULTS
from ._problem import RouteProblem, check_route
from ._search import RouteResult
from ._sweep import route_options, stage_loop_tables


class RouteMonteCarlo(eqx.Module):
    """The Monte Carlo comparison of [`stochplan_jax.reselect_route`][].

    **Fields:**

    - `open_loop_value`: the exact stagewise value of the open-loop route.
    - `open_loop_mean`, `open_loop_stderr`: its Monte Carlo cost (mean, standard error).
    - `feedback_mean`, `feedback_stderr`: the same for feedback re-selection.
    - `difference_mean`, `difference_stderr`: feedback minus open loop, path by path
      (the same normals drive both).
    - `switched`: the fraction of paths whose realised node sequence differs from the
      open-loop route.
    - `times`: the simulation grid, `(T+1,)`; `paths`: the first saved paths under
      re-selection, `(saved, T+1, n)`; `open_loop_paths`: the same paths under the
      open-loop route; `nodes`: the node sequence each saved path followed, `(saved, N)`.
    - `n_paths`, `dt`: the sample size and the nominal step.
    """

    open_loop_value: Float[Array, ""]
    open_loop_mean: Float[Array, ""]
    open_loop_stderr: Float[Array, ""]
    feedback_mean: Float[Array, ""]
    feedback_stderr: Float[Array, ""]
    difference_mean: Float[Array, ""]
    difference_stderr: Float[Array, ""]
    switched: Float[Array, ""]
    times: Float[Array, " T1"]
    paths: Float[Array, "saved T1 n"]
    open_loop_paths: Float[Array, "saved T1 n"]
    nodes: Int[Array, "saved N"]
    n_paths: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)


class _Reselection(AbstractBranching):
    """At a stage's start: the kept tail of least cost-to-go among those valid after
    the node just reached (`feedback`), or the previous tail's own child (open loop)."""

    forms: Float[Array, "T n1 n1"]
    allowed: Float[Array, "J T"]  # 0 where tail t may follow node j of the previous stage
    previous_node: Int[Array, " S"]  # the node of each tail of the previous stage
    previous_child: Int[Array, " S"]  # its own continuation among this stage's tails
    feedback: Bool[Array, ""]

    def select(self, xhat, previous):
        scores = jnp.einsum("ap,tab,bp->pt", xhat, self.forms, xhat)
        scores = scores + self.allowed[self.previous_node[previous]]
        chosen = jnp.argmin(scores, axis=1)
        return jnp.where(self.feedback, chosen, self.previous_child[previous])


def check_reselection(
    route: RouteProblem, dt, branches=None, engine: AbstractEngine = EulerMaruyama()
) -> list[int]:
    """The checks of [`stochplan_jax.reselect_route`][] that need no search: the step
    `dt`, and the memory of the run, with the least `dt` that fits.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `dt`: the nominal step.
    - `branches`: the kept tails of each stage, or None for one per stage (before the
      search: the least the run can need, so that nothing that fits is refused).
    - `engine`: the engine of the run (its memory per path and its chunks' width).

    **Returns:**

    The steps per stage; raises `ValueError` naming `dt` where the tables and the saved
    paths would take more than half of the device's free memory, and naming `route`
    where its stages carry bounds (see [`stochplan_jax.reselect_route`][]).
    """
    _refuse_bounds(route)
    dt = check_dt(dt)
    steps = _grid(route, dt)
    device = jax.local_devices()[0]
    available = available_bytes(device)
    if available is None:
        return steps
    branches = [1] * len(steps) if branches is None else list(branches)
    need = sum(_run_bytes(route, steps, branches, engine))
    if need > 0.5 * available:
        least = _least_step(route, dt, branches, 0.5 * available, engine)
        raise ValueError(
            f"`dt`: the re-selection's policy tables and saved paths of {sum(steps)} "
            f"steps need about {need / 2**30:.3g} GiB, but only {available / 2**30:.2f} "
            f"GiB is available on {device.platform}; "
            + ("no step fits" if least is None else f"pass `dt={least}` or more")
            + "."
        )
    return steps


def _refuse_bounds(route: RouteProblem) -> None:
    """Refuse a route with bounds: re-selection compares tails' cost-to-go forms."""
    if route.has_bounds:
        raise ValueError(
            "`route`: feedback re-selection cannot run on a route whose stages carry "
            "bounds: it switches, at each waypoint, to the kept tail of least cost-to-go "
            "at the realised state, a quadratic form per tail, but a bound's multiplier "
            "couples a sequence's stages (the bounded solve finds it for the whole "
            "sequence from x0), so no tail has a cost-to-go of its own and no re-selection "
            "among tails is exact. Simulate the chosen route's plan instead: "
            "`sp.monte_carlo(sp.solve(sp.sequence_problem(route, result.route)), key)`."
        )


def _grid(route: RouteProblem, dt: float) -> list[int]:
    """The steps per stage, by `monte_carlo`'s grid rule."""
    starts = [float(route.t0)] + [float(s.t1) for s in route.stages[:-1]]
    return grid_steps(starts, [float(s.t1) for s in route.stages], dt)


def _least_step(route: RouteProblem, dt: float, branches, budget: float, engine) -> str | None:
    """The least step (three digits, as text) whose run fits in `budget` bytes, or None."""
    per_steps, fixed = _run_bytes(route, _grid(route, dt), branches, engine)
    if fixed >= budget:
        return None
    least = dt * per_steps / (budget - fixed)  # the part that grows with the steps
    for _ in range(10):  # each stage's steps are rounded: check, and step up if need be
        text = _round_up(least)
        try:
            if sum(_run_bytes(route, _grid(route, float(text)), branches, engine)) <= budget:
                return text
        except ValueError:  # longer than a stage
            return None
        least = float(text) * 1.001
    return None


def _run_bytes(
    route: RouteProblem, steps: list[int], branches: list[int], engine: AbstractEngine
) -> tuple[int, int]:
    """About the bytes of a re-selection run: the part that grows with the steps (the
    tables of every kept tail, and the saved block of both policies at every step) and
    the part that does not (a chunk of paths of both policies)."""
    # `table_bytes` reads the state size and the stages' `p` and `m` alone
    sizes = SimpleNamespace(n=route.n, stages=[s.template for s in route.stages])
    tables = table_bytes(sizes, [b * k for b, k in zip(branches, steps, strict=True)])
    n, m = route.n, max(s.template.m for s in route.stages)
    itemsize = np.dtype(route.x0.dtype).itemsize
    # `_saved` keeps one block's x and u at every step, for each policy
    saved = 2 * itemsize * BLOCK * (n + m) * (sum(steps) + 1)
    per_path = engine.bytes_per_path(
        n=n,
        nz=n + 1 + max(s.template.p for s in route.stages),
        d=route.stages[0].template.d,
        n_waypoints=len(steps) + 1,
        steps=max(steps),
    )
    chunk = 2 * per_path * engine.blocks_per_device * BLOCK
    return tables + saved, chunk


def _round_up(x: float) -> str:
    """`x` rounded up to three significant digits, as text."""
    unit = 10.0 ** (math.floor(math.log10(x)) - 2)
    return f"{math.ceil(x / unit * (1 - 1e-12)) * unit:.3g}"


def _stage_table(route, k, start, steps, result, options) -> tuple[StageTable, np.ndarray]:
    """Stage `k`'s kept tails as one branched table (open loop); and their nodes."""
    stage = route.stages[k]
    tails = result.tails[k]
    length = float(stage.t1) - start
    # the step starts and the stage end, as offsets from the stage's start (the plan is
    # read in the stage's own time, exact at any origin) and as the times they are
    offsets = length * np.arange(steps + 1) / steps
    ts = start + offsets
    first = np.asarray(tails.nodes[:, 0])
    child = np.asarray(tails.child)
    nxt = result.tails[k + 1].forms if k + 1 < len(route.stages) else None
    zeros = np.zeros_like(np.asarray(tails.forms))
    terminals = zeros if nxt is None else np.asarray(nxt)[child]
    alphas = np.asarray(stage.candidates)[first]
    loop, Lam, forms, failed = stage_loop_tables(
        stage.template, start, alphas, terminals, offsets, options
    )
    if np.any(np.asarray(failed)):
        raise ValueError(f"`stages[{k}]`: the dense sweep of a kept tail failed.")
    source = coefficient_source(stage.template)
    constant = source.constant
    pen = stage.template.penalty
    by_step = lambda a: jnp.swapaxes(a[:, :-1], 0, 1)  # noqa: E731 (B, S+1, ...) -> (S, B, ...)
    G, H, G0 = noise_tables(source, jnp.asarray(ts[:-1]))
    table = StageTable(
        ts=jnp.asarray(ts[:-1]),
        h=jnp.asarray(length / steps),
        F=by_step(loop.F),
        Uu=by_step(loop.Uu),
        cost=by_step(loop.cost),
        cost_end=loop.cost[:, -1],
        G=G,
        multiplier_map=Lam,
        # the route's penalty follows the constraint: centred on each branch's target
        penalty=None
        if pen is None
        else WaypointPenalty(pen.weight, stage.template.constraint.C, jnp.asarray(alphas)),
        policy=None,
        branching=None,
        segment_start=True,
        constant_noise=constant,
        noise_pattern=noise_pattern(stage.template.G) if constant else None,
        H=H,
        G0=G0,
    )
    return table, first


def _route_tables(route, result, dt, options) -> tuple[tuple[StageTable, ...], tuple, list]:
    """The branched tables of every stage, their branching data, and the grid steps."""
    starts = [float(route.t0)] + [float(s.t1) for s in route.stages[:-1]]
    ends = [float(s.t1) for s in route.stages]
    steps = grid_steps(starts, ends, dt)  # as `monte_carlo` lays out its grid
    sel0 = int(np.argmin(np.asarray(result.values)))
    tables, rules = [], []
    prev_node, prev_child = np.zeros(1, int), np.array([sel0])
    for k in range(len(route.stages)):
        table, first = _stage_table(route, k, starts[k], steps[k], result, options)
        tails = result.tails[k]
        J_prev = 1 if k == 0 else route.stages[k - 1].n_candidates
        allowed = np.full((J_prev, len(first)), np.inf)
        for j, rows in enumerate(tails.after):
            allowed[j, list(rows)] = 0.0
        rules.append((tails.forms, allowed, prev_node, prev_child, k > 0))
        tables.append(table)
        prev_node, prev_child = first, np.asarray(tails.child)
    return tuple(tables), tuple(rules), steps


def _with_rules(tables, rules, feedback: bool) -> tuple[StageTable, ...]:
    out = []
    for table, (forms, allowed, node, child, reselect) in zip(tables, rules, strict=True):
        rule = _Reselection(
            jnp.asarray(forms),
            jnp.asarray(allowed),
            jnp.asarray(node),
            jnp.asarray(child),
            jnp.asarray(feedback and reselect),
        )
        out.append(eqx.tree_at(lambda t: t.branching, table, rule, is_leaf=lambda x: x is None))
    return tuple(out)


class _Pair(eqx.Module):
    """Both policies' tables (the same but for the branching rule) and the start."""

    x0: Float[Array, " n"]
    t0: Float[Array, ""]
    feedback: tuple[StageTable, ...]
    open_loop: tuple[StageTable, ...]
    first_nodes: tuple[Int[Array, " _T"], ...]  # T differs per stage
    route: Int[Array, " N"]
    engine: AbstractEngine = eqx.field(static=True)


def _both(pair: _Pair, keys, save: bool):
    engine = pair.engine
    run = lambda tables: engine.simulate(  # noqa: E731
        x0=pair.x0,
        t0=pair.t0,
        tables=tables,
        keys=keys,
        block=BLOCK,
        antithetic=False,
        functionals=(),
        save=save,
    )
    return run(pair.feedback), run(pair.open_loop)


def _scalars(pair: _Pair, fb, ol):
    """Per path: feedback cost, open-loop cost, their difference, whether it switched."""
    nodes = jnp.stack([f[b] for f, b in zip(pair.first_nodes, fb.branches, strict=True)])
    switched = jnp.any(nodes != pair.route[:, None], axis=0).astype(fb.cost.dtype)
    return jnp.stack([fb.cost, ol.cost, fb.cost - ol.cost, switched]), nodes


def _per_path(pair: _Pair, keys):
    """The per-path scalars of `_scalars` for the blocks of paths keyed by `keys`."""
    return _scalars(pair, *_both(pair, keys, save=False))[0]


def _saved(pair: _Pair, keys):
    fb, ol = _both(pair, keys, save=True)
    return fb.x, ol.x, _scalars(pair, fb, ol)[1]


@raises_solve_error
def reselect_route(
    route: RouteProblem,
    result: RouteResult,
    key: PRNGKeyArray,
    *,
    n_paths: int = 10_000,
    dt: float = 1e-2,
    save_paths: int = 20,
    engine: AbstractEngine = EulerMaruyama(),
    solver: dfx.AbstractSolver = ODEOptions.solver,
    stepsize_controller: dfx.AbstractStepSizeController = ODEOptions.stepsize_controller,
    adjoint: dfx.AbstractAdjoint = ODEOptions.adjoint,
    dt0: float | None = ODEOptions.dt0,
    max_steps: int | None = ODEOptions.max_steps,
) -> RouteMonteCarlo:
    """Feedback re-selection against the open-loop route, by Monte Carlo.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `result`: a [`stochplan_jax.RouteResult`][] of a backward search (`Exact()`,
      `DP()` or `Beam(width)`): its kept tails are the tails re-selection chooses from.
    - `key`: a PRNG key; both policies use the same normals, path by path, and the
      open-loop route's paths are those of [`stochplan_jax.monte_carlo`][] on the
      sequence problem with this key.
    - `n_paths`: the number of paths (at least 2; checked as `monte_carlo` checks it).
    - `dt`: the nominal step: each stage takes the whole number of steps nearest to its
      length / `dt`, as in `monte_carlo`.
    - `save_paths`: how many paths to keep for plotting (at most 1024).
    - `engine`: the Monte Carlo engine, one that follows branched tables
      (`supports_branches`): [`stochplan_jax.EulerMaruyama`][]`()` (the default; its
      `normals` field sets the precision of the normals).
    - `solver`, `stepsize_controller`, `adjoint`, `dt0`, `max_steps`: passed to
      `diffrax.diffeqsolve` for the dense sweeps of the kept tails, as
      [`stochplan_jax.solve`][] and [`stochplan_jax.search_route`][] pass them (the
      same names and defaults; `dt0` is in $t$, a `ConstantStepSize` needs it).
      Nothing here is differentiated, and the sweeps are dense (the policy tables are
      read from them), so `BacksolveAdjoint`, which diffrax runs without a dense
      solution only, is refused.

    There is no `dense` (the sweeps are always dense) and no `throw`: like
    [`stochplan_jax.monte_carlo`][], the result has no `result` code, and a failed
    sweep raises (the search swept the same tails already).

    A route whose stages carry bounds is refused (a `ValueError` naming `route`): its
    sequences' plans come from the bounds' multipliers, which couple their stages, so
    its tails have no cost-to-go forms to re-select by. Simulate the chosen sequence's
    bounded plan with [`stochplan_jax.monte_carlo`][] instead.

    **Returns:**

    A [`stochplan_jax.RouteMonteCarlo`][].
    """
    check_route(route)
    _refuse_bounds(route)
    # every ODE argument checked first, naming it (as `solve` and `search_route` check them)
    options = route_options(route, solver, stepsize_controller, adjoint, dt0, max_steps)
    refuse_backsolve(
        adjoint,
        "re-selection's sweeps",
        "they are dense (the policy tables are read from them)",
        "the default `RecursiveCheckpointAdjoint()` (nothing here is differentiated)",
    )
    if not isinstance(result, RouteResult):
        raise ValueError(
            "`result` must be the RouteResult of `sp.search_route(route)`; got "
            f"{type(result).__name__}."
        )
    if len(result.tails) != len(route.stages):
        raise ValueError(
            "`result` must come from a backward search (method `Exact()`, `DP()` or "
            f"`Beam(width)`), which keeps the tails of every stage; got {result.method.name!r}."
        )
    if not result.route:
        raise ValueError(
            "`result` holds no route: no sequence solved in its search "
            f"(`search_route(..., throw=False)`): {RESULTS[result.result]}"
        )
    n_paths = check_n_paths(n_paths, least=2)
    dt = check_dt(dt)
    key = check_key(key)
    engine = check_engine(engine)
    if not engine.supports_branches:
        raise ValueError(
            "`engine` must follow branched tables (`supports_branches`), as "
            f"`stochplan_jax.EulerMaruyama()` does: re-selection switches tails per path; "
            f"got {engine.name}."
        )
    # before the sweeps of the kept tails: their tables and the saved paths must fit
    check_reselection(route, dt, [np.shape(t.nodes)[0] for t in result.tails], engine)
    # at most a block; more than the run's paths, or 0, is clamped as before (the
    # default of 20 with a shorter run keeps them all; the plots need one)
    save = max(min(check_save_paths(save_paths, BLOCK), n_paths), 1)
    tables, rules, _ = _route_tables(route, result, dt, options)
    pair = _Pair(
        x0=route.x0,
        t0=jnp.asarray(route.t0),
        feedback=_with_rules(tables, rules, True),
        open_loop=_with_rules(tables, rules, False),
        first_nodes=tuple(on_device(np.asarray(t.nodes[:, 0])) for t in result.tails),
        route=on_device(np.asarray(result.route)),
        engine=engine,
    )

    # -- the paths, in chunks of blocks, reduced to sums (the same statistics as monte_carlo)
    est = scalar_estimates(
        _per_path, pair, key, n_paths=n_paths, width=4, dtype=route.x0.dtype, engine=engine
    )
    fb_x, ol_x, nodes = first_block(_saved, pair, key)
    times = np.concatenate([np.asarray(t.ts) for t in tables] + [[float(route.stages[-1].t1)]])
    return RouteMonteCarlo(
        open_loop_value=jnp.asarray(result.value),
        open_loop_mean=jnp.asarray(est.mean[1]),
        open_loop_stderr=jnp.asarray(est.mean_stderr[1]),
        feedback_mean=jnp.asarray(est.mean[0]),
        feedback_stderr=jnp.asarray(est.mean_stderr[0]),
        difference_mean=jnp.asarray(est.mean[2]),
        difference_stderr=jnp.asarray(est.mean_stderr[2]),
        switched=jnp.asarray(est.mean[3]),
        times=jnp.asarray(times),
        paths=jnp.moveaxis(fb_x[..., :save], -1, 0),
        open_loop_paths=jnp.moveaxis(ol_x[..., :save], -1, 0),
        nodes=jnp.moveaxis(nodes[:, :save], -1, 0),
        n_paths=n_paths,
        dt=float(dt),
    )
