"""Route problems: a layered graph of candidate waypoint targets (the paper's Sec. 5).

Stage $k$ ends at $t_{k+1}$ with the constraint $E\\{C_k X(t_{k+1}) \\mid X(t_k)\\} =
\\alpha_{k,j}$ for one candidate $j$ chosen from `candidates[k]`; the choice at stage $k$
restricts the candidates at stage $k+1$ to its successors. A node sequence
$(j_0, \\ldots, j_{N-1})$ turns the route problem into an ordinary stagewise
[`stochplan_jax.Problem`][] ([`sequence_problem`][]), whose value
$J_0(x_0; j_0, \\ldots, j_{N-1})$ the route search minimises. A stage may carry bounds
(second-moment bounds, chance constraints), the same for every candidate: a sequence's
value is then that of [`stochplan_jax.solve`][] with its bounds.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._bounds import AnyBound, needs_pinned_mean, pinned_mean_failure
from .._checks import as_index
from .._custom_types import (
    COEFFICIENTS,
    ArrayLike,
    CoefficientLike,
    Scalar,
    as_float_array,
    is_concrete,
)
from .._precision import common_dtype, promoted
from .._problem import Constraint, Penalty, Problem, Stage, checked_stages


def _candidate_array(candidates, p: int) -> np.ndarray:
    """The candidates as a `(J, p)` float array, or an error naming the bad candidate."""
    if isinstance(candidates, (jnp.ndarray, np.ndarray)):
        candidates = np.asarray(candidates).tolist()
    if not isinstance(candidates, (list, tuple)) or len(candidates) == 0:
        raise ValueError(
            f"`candidates` must be a non-empty list of targets of length p = {p}; "
            f"got {candidates!r}."
        )
    rows = []
    for j, alpha in enumerate(candidates):
        a = np.asarray(as_float_array(alpha, f"candidates[{j}]"))
        if a.shape != (p,):
            raise ValueError(
                f"`candidates[{j}]` must have shape (p,) = ({p},) to match `C` (the "
                f"constraint has {p} row{'s' if p != 1 else ''}); got shape {a.shape}."
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"`candidates[{j}]` must be finite; got {a.tolist()}.")
        rows.append(a)
    return np.stack(rows)


class RouteStage(eqx.Module):
    """One stage of a route problem: dynamics, cost, `C_k` and its candidate targets.

    Everything after `B` is keyword-only, `C` and `candidates` required:
    `RouteStage(t1, A, B, C=C, candidates=targets, G=G)`.

    **Arguments:**

    - `t1`: the stage's end time $t_{k+1}$ (the waypoint's time).
    - `A`, `B`, and the keywords `c`, `G`, `H`, `G0`, `Q`, `S`, `R`, `q`, `r`, `rho`: as
      for [`stochplan_jax.Stage`][], which takes them as they are given.
    - `C`: the constrained output at the waypoint, `(p, n)`, of full row rank.
    - `candidates`: the candidate targets $\\alpha_{k,j}$, a list of `J` vectors of
      length `p` (or a `(J, p)` array).
    - `successors`: for each candidate of this stage, the indices of the candidates of
      the next stage that may follow it; None: all of them. Ignored (must be None) on
      the last stage.
    - `weight`: an optional variance-penalty weight $w_k \\ge 0$: the stage then adds
      $w_k |C_k X(t_{k+1}) - \\alpha_{k,j}|^2$. None: no penalty.
    - `bounds`: bounds at `t1`, as for [`stochplan_jax.Stage`][]: a
      [`stochplan_jax.SecondMomentBound`][] or a [`stochplan_jax.ChanceConstraint`][],
      or a tuple of them (default none). Each bound's `C` and `beta` are its own, the
      same whichever candidate the stage targets: a bound on a region of the state at
      `t1`, not on the distance to the target (that is `weight`'s). A Cantelli bound,
      which bounds a variance, needs every candidate's target to fix its output's mean
      at its `beta`. Only [`stochplan_jax.Brute`][]`()` searches a route with bounds
      (see [`stochplan_jax.search_route`][]).
    """

    template: Stage
    candidates: Float[Array, "J p"]
    successors: tuple[tuple[int, ...], ...] | None = eqx.field(static=True)

    def __init__(
        self,
        t1: ArrayLike,
        A: CoefficientLike,
        B: CoefficientLike,
        *,
        C: ArrayLike,
        candidates,
        successors=None,
        weight: ArrayLike | None = None,
        bounds: AnyBound | tuple[AnyBound, ...] | None = None,
        **coefficients: CoefficientLike | None,
    ):
        # the coefficients are `Stage`'s keywords, passed on as they are
        unknown = [k for k in coefficients if k not in COEFFICIENTS]
        if unknown:
            raise ValueError(
                f"`{unknown[0]}` is not an argument of RouteStage: it takes `C`, "
                "`candidates`, `successors`, `weight`, `bounds` and the coefficients of a "
                f"Stage ({', '.join(f'`{k}`' for k in COEFFICIENTS[2:])}) as keywords."
            )
        C = as_float_array(C, "C")
        if C.ndim != 2 or C.shape[0] == 0:
            raise ValueError(f"`C` must be a (p, n) matrix with p >= 1; got shape {C.shape}.")
        alphas = _candidate_array(candidates, C.shape[0])
        constraint = Constraint(C, alphas[0])
        penalty = None if weight is None else Penalty(weight)
        if penalty is not None and penalty.weight.ndim != 0:
            raise ValueError(
                f"`weight` must be a scalar (a route's penalty is w |C X - alpha|^2); got "
                f"shape {penalty.weight.shape}."
            )
        self.template = Stage(
            t1, A, B, **coefficients, constraint=constraint, penalty=penalty, bounds=bounds
        )
        _check_pinned_means(self.template.bounds, C, alphas)
        self.candidates = jnp.asarray(alphas)
        self.successors = None if successors is None else _successor_lists(successors, len(alphas))

    @property
    def C(self) -> Float[Array, "p n"]:
        """The constrained output $C_k$."""
        return self.template.constraint.C

    @property
    def bounds(self) -> tuple[AnyBound, ...]:
        """The stage's bounds at `t1` (empty without bounds), the same for every candidate."""
        return self.template.bounds

    @property
    def n_candidates(self) -> int:
        """The number of candidates `J`."""
        return self.candidates.shape[0]

    @property
    def t1(self) -> Scalar:
        """The stage's end time."""
        return self.template.t1

    def stage(self, j) -> Stage:
        """The ordinary [`stochplan_jax.Stage`][] with target `candidates[j]`.

        `j` may be traced: the target is gathered, so this vmaps over node choices.
        """
        if is_concrete(j):
            j = _index(j, self.n_candidates, "j", "a candidate index")
        return with_target(self.template, self.candidates[j])


def _check_pinned_means(bounds, C, alphas: np.ndarray) -> None:
    """Refuse a Cantelli bound whose output's mean some candidate's target does not fix
    at its `beta` (the stage's constraint is checked for candidate 0 alone otherwise)."""
    for i, bound in enumerate(bounds):
        if not needs_pinned_mean(bound) or not all(map(is_concrete, jax.tree.leaves(bound))):
            continue  # a traced bound is checked by `solve`, naming the stage
        for j, alpha in enumerate(alphas):
            if bool(pinned_mean_failure(bound, Constraint(C, alpha))):
                raise ValueError(
                    f"`bounds[{i}]` is a ChanceConstraint with bound='cantelli', which bounds "
                    "a variance: it needs the mean of C X(t1) fixed at its `beta` by the "
                    "target of every candidate (C a combination of the rows of the stage's "
                    "`C`, beta the same combination of the target), and `candidates"
                    f"[{j}]` = {alpha.tolist()} does not fix it. A bound's `C` and `beta` "
                    "are the same for every candidate: use bound='markov' (a second moment "
                    "about `beta`), or give the candidates one value in that combination."
                )


def check_route(route) -> "RouteProblem":
    """`route`, if it is a [`RouteProblem`][], else a `ValueError` naming it."""
    if not isinstance(route, RouteProblem):
        raise ValueError(
            "`route` must be a stochplan_jax.RouteProblem (e.g. "
            f"`sp.examples.robot_route()`); got {type(route).__name__}."
        )
    return route


def _index(i, count: int, name: str, what: str) -> int:
    """`i` as an `int` in `0..count - 1` (a negative or too large index would pick another
    candidate without a word), else a `ValueError` naming `name`."""
    index = as_index(i)
    if index is None or not 0 <= index < count:
        raise ValueError(f"`{name}` must be {what} in 0..{count - 1}; got {i!r}.")
    return index


def with_target(stage: Stage, alpha: Float[Array, " p"]) -> Stage:
    """`stage` with its constraint's target set to `alpha` (its variance penalty, which
    follows the constraint, moves with it)."""
    return eqx.tree_at(lambda s: s.constraint.alpha, stage, alpha)


def _successor_lists(successors, J: int) -> tuple[tuple[int, ...], ...]:
    if not isinstance(successors, (list, tuple)) or len(successors) != J:
        raise ValueError(
            f"`successors` must be a list with one list of indices per candidate "
            f"({J} of them); got {successors!r}."
        )
    out = []
    for j, succ in enumerate(successors):
        if not isinstance(succ, (list, tuple)) or not all(
            isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in succ
        ):
            raise ValueError(
                f"`successors[{j}]` (of candidate {j}) must be a list of integer indices; "
                f"got {succ!r}."
            )
        out.append(tuple(sorted(set(int(i) for i in succ))))
    return tuple(out)


class RouteProblem(eqx.Module):
    """A route problem: an initial state and a layered graph of candidate waypoints.

    **Arguments:**

    - `x0`: the initial state, `(n,)` (the paper's fixed initial node).
    - `t0`: the initial time.
    - `stages`: a tuple of [`stochplan_jax.RouteStage`][], with increasing end times.
      Every candidate must reach the last stage through successor lists; the last stage
      may have one candidate (a fixed end node) or several.
    """

    x0: Float[Array, " n"]
    t0: Scalar
    stages: tuple[RouteStage, ...]

    def __init__(self, x0: ArrayLike, t0: ArrayLike, stages):
        stages = checked_stages(stages, RouteStage)
        # the ordinary problem checks x0, t0, the times and the dimensions; its dtype
        # and the candidates' give the route's one floating dtype
        checked = Problem(x0, t0, tuple(s.template for s in stages))
        dtype = common_dtype((checked.x0, [s.candidates for s in stages]))
        self.x0, self.t0, self.stages = promoted(
            (as_float_array(x0, "x0"), as_float_array(t0, "t0"), stages), dtype
        )
        _check_graph(self.stages)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.x0.shape[0]

    @property
    def has_bounds(self) -> bool:
        """Whether a stage carries bounds (then only `Brute()` searches the route)."""
        return any(s.bounds for s in self.stages)

    @property
    def sizes(self) -> tuple[int, ...]:
        """The number of candidates per stage."""
        return tuple(s.n_candidates for s in self.stages)

    def successors(self, k: int, j: int) -> tuple[int, ...]:
        """The candidates of stage `k + 1` that may follow candidate `j` of stage `k`."""
        k = _index(k, len(self.stages) - 1, "k", "a stage index with a next stage")
        j = _index(j, self.stages[k].n_candidates, "j", f"a candidate index of stage {k}")
        succ = self.stages[k].successors
        if succ is None:
            return tuple(range(self.stages[k + 1].n_candidates))
        return succ[j]

    def sequences(self) -> list[tuple[int, ...]]:
        """Every admissible node sequence, in lexicographic order (small graphs only)."""
        seqs = [(j,) for j in range(self.stages[0].n_candidates)]
        for k in range(len(self.stages) - 1):
            seqs = [s + (i,) for s in seqs for i in self.successors(k, s[-1])]
        return seqs

    def count_sequences(self) -> int:
        """The number of admissible node sequences (by counting, without enumerating)."""
        counts = np.ones(self.stages[-1].n_candidates, dtype=object)
        for k in reversed(range(len(self.stages) - 1)):
            J = self.stages[k].n_candidates
            counts = np.array([sum(counts[i] for i in self.successors(k, j)) for j in range(J)])
        return int(sum(counts))


def _check_graph(stages) -> None:
    """Successor indices in range, and every candidate reaching the last stage."""
    last = len(stages) - 1
    if stages[last].successors is not None:
        raise ValueError(
            f"`stages[{last}].successors` must be None: the last stage has no next stage; "
            f"got {stages[last].successors!r}."
        )
    for k in range(last):
        succ, J_next = stages[k].successors, stages[k + 1].n_candidates
        for j, lst in enumerate(succ or ()):
            bad = [i for i in lst if not 0 <= i < J_next]
            if bad:
                raise ValueError(
                    f"`stages[{k}].successors[{j}]` (candidate {j} of stage {k}) must index "
                    f"the {J_next} candidates of stages[{k + 1}] (0..{J_next - 1}); got {bad[0]}."
                )
    alive = [True] * stages[last].n_candidates
    for k in reversed(range(last)):
        succ = stages[k].successors
        lists = succ if succ is not None else [range(len(alive))] * stages[k].n_candidates
        now = [any(alive[i] for i in lst) for lst in lists]
        for j, ok in enumerate(now):
            if not ok:
                why = (
                    "has no successors"
                    if not lists[j]
                    else (
                        f"has successors {list(lists[j])} in stages[{k + 1}], none of "
                        "which reaches the last stage"
                    )
                )
                raise ValueError(
                    f"`stages[{k}]` candidate {j}: no route from it reaches the last stage "
                    f"(stages[{last}]); it {why}. Remove the candidate or give it a successor."
                )
        alive = now


def sequence_problem(route: RouteProblem, sequence) -> Problem:
    """The ordinary stagewise problem of one node sequence.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `sequence`: one candidate index per stage, `(j_0, ..., j_{N-1})`; it must follow
      the successor lists.

    **Returns:**

    The [`stochplan_jax.Problem`][] whose stage $k$ constrains
    $E\\{C_k X(t_{k+1}) \\mid X(t_k)\\} = \\alpha_{k, j_k}$, with the route stage's
    penalty and bounds.
    """
    sequence = check_sequence(route, sequence)
    stages = tuple(s.stage(j) for s, j in zip(route.stages, sequence, strict=True))
    return Problem(route.x0, route.t0, stages)


def check_sequence(route: RouteProblem, sequence) -> tuple[int, ...]:
    """Check that `sequence` is an admissible node sequence of `route`; return it as ints."""
    check_route(route)
    try:
        if isinstance(sequence, str | bytes) or getattr(sequence, "ndim", 1) != 1:
            raise TypeError
        items = list(sequence)  # any iterable of indices, a generator too
    except (TypeError, ValueError):
        raise ValueError(
            f"`sequence` must be a list of candidate indices, one per stage; got {sequence!r}."
        ) from None
    seq = tuple(as_index(j) for j in items)
    for k, (j, index) in enumerate(zip(items, seq, strict=True)):
        if index is None:
            raise ValueError(f"`sequence[{k}]` must be an integer candidate index; got {j!r}.")
    if len(seq) != len(route.stages):
        raise ValueError(
            f"`sequence` must have one candidate index per stage ({len(route.stages)}); "
            f"got {len(seq)}."
        )
    for k, j in enumerate(seq):
        J = route.stages[k].n_candidates
        if not 0 <= j < J:
            raise ValueError(
                f"`sequence[{k}]` must be a candidate of stage {k} in 0..{J - 1}; got {j}."
            )
        if k > 0 and j not in route.successors(k - 1, seq[k - 1]):
            raise ValueError(
                f"`sequence[{k}]` = {j} is not a successor of candidate {seq[k - 1]} of stage "
                f"{k - 1} (its successors: {list(route.successors(k - 1, seq[k - 1]))})."
            )
    return seq


def sequence_batches(route: RouteProblem):
    """All admissible sequences as an int array `(S, N)` (for brute-force enumeration)."""
    seqs = route.sequences()
    return np.array(seqs, dtype=np.int64).reshape(len(seqs), len(route.stages))
