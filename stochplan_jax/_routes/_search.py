"""The open-loop optimal route: the node sequence minimising $J_0(x_0; j_0..j_{N-1})$.

Four methods, one entry point ([`search_route`][]), each a strategy object that carries
its own parameters (as diffrax's `adjoint=BacksolveAdjoint()`):

- [`Brute`][stochplan_jax.Brute]`()`: every admissible sequence solved by
  [`stochplan_jax.solve`][], vmapped. The reference; exponential in the number of stages.
- [`DP`][stochplan_jax.DP]`()`: when every $C_k$ is square (a node is a full state),
  discrete dynamic programming over nodes: the best tail after a node depends on the
  node alone.
- [`Exact`][stochplan_jax.Exact]`(pruning, rtol)`: backward enumeration of tails with
  the exact pruning of `_prune`.
- [`Beam`][stochplan_jax.Beam]`(width, pruning, rtol)`: as `Exact`, then at most `width`
  tails are kept after each node (the smallest at the node's reference state): a
  heuristic for graphs too large for exact search; with a width no smaller than the
  largest surviving group it is `Exact`.

All use the stagewise formulation.

**Bounds.** A route whose stages carry bounds ([`stochplan_jax.SecondMomentBound`][],
[`stochplan_jax.ChanceConstraint`][]) is searched by `Brute()` alone: a sequence's value
is then that of [`stochplan_jax.solve`][] with its bounds, the dual value at multipliers
that couple all the sequence's stages, so no tail from a stage has a cost-to-go form of
its own, and the backward search, which compares and prunes tails by those forms, has
nothing exact to compare. The backward methods refuse such a route.
"""

import abc
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._augmented import hat
from .._checks import checked_count, is_nonnegative_real
from .._errors import raises_solve_error
from .._jit import filter_jit
from .._ode_options import ODEOptions, solve_arguments
from .._problem import Problem
from .._solution import RESULTS, BoundsReport
from .._sweep import solve
from ._problem import RouteProblem, check_route, sequence_batches, with_target
from ._prune import PRUNINGS, node_frame, prune
from ._sweep import flagging, padded_size, route_options, stage_forms


class AbstractRouteMethod(eqx.Module):
    """How [`stochplan_jax.search_route`][] searches: `Exact`, `Beam`, `DP` or `Brute`.

    A method is known by what it does: `check` refuses a route it cannot search, and
    `select` chooses the tails kept after each node in the backward search that
    `search` runs (Brute force's `search` enumerates every sequence instead, and keeps
    every tail). A method written from this class alone, with `name`, `check` and
    `select`, runs in `search_route` and its result in
    [`stochplan_jax.reselect_route`][].

    **Class attributes:**

    - `name`: the method's name on the command line and in the result JSON.
    """

    name: eqx.AbstractClassVar[str]

    @abc.abstractmethod
    def check(self, route: RouteProblem) -> None:
        """Raise a `ValueError` if this method cannot search `route`.

        **Arguments:**

        - `route`: the [`stochplan_jax.RouteProblem`][] to be searched.
        """

    @abc.abstractmethod
    def select(
        self,
        forms: Float[np.ndarray, "T n1 n1"],
        C: Float[np.ndarray, "p n"],
        alpha: Float[np.ndarray, " p"],
        x0hat: Float[np.ndarray, " n1"],
    ) -> Int[np.ndarray, " kept"]:
        """The tails kept after one node $\\{C_k x = \\alpha\\}$ of stage $k - 1$.

        **Arguments:**

        - `forms`: the cost-to-go forms $\\hat J_k$ of the (at least two) tails from
          stage $k$ that may follow the node.
        - `C`, `alpha`: the node's output and target.
        - `x0hat`: the route's augmented initial state $(x_0, 1)$.

        **Returns:**

        The indices (into `forms`, increasing) of the tails kept, at least one.
        """

    def search(self, route: RouteProblem, options: ODEOptions) -> "RouteResult":
        """The search itself: backward over the stages, keeping after each node the
        tails of `select`.

        **Arguments:**

        - `route`: the route, checked (`check`).
        - `options`: the diffrax options of the stage sweeps, as
          [`stochplan_jax.search_route`][] was given them; with `options.throw` False a
          failed sweep is reported in the result's `result` instead of raised.

        **Returns:**

        A [`stochplan_jax.RouteResult`][]. A route with bounds is refused (a
        `ValueError` naming `Brute()`): see the module's docstring.
        """
        return _backward(route, self, options)


def _check_pruning(pruning, rtol) -> None:
    if pruning not in PRUNINGS:
        raise ValueError(
            f"`pruning` must be one of {', '.join(map(repr, PRUNINGS))}; got {pruning!r}."
        )
    # a negative or NaN tolerance reached scipy's linprog, or pruned without a word
    if not is_nonnegative_real(rtol):
        raise ValueError(f"`rtol` must be a finite number >= 0; got {rtol!r}.")


class Exact(AbstractRouteMethod):
    """Pruned backward search: exact (the default method).

    Tails are built backward one stage at a time, and a tail is removed after a node only
    with a certificate that another kept tail (or a convex combination of them) is at
    least as good for every prefix and every $x_0$.

    **Arguments:**

    - `pruning`: `"node"` (the default) or `"form"`: which dominance test removes tails
      (see `_prune`); both are exact, `"node"` removes more.
    - `rtol`: the relative tolerance of the dominance certificate.
    """

    pruning: str = eqx.field(static=True, default="node")
    rtol: float = 1e-9
    name: ClassVar[str] = "exact"

    def __check_init__(self):
        _check_pruning(self.pruning, self.rtol)

    def check(self, route: RouteProblem) -> None:
        pass

    def select(self, forms, C, alpha, x0hat):
        return prune(forms, node_frame(C, alpha, self.pruning), self.rtol)


class Beam(AbstractRouteMethod):
    """Pruned backward search keeping at most `width` tails after each node: a heuristic.

    After the exact pruning of [`stochplan_jax.Exact`][], the `width` tails with the
    smallest cost-to-go at the node's reference state ($x_0$ moved onto
    $\\{C_k x = \\alpha\\}$) are kept. With a width no smaller than the largest surviving
    group it is `Exact`.

    **Arguments:**

    - `width`: the beam's width $K \\ge 1$.
    - `pruning`, `rtol`: as for [`stochplan_jax.Exact`][].
    """

    width: int = eqx.field(static=True)
    pruning: str = eqx.field(static=True, default="node")
    rtol: float = 1e-9
    name: ClassVar[str] = "beam"

    def __check_init__(self):
        checked_count(self.width, "width", why=" for method 'beam'")
        _check_pruning(self.pruning, self.rtol)

    def check(self, route: RouteProblem) -> None:
        pass

    def select(self, forms, C, alpha, x0hat):
        kept = prune(forms, node_frame(C, alpha, self.pruning), self.rtol)
        if len(kept) <= self.width:
            return kept
        # the reference state: x0 moved onto the node's subspace {C x = alpha}
        x0 = x0hat[:-1]
        xhat = np.append(x0 + np.linalg.pinv(C) @ (alpha - C @ x0), 1.0)
        scores = np.einsum("a,rab,b->r", xhat, forms[kept], xhat)
        return np.sort(kept[np.argsort(scores, kind="stable")[: self.width]])


class DP(AbstractRouteMethod):
    """Dynamic programming over nodes, when every $C_k$ is square (a node is a full state).

    The best tail after a node then depends on the node alone: one tail is kept per node.
    """

    name: ClassVar[str] = "dp"

    def check(self, route: RouteProblem) -> None:
        for k, s in enumerate(route.stages):
            p, n = s.C.shape
            if p != n:
                raise ValueError(
                    f"method 'dp' needs every `C_k` square (a node is a full state); "
                    f"`stages[{k}].C` has shape {(p, n)}. Use `method=Exact()`."
                )

    def select(self, forms, C, alpha, x0hat):
        # a node is a full state: compare the tails' cost-to-go at it
        xhat = np.append(np.linalg.solve(C, alpha), 1.0)
        scores = np.einsum("a,rab,b->r", xhat, forms, xhat)
        return np.array([int(np.argmin(scores))])


class Brute(AbstractRouteMethod):
    """Every admissible node sequence solved by [`stochplan_jax.solve`][] (vmapped).

    The reference: exponential in the number of stages. Its result keeps the tails of
    stage 0 only (the complete sequences). The sequences are counted first: a route with
    more than `max_sequences` is refused before any is enumerated, with the count and
    the methods that scale ([`stochplan_jax.Exact`][] finds the same optimum).

    The one method for a route whose stages carry bounds: each sequence is solved with
    its bounds (the multipliers' search of `solve`, vmapped), and its value is
    `sp.solve(sp.sequence_problem(route, seq)).value`. A sequence whose search fails in
    the batch is solved again eagerly, where `solve` decides by the bound's floor (the
    smallest second moment any policy meeting the sequence's mean constraints reaches):
    one whose bound is below its floor is infeasible, left out of the minimum and listed
    in `result.infeasible` (each costs an eager solve, so a route with many infeasible
    sequences is slow); if none is feasible the search raises a `ValueError` naming a
    bound and its floor (with `throw=False`, `result.result` is
    `RESULTS.bounds_infeasible`).

    **Arguments:**

    - `max_sequences`: the most sequences to solve (a positive integer), or None for no
      limit. The default, $10^6$, takes minutes on two CPU cores.
    """

    max_sequences: int | None = eqx.field(static=True, default=10**6)
    name: ClassVar[str] = "brute"

    def __check_init__(self):
        checked_count(self.max_sequences, "max_sequences", none=True, why=" for method 'brute'")

    def check(self, route: RouteProblem) -> None:
        count, limit = route.count_sequences(), self.max_sequences
        if limit is not None and count > limit:
            raise ValueError(
                f"`method=Brute()`: the route has {count:,} admissible sequences, more than "
                f"`max_sequences` = {limit:,}; brute force solves every one. Use `Exact()` "
                "(the same optimum, by a pruned backward search) or `Beam(width)`, or pass "
                "`Brute(max_sequences=None)` to solve them all anyway."
            )

    def select(self, forms, C, alpha, x0hat):
        return np.arange(len(forms))  # every tail

    def search(self, route: RouteProblem, options: ODEOptions) -> "RouteResult":
        return _brute_force(route, options, self)


class RouteTails(eqx.Module):
    """The tails kept from one stage $k$ on, with their cost-to-go forms at $t_k$.

    **Fields:**

    - `nodes`: `(T, N - k)` candidate indices of stages $k..N-1$, one row per tail.
    - `forms`: $\\hat J_k$ of each tail, `(T, n+1, n+1)`: its cost-to-go from $x$ at
      $t_k$ is $\\hat x^T \\hat J_k \\hat x$.
    - `child`: for each tail, the row of its remainder (from stage $k+1$) in the next
      stage's tails; -1 on the last stage (and for brute force, which keeps stage 0 only).
    - `after`: for $k \\ge 1$, `after[j]` lists the tails (rows) that survived the
      pruning after candidate $j$ of stage $k-1$; for $k = 0$, one list (after $x_0$).
    """

    nodes: Int[Array, "T stages_left"]
    forms: Float[Array, "T n1 n1"]
    child: Int[Array, " T"]
    after: tuple[tuple[int, ...], ...] = eqx.field(static=True)


class RouteResult(eqx.Module):
    """The result of [`stochplan_jax.search_route`][].

    **Fields:**

    - `route`: the chosen candidate index per stage; `()` if no sequence solved (with
      `throw=False`).
    - `value`: its stagewise value $J_0(x_0; \\text{route})$, a 0-d numpy array (the
      search compares values on the host; `float(result.value)` for a number); NaN if
      no sequence solved.
    - `method`: the method object used: [`stochplan_jax.Exact`][],
      [`stochplan_jax.Beam`][], [`stochplan_jax.DP`][] or [`stochplan_jax.Brute`][].
    - `sequences_total`: the number of admissible node sequences.
    - `sequences_evaluated`: the number of complete sequences whose value at $x_0$ was
      computed.
    - `sweeps`: the number of single-stage backward sweeps (brute force: $N$ per sequence).
    - `tails_total`: per stage, the number of admissible tails from that stage.
    - `survivors`: per stage $k$, the number of tails from stage $k$ that were kept (and
      swept); for `Brute()` all of them.
    - `values`: the values at $x_0$ of the complete sequences evaluated
      (`tails[0].nodes` in the same order); NaN for a sequence that failed (with
      `throw=False`) or is infeasible.
    - `tails`: one [`stochplan_jax.RouteTails`][] per stage (for `Brute()`, stage 0 only).
      With bounds, a sequence's form is that of its penalised problem at its own
      multipliers, and its value is the dual value, not $\\hat x_0^T \\hat J_0 \\hat x_0$.
    - `result`: a [`stochplan_jax.RESULTS`][] code: successful, or (with `throw=False`)
      the cause of the first sweep that failed, `RESULTS.non_finite` for a value
      that overflowed, or `RESULTS.bounds_infeasible` where no sequence meets the bounds.
    - `bounds`: for a route with bounds, the chosen sequence's
      [`stochplan_jax.BoundsReport`][] (the `plan.bounds` of `sp.solve` on
      `sp.sequence_problem(route, result.route)`, which gives its plan too); None
      without bounds or without a route.
    - `infeasible`: the sequences left out because a bound is below its floor (a route
      with bounds only; `()` otherwise).
    """

    route: tuple[int, ...] = eqx.field(static=True)
    value: Float[np.ndarray, ""]
    method: AbstractRouteMethod
    sequences_total: int = eqx.field(static=True)
    sequences_evaluated: int = eqx.field(static=True)
    sweeps: int = eqx.field(static=True)
    tails_total: tuple[int, ...] = eqx.field(static=True)
    survivors: tuple[int, ...] = eqx.field(static=True)
    values: Float[Array, " S"]
    tails: tuple[RouteTails, ...]
    result: RESULTS
    bounds: BoundsReport | None = None
    infeasible: tuple[tuple[int, ...], ...] = eqx.field(static=True, default=())


@raises_solve_error
def search_route(
    route: RouteProblem,
    *,
    method: AbstractRouteMethod = Exact(),
    solver: dfx.AbstractSolver = ODEOptions.solver,
    stepsize_controller: dfx.AbstractStepSizeController = ODEOptions.stepsize_controller,
    adjoint: dfx.AbstractAdjoint = ODEOptions.adjoint,
    dt0: float | None = ODEOptions.dt0,
    max_steps: int | None = ODEOptions.max_steps,
    throw: bool = ODEOptions.throw,
) -> RouteResult:
    """Find the node sequence minimising the stagewise value from $x_0$.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `method`: [`stochplan_jax.Exact`][]`()` (pruned backward search, the default),
      [`stochplan_jax.Brute`][]`()` (enumerate and solve every sequence),
      [`stochplan_jax.DP`][]`()` (dynamic programming over nodes, for square $C_k$ only)
      or [`stochplan_jax.Beam`][]`(width)` (pruned search keeping at most `width` tails
      after each node). `Exact` and `Beam` carry the `pruning` test and its `rtol`.
    - `solver`, `stepsize_controller`, `adjoint`, `dt0`, `max_steps`: passed to
      `diffrax.diffeqsolve` for every stage's sweep, as [`stochplan_jax.solve`][]
      passes them (the same names and defaults, so that values agree with `solve` on
      the sequence problems; `dt0` is in $t$, a `ConstantStepSize` needs it). The
      search runs on the host and is not differentiated, so the adjoint changes how
      diffrax runs its loop, not the values.
    - `throw`: raise a `ValueError` naming the stage and candidate when a sweep fails (a
      singular Gramian, a failed ODE solve, a value that overflows). With False the
      failure is reported in `result.result` instead: the tails whose sweep failed are
      left out of the search (every sequence through one fails too), so `route` and
      `value` are the best over the sequences that solved (`()` and NaN if none did).

    There is no `dense`: the search keeps each tail's cost-to-go form alone.

    A route whose stages carry bounds is searched by `Brute()` only (the other methods
    refuse it with a `ValueError`): the bounds' multipliers couple a sequence's stages,
    so its tails have no cost-to-go forms to compare. Its infeasible sequences (a bound
    below its floor) are left out and listed in `result.infeasible`; `result.bounds`
    reports the chosen sequence's bounds.

    **Returns:**

    A [`stochplan_jax.RouteResult`][]. Among sequences of equal value (to rounding) the
    one found first is returned: ties may be broken differently by different methods.
    """
    check_route(route)
    if not isinstance(method, AbstractRouteMethod):
        raise ValueError(
            "`method` must be one of `stochplan_jax.Exact()`, `Brute()`, `DP()` or "
            f"`Beam(width)`; got {method!r}."
        )
    options = route_options(route, solver, stepsize_controller, adjoint, dt0, max_steps, throw)
    method.check(route)
    return method.search(route, options)


def tails_total(route: RouteProblem) -> tuple[int, ...]:
    """The number of admissible tails from each stage."""
    counts = [np.ones(route.stages[-1].n_candidates, dtype=object)]
    for k in reversed(range(len(route.stages) - 1)):
        nxt = counts[0]
        counts.insert(
            0,
            np.array(
                [
                    sum(nxt[i] for i in route.successors(k, j))
                    for j in range(route.stages[k].n_candidates)
                ],
                dtype=object,
            ),
        )
    return tuple(int(sum(c)) for c in counts)


# -- brute force ---------------------------------------------------------------------------


def _where(problem):
    # a route's penalties follow their constraints, so the targets are all there is to set
    return tuple(s.constraint.alpha for s in problem.stages)


@filter_jit
def _brute_chunk(problem, values, options: ODEOptions):
    def one(v):
        plan = solve(eqx.tree_at(_where, problem, v), **solve_arguments(options, dense=False))
        return plan.value, plan.stages[0].Jhat, plan.result, plan.bounds

    return jax.vmap(one)(values)


def _solve_all(route, seqs, options):
    """Every sequence of `seqs` solved, in vmapped chunks of one padded size: the
    values, the forms at $t_0$, the result codes and the bounds' reports (None without
    bounds), one row per sequence."""
    problem0 = _problem_of(route, seqs[0])
    chunk = padded_size(min(len(seqs), 256))
    parts = []
    for start in range(0, len(seqs), chunk):
        block = seqs[start : start + chunk]
        padded = np.concatenate([block, np.repeat(block[-1:], chunk - len(block), axis=0)])
        alphas = [np.asarray(s.candidates)[padded[:, k]] for k, s in enumerate(route.stages)]
        out = _brute_chunk(problem0, tuple(jnp.asarray(a) for a in alphas), flagging(options))
        parts.append(_rows(out, slice(len(block))))
    values, forms, codes, reports = jax.tree.map(lambda *c: jnp.concatenate(c), *parts)
    return np.array(values), np.array(forms), codes, reports  # copies: rows are set


def _solved_again(route, seqs, codes, options) -> dict:
    """The sequences whose bounds' search failed in the batch (its multipliers past
    their cap, or not converged), each solved again eagerly, where `solve` decides by the
    bound's floor whether it can be met: `{row: plan}`."""
    failed = (codes == RESULTS.bounds_infeasible) | (codes == RESULTS.bounds_not_converged)
    arguments = solve_arguments(flagging(options), dense=False)
    return {
        int(i): solve(_problem_of(route, seqs[i]), **arguments)
        for i in np.flatnonzero(np.asarray(failed))
    }


def _brute_force(route, options, method: "Brute") -> RouteResult:
    seqs = sequence_batches(route)
    values, forms, codes, reports = _solve_all(route, seqs, options)
    again = _solved_again(route, seqs, codes, options) if route.has_bounds else {}
    failed = np.array(codes != RESULTS.successful)  # a copy: rows are set
    infeasible = np.zeros(len(seqs), bool)
    for i, plan in again.items():
        infeasible[i] = bool(plan.result == RESULTS.bounds_infeasible)
        failed[i] = bool(plan.result != RESULTS.successful) and not infeasible[i]
        values[i], forms[i] = float(plan.value), np.asarray(plan.stages[0].Jhat)
    result = RESULTS.successful
    if failed.any():  # the first failure, as the backward search reports it
        first = int(np.flatnonzero(failed)[0])
        result = again[first].result if first in again else _rows(codes, first)
        if options.throw:
            raise ValueError(_sequence_failed(seqs[first], result))
        values = np.where(failed, np.nan, values)  # no plausible number
    values = np.where(infeasible, np.nan, values)
    best, result = _best(values, seqs, result, options.throw, infeasible)
    if best is None and infeasible.all():
        if options.throw:
            raise ValueError(_none_feasible(route, seqs, options))
        result = RESULTS.bounds_infeasible
    report = None
    if best is not None and reports is not None:
        report = again[best].bounds if best in again else _rows(reports, best)
    N = len(route.stages)
    return RouteResult(
        route=() if best is None else tuple(int(j) for j in seqs[best]),
        value=np.asarray(np.nan if best is None else values[best]),
        method=method,
        sequences_total=len(seqs),
        sequences_evaluated=len(seqs),
        sweeps=N * len(seqs),
        tails_total=tails_total(route),
        survivors=tails_total(route),
        values=jnp.asarray(values),
        tails=(
            RouteTails(
                jnp.asarray(seqs),
                jnp.asarray(forms),
                -jnp.ones(len(seqs), dtype=int),
                (tuple(range(len(seqs))),),
            ),
        ),
        result=result,
        bounds=report,
        infeasible=tuple(tuple(int(j) for j in seqs[i]) for i in np.flatnonzero(infeasible)),
    )


def _problem_of(route, seq):
    stages = tuple(
        with_target(s.template, s.candidates[j]) for s, j in zip(route.stages, seq, strict=True)
    )
    return Problem(route.x0, route.t0, stages)


def _rows(batch, i: int | slice):
    """Row (or rows) `i` of a batch: of result codes, or any pytree of batched arrays."""
    return jax.tree.map(lambda c: c[i], batch)


def _sequence_failed(seq, code: RESULTS) -> str:
    seq = list(map(int, seq))
    if bool(code == RESULTS.bounds_not_converged):
        return (
            f"the bounds' multiplier search of node sequence {seq} failed: {RESULTS[code]} "
            f"`sp.solve(sp.sequence_problem(route, {seq}))` gives the numbers. Pass "
            "`throw=False` to get `result.result` instead of this error."
        )
    return (
        f"the sweep of node sequence {seq} failed: {RESULTS[code]} Pass "
        "`throw=False` to get `result.result` instead of this error."
    )


# the eager solve's last sentence, which the route's own replaces
_PLAN_RESULT = " Pass `throw=False` to get `plan.result` instead of this error."


def _none_feasible(route, seqs, options) -> str:
    """The error of a route none of whose sequences meets its bounds: the first
    sequence's, from its eager solve (the bound and its floor)."""
    seq = list(map(int, seqs[0]))
    try:
        solve(_problem_of(route, seqs[0]), **solve_arguments(options, dense=False))
        why = ""  # not reached: the sequence's bounds were found infeasible
    except ValueError as e:
        why = f" For sequence {seq}: {str(e).removesuffix(_PLAN_RESULT)}"
    return (
        f"`method=Brute()`: no admissible node sequence meets the route's bounds: each of "
        f"the {len(seqs)} has a bound below its floor (the smallest second moment any "
        f"policy meeting the sequence's mean constraints reaches).{why} Pass "
        "`throw=False` to get `result.result` instead of this error."
    )


def _best(values, seqs, result: RESULTS, throw: bool, skipped=None) -> tuple[int | None, RESULTS]:
    """The row of the least finite value (None if there is none), and the result code:
    with `throw`, a non-finite value raises; without, it is `RESULTS.non_finite` (after
    an earlier failure, that failure's code). Rows in `skipped` (infeasible sequences,
    NaN) are passed over."""
    finite = np.isfinite(values)
    counted = finite if skipped is None else finite | skipped
    if not counted.all() and bool(result == RESULTS.successful):
        # the sweeps succeeded, but a value at x0 overflowed
        if throw:
            seq = list(map(int, seqs[np.flatnonzero(~counted)[0]]))
            raise ValueError(
                f"the value of node sequence {seq} from x0 came out infinite or NaN, from "
                f"finite forms: {RESULTS[RESULTS.non_finite]} Pass `throw=False` to get "
                "`result.result` instead of this error."
            )
        result = RESULTS.non_finite
    if not finite.any():
        return None, result
    rows = np.flatnonzero(finite)
    return int(rows[np.argmin(values[rows])]), result


# -- backward search (exact, dp, beam) -----------------------------------------------------


def _refuse_bounds(route, method) -> None:
    """Refuse a route with bounds: the backward search has no exact forms to compare."""
    if not route.has_bounds:
        return
    where = ", ".join(f"stages[{k}].bounds" for k, s in enumerate(route.stages) if s.bounds)
    raise ValueError(
        f"`method={method!r}` cannot search a route whose stages carry "
        f"bounds ({where}): the backward search compares and prunes tails by their "
        "cost-to-go, a quadratic form per tail, but a bound's multiplier, which the "
        "bounded solve finds for the whole sequence, couples its stages, so a tail has no "
        "cost-to-go of its own and the comparison would not be exact. Use "
        "`method=Brute()`, which solves every admissible sequence with its bounds."
    )


def _backward(route, method, options) -> RouteResult:
    _refuse_bounds(route, method)
    N, n = len(route.stages), route.n
    starts = [route.t0] + [s.t1 for s in route.stages[:-1]]
    x0hat = np.asarray(hat(route.x0))
    # the tails after the last stage: one empty tail with zero cost-to-go
    nodes = np.zeros((1, 0), dtype=np.int64)
    forms = np.zeros((1, n + 1, n + 1))
    tails: list[RouteTails] = []
    survivors, sweeps = [], 0
    result = RESULTS.successful
    for k in reversed(range(N)):
        stage = route.stages[k]
        alphas = np.asarray(stage.candidates)
        C = np.asarray(stage.C)
        # the tails from stage k+1 valid (and kept) after each candidate j of stage k
        after = []
        for j in range(stage.n_candidates):
            valid = _valid_after(route, k, j, nodes)
            after.append(
                tuple(int(i) for i in _select(forms[valid], C, alphas[j], valid, method, x0hat))
            )
        if k + 1 < N:
            tails[0] = _with_after(tails[0], tuple(after))
        pairs = [(j, i) for j in range(stage.n_candidates) for i in after[j]]
        sweeps += len(pairs)
        if pairs:
            forms, failed, codes = stage_forms(
                stage.template,
                starts[k],
                alphas[[j for j, _ in pairs]],
                forms[[i for _, i in pairs]],
                options,
            )
        else:  # throw=False, and every tail after this stage failed
            forms, failed = np.zeros((0, n + 1, n + 1)), np.zeros(0, bool)
        if np.any(failed):
            row = int(np.flatnonzero(failed)[0])
            j, i = pairs[row]
            code = _rows(codes, row)
            if options.throw:
                raise ValueError(
                    f"`stages[{k}]` candidate {j}: the stage's sweep failed (a singular "
                    f"Gramian W(t_{k}) or a failed ODE solve), with the tail "
                    f"{list(map(int, nodes[i]))} after it. Likely causes: the output C "
                    "cannot be steered over the stage, or the stage is too short for the "
                    f"tolerances. The sweep reported: {RESULTS[code]} Pass `throw=False` "
                    "to get `result.result` instead of this error."
                )
            if bool(result == RESULTS.successful):
                result = code
            # every sequence through a failed tail fails: search the others
            pairs = [pair for pair, bad in zip(pairs, failed, strict=True) if not bad]
            forms = forms[~failed]
        nodes = np.array([(j, *nodes[i]) for j, i in pairs], dtype=np.int64).reshape(
            len(pairs), N - k
        )
        child = np.array([i if k + 1 < N else -1 for _, i in pairs], dtype=np.int64)
        tails.insert(0, RouteTails(jnp.asarray(nodes), jnp.asarray(forms), jnp.asarray(child), ()))
        survivors.insert(0, len(pairs))
    values = np.einsum("a,rab,b->r", x0hat, forms, x0hat)
    tails[0] = _with_after(tails[0], (tuple(range(len(nodes))),))
    best, result = _best(values, nodes, result, options.throw)
    return RouteResult(
        route=() if best is None else tuple(int(j) for j in nodes[best]),
        value=np.asarray(np.nan if best is None else values[best]),
        method=method,
        sequences_total=route.count_sequences(),
        sequences_evaluated=len(nodes),
        sweeps=sweeps,
        tails_total=tails_total(route),
        survivors=tuple(survivors),
        values=jnp.asarray(values),
        tails=tuple(tails),
        result=result,
    )


def _with_after(tails: RouteTails, after) -> RouteTails:
    return RouteTails(tails.nodes, tails.forms, tails.child, after)


def _valid_after(route, k, j, nodes) -> np.ndarray:
    """The rows of `nodes` (tails from stage k+1) whose first node may follow (k, j)."""
    if k + 1 == len(route.stages):
        return np.arange(1)
    succ = np.asarray(route.successors(k, j))
    return np.flatnonzero(np.isin(nodes[:, 0], succ))


def _select(forms, C, alpha, valid, method, x0hat) -> np.ndarray:
    """The tails kept after one candidate: indices into the stage's tails."""
    if len(valid) <= 1:
        return valid
    kept = np.asarray(method.select(forms, C, alpha, x0hat), dtype=np.int64)
    if kept.ndim != 1 or not len(kept) or kept.min() < 0 or kept.max() >= len(forms):
        raise ValueError(
            f"`method={type(method).__name__}(...)`: its `select` must return the indices "
            f"of at least one of the {len(forms)} tails; got {kept.tolist()}."
        )
    return valid[np.unique(kept)]
