"""The backward sweep of Prop. 2.3 (augmented form (2.7), corrected per the notes)."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._augmented import coefficient_source, hat, hat_output
from ._checks import check_type, checked_grid, convexity_failures
from ._custom_types import ArrayLike, Scalar, check_precision, is_concrete, is_function
from ._dense_buffer import buffer_report, buffer_steps, may_fill, sized_solve
from ._errors import SolveError, raises_solve_error
from ._jit import filter_jit, inside_a_transform
from ._ode_options import ODEOptions, step_checkpointed
from ._plan_grid import stage_grid, stage_times
from ._precision import check_one_dtype, check_tolerances
from ._problem import Problem, Stage, check_problem_shapes, constraint_rows, penalty_form
from ._runs import SHORT_RUN, Stacked, stack_before_the_program, unstack
from ._runs import runs as _runs
from ._runs import scan_trees as _scan_trees
from ._runs import starts_segment as _starts_segment
from ._sampled import stage_knots, with_knots
from ._small_products import matmul as mm
from ._solution import (
    RESULTS,
    Plan,
    StageSolution,
    classify_failure,
    pack_riccati,
    unpack_riccati,
    unscaled,
)
from ._value_checks import concrete_violations, violations

# The scaled Gramian D W D has eigenvalues in (0, p]; below this it is treated as
# singular. An exactly singular W comes out at the integration tolerance (~1e-12) or
# below; a genuinely steerable output is many orders of magnitude above.
_GRAMIAN_RCOND = 1e-9


def _riccati_rhs(s: Scalar, y: Float[Array, " size"], args: tuple) -> Float[Array, " size"]:
    """$d/ds$ of the packed $(\\hat P, \\hat N, W)$ on one stage (run backward in time).

    The stage $[t_k, t_{k+1}]$ is mapped onto $s \\in [0, 1]$, $t = t_k + s\\,L$,
    $L = t_{k+1} - t_k$, so the right-hand side is $L$ times the one in $t$. The times then
    enter through `args` only, and every diffrax adjoint (BacksolveAdjoint included, which
    does not differentiate the integration limits) gives gradients with respect to them.
    """
    source, n1, p, t_start, length = args
    rate = _riccati_rate(t_start + s * length, y, source, n1, p)
    return length * rate


def _riccati_rate(t, y, source, n1: int, p: int) -> Float[Array, " size"]:
    """$d/dt$ of the packed $(\\hat P, \\hat N, W)$ at time `t`."""
    c = source(t)
    Ph, Nh, _, _ = unpack_riccati(y, n1, p)
    # the Ito term tr(sigma^T P sigma): Pi-hat, Gamma-hat and M^{-1} = (R + Lambda(P))^{-1}
    ito = c.ito_terms(Ph[:-1, :-1])
    PB_S, K = c.feedback_gain(Ph, ito)
    # dP = -(A^T P + P A + Q + Pi(P) - (PB + S) K), written as -(D + D^T): symmetric by
    # construction, and one product fewer
    D = mm(Ph, c.Ahat) + 0.5 * (c.Qhat + ito.Pi - mm(PB_S, K))
    dP = -(D + D.T)
    if Nh is None:
        return dP.ravel()
    BN, L = c.multiplier_gain(Nh, ito)
    dN = mm(K.T, BN) - mm(c.Ahat.T, Nh)  # -(Ahat - Bhat K)^T Nhat
    dW = -0.5 * (mm(BN.T, L) + mm(L.T, BN))
    # the scale of W: what W_ii would grow by if N_i lay in the range of B
    dV = -jnp.sum(Nh[:-1] ** 2, axis=0) * jnp.sum(c.Bhat * mm(c.Bhat, ito.Minv))
    return pack_riccati(dP, dN, dW, dV)


# M(P) = R + Lambda(P) counts as positive definite while its smallest eigenvalue exceeds
# this fraction of the size of its two terms, |R| + |Lambda(P)| (they may cancel): the
# event that stops the sweep
_WEIGHT_RCOND = 1e-10
# a sweep that failed (max_steps: the gain M^{-1}(...) grows without bound as M(P(t))
# approaches singularity, and the steps shrink to rounding) with M(P) this close to
# singular where it stopped has lost the control weight's definiteness
_WEIGHT_RCOND_AT_FAILURE = 1e-6


def _weight_margin(s: Scalar, y: Float[Array, " size"], args: tuple) -> Scalar:
    """The smallest eigenvalue of $M(P) = R + \\Lambda(P)$ over $|R| + |\\Lambda(P)|$ at `s`.

    NaN-free: a non-finite $M$ gives $-\\infty$.
    """
    source, n1, p, t_start, length = args
    c = source(t_start + s * length)
    # a yes/no test: keep eigvalsh's derivative (undefined at repeated eigenvalues) out
    Ph = unpack_riccati(y, n1, p)[0]
    R, M = jax.lax.stop_gradient((c.R, c.control_weight(Ph[:-1, :-1])))
    scale = jnp.linalg.norm(R) + jnp.linalg.norm(M - R)
    finite = jnp.all(jnp.isfinite(M))
    eig = jnp.linalg.eigvalsh(jnp.where(finite, M, jnp.eye(M.shape[0], dtype=M.dtype)))
    margin = eig[0] / jnp.where(scale > 0, scale, 1.0)
    return jnp.where(finite & (scale > 0), margin, -jnp.inf)


def _weight_is_indefinite(s: Scalar, y: Float[Array, " size"], args: tuple, **kwargs):
    """Whether $M(P)$ is not positive definite at normalised time `s`: the condition of
    the `diffrax.Event` that stops the sweep on the first accepted step where it holds."""
    del kwargs
    return ~(_weight_margin(_event_time(s), y, args) > _WEIGHT_RCOND)


def _event_time(s: Scalar) -> Scalar:
    """The normalised time at which diffrax calls an event's condition with `s`: it
    integrates a backward solve (s from 1 to 0, as every sweep runs) in the negated
    time -s, and passes that time to the condition unchanged."""
    return -s


# a sweep that failed (max_steps: the gain R^{-1}(...) grows without bound as R(t)
# approaches singularity) with R this close to singular where it stopped has lost
# condition (2.3) there
_COST_RCOND_AT_FAILURE = 1e-6


def _cost_is_nonconvex(s: Scalar, y: Float[Array, " size"], args: tuple, **kwargs):
    """Whether the running cost breaks condition (2.3) at normalised time `s`: the
    condition of the `diffrax.Event` that stops the sweep of a stage whose `Q`, `S` or
    `R` depend on time (see [`_cost_fails`][])."""
    del y, kwargs
    return _cost_fails(_event_time(s), args)


def _cost_fails(s: Scalar, args: tuple):
    """Whether `R(t)` is not positive definite or `[[Q, S], [S^T, R]](t)` not positive
    semidefinite at normalised time `s` (False where they are not finite: the sweep
    reports that as a failed solve)."""
    Q, S, R, finite = _costs_at(s, args)
    r_fails, cost_fails = convexity_failures(Q, S, R, jnp)
    return finite & (r_fails | cost_fails)


def _r_nearly_singular(s: Scalar, args: tuple):
    """Whether `R(t)` at normalised time `s` is nearly singular against its size at the
    stage's end: its smallest eigenvalue below `_COST_RCOND_AT_FAILURE` times the
    largest of `R(t_(k+1))` (for one control, R's own size would make any value pass)."""
    R, finite = _costs_at(s, args)[2:]
    R1 = _costs_at(jnp.ones_like(s), args)[2]
    scale = jnp.max(jnp.abs(jnp.linalg.eigvalsh(R1)))
    return finite & ~(jnp.linalg.eigvalsh(R)[0] > _COST_RCOND_AT_FAILURE * scale)


def _costs_at(s: Scalar, args: tuple) -> tuple:
    """`(Q, S, R, finite)` at normalised time `s`, outside the derivative (a yes/no test:
    eigvalsh's derivative is undefined at repeated eigenvalues), with zeros and the
    identity in place of non-finite values."""
    source, _, _, t_start, length = args
    c = source(t_start + s * length)
    Q, S, R = jax.lax.stop_gradient((c.Q, c.S, c.R))
    finite = jnp.all(jnp.isfinite(Q)) & jnp.all(jnp.isfinite(S)) & jnp.all(jnp.isfinite(R))
    Q, S = (jnp.where(finite, x, jnp.zeros_like(x)) for x in (Q, S))
    return Q, S, jnp.where(finite, R, jnp.eye(R.shape[0], dtype=R.dtype)), finite


def _cost_varies(stage: Stage) -> bool:
    """Whether condition (2.3) is checked along the stage: without control-dependent
    noise (with it, `M(P)` is checked instead), for `Q`, `S` or `R` functions of time
    (constant ones were checked when the stage was built, or by `_value_checks`)."""
    return stage.H is None and any(is_function(getattr(stage, k)) for k in ("Q", "S", "R"))


def _gramian_is_singular(W: Float[Array, "p p"], V: Float[Array, " p"]):
    """Whether $D W D$, $D = \\mathrm{diag}(V)^{-1/2}$, is numerically singular.

    Scaling by `V` makes the test independent of how the rows of `C` are scaled, and
    meaningful for one row, where a test relative to W's own largest eigenvalue is not.
    """
    # a yes/no test: keep eigh's derivative (undefined at repeated eigenvalues) out of grad
    W, V = jax.lax.stop_gradient(W), jax.lax.stop_gradient(V)
    d = 1.0 / jnp.sqrt(jnp.where(V > 0, V, 1.0))
    eig = jnp.linalg.eigvalsh(d[:, None] * W * d[None, :])
    ok = jnp.all(jnp.isfinite(W)) & jnp.all(V > 0) & (eig[0] > _GRAMIAN_RCOND)
    return ~ok


def sweep_stage(
    stage: Stage,
    t_start: Scalar,
    y1: tuple,
    segment_start: bool,
    options: ODEOptions,
    check: tuple,
    quiet=False,
    grid=None,
) -> StageSolution:
    r"""Integrate one stage backward from its end `stage.t1` to `t_start`.

    At the start of a segment (the first stage after a constrained waypoint, or the
    first stage) the multiplier map and the cost-to-go matrix are formed, and a singular
    Gramian is recorded in the stage's result code (and raised, with `options.throw`).

    **Arguments:**

    - `stage`: the [`stochplan_jax.Stage`][].
    - `t_start`: the stage's start time $t_k$.
    - `y1`: the values at the stage's end, $(\hat P,)$ or $(\hat P, \hat N D, D W D,
      D^2 V, D)$ with the row scale $D$ of the constraints (see
      `StageSolution.row_scale`), as [`terminal_values`][] returns them.
    - `segment_start`: whether a multiplier is computed at $t_k$
      (`StageSolution.segment_start`).
    - `options`: the [`ODEOptions`][] of the solve.
    - `check`: `(index, messages, weight_messages)`: with `options.throw`, a singular
      Gramian raises `messages[index]`, and a control weight $M(P) = R + \\Lambda(P)$
      that is not positive definite somewhere on the stage (checked only with
      control-dependent noise `H`), or, without `H`, a running cost whose `Q`, `S` or
      `R` depend on time and break condition (2.3) somewhere on the stage, raises
      `weight_messages[index]` (the index may be traced, inside a scan). A fourth
      entry, `non_finite_messages`, is raised for a non-finite cost-to-go,
      multiplier map or rate (so gain) at the stage's ends.
    - `quiet`: a (traced) bool, true when a later stage filled a dense buffer shorter
      than `max_steps` (see `_dense_buffer.py`): this stage's values are then
      meaningless, nothing is raised, and the solve runs again.
    - `grid`: the checked times of `solve(..., ts=...)`, `(T,)`, at which the stage's
      values and gains are saved (each clipped into the stage), or None.

    **Returns:**

    The stage's [`stochplan_jax.StageSolution`][].
    """
    dt0 = options.dt0
    n1 = y1[0].shape[0]
    p = 0 if len(y1) == 1 else y1[1].shape[1]
    # one flat state vector: fewer leaves, fewer small ops in every solver stage
    length = stage.t1 - t_start
    one = jnp.ones((), length.dtype)
    args = (coefficient_source(stage), n1, p, t_start, length)
    D = y1[4] if len(y1) == 5 else None
    y0 = pack_riccati(*y1[:4])
    # with control-dependent noise, M(P(t)) > 0 is checked on every accepted step (an
    # event: the sweep stops there) and at the stage's end; BacksolveAdjoint takes no
    # events, so there it is checked at the stage's two ends only
    # likewise condition (2.3) for a running cost that depends on time
    weighted, convex = stage.H is not None, _cost_varies(stage)
    event = None
    if (weighted or convex) and not isinstance(options.adjoint, dfx.BacksolveAdjoint):
        event = dfx.Event(_weight_is_indefinite if weighted else _cost_is_nonconvex)
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_riccati_rhs),
        options.solver,
        t0=one,  # normalised time s: from the stage's end (s = 1) back to its start
        t1=jnp.zeros_like(one),
        dt0=None if dt0 is None else -abs(dt0) / length,
        y0=y0,
        args=args,
        saveat=_save_at(grid, t_start, stage.t1, length, options.dense),
        stepsize_controller=with_knots(
            options.stepsize_controller, stage_knots(stage, t_start, length)
        ),
        adjoint=options.adjoint,
        event=event,
        max_steps=buffer_steps(options),
        # raised below, each failure with its own cause (an overflow, a lost control
        # weight, a short dense buffer that fills and is retried)
        throw=False,
    )
    Ph0, Nh0, W0, V0 = unpack_riccati(sol.ys[-1], n1, p)
    # an overflow inside the solve (every step from there is rejected, so diffrax ends
    # in max_steps) or a stiff stage: each its own code, and no retry of the buffer
    # a yes/no test of the values: no derivative (the bounds' search differentiates the
    # sweep twice, and would carry these rates' derivatives in its program)
    rate = _riccati_rhs(sol.ts[-1], jax.lax.stop_gradient(sol.ys[-1]), args)
    result = classify_failure(RESULTS.promote(sol.result), sol.ys[-1], rate, 1 - sol.ts[-1])
    blown = result == RESULTS.non_finite
    full = may_fill(options) & (result == RESULTS.max_steps_reached)
    hush = full | quiet  # raise nothing: this sweep is run again with a longer buffer
    indefinite = jnp.asarray(False)
    if weighted:
        # at the stage's end, where the sweep stopped, and after a failed solve whose
        # M was nearly singular where it stopped
        last = _weight_margin(sol.ts[-1], sol.ys[-1], args)
        failed = (result != RESULTS.successful) & (result != RESULTS.event_occurred)
        indefinite = (
            (result == RESULTS.event_occurred)
            | ~(_weight_margin(one, y0, args) > _WEIGHT_RCOND)
            | ~(last > _WEIGHT_RCOND)
            | (failed & ~(last > _WEIGHT_RCOND_AT_FAILURE))
        )
        result = RESULTS.where(result == RESULTS.event_occurred, RESULTS.successful, result)
        if options.throw:
            Ph0 = eqx.branched_error_if(Ph0, indefinite & ~hush, check[0], check[2])
        result = RESULTS.where(indefinite, RESULTS.control_weight_indefinite, result)
    elif convex:
        failed = (result != RESULTS.successful) & (result != RESULTS.event_occurred)
        indefinite = (
            (result == RESULTS.event_occurred)
            | _cost_fails(one, args)
            | _cost_fails(sol.ts[-1], args)
            | (failed & _r_nearly_singular(sol.ts[-1], args))
        )
        result = RESULTS.where(result == RESULTS.event_occurred, RESULTS.successful, result)
        if options.throw:
            Ph0 = eqx.branched_error_if(Ph0, indefinite & ~hush, check[0], check[2])
        result = RESULTS.where(indefinite, RESULTS.cost_not_convex, result)
    blown &= ~indefinite  # raised below, with the other values that overflow
    if options.throw:
        other = (
            (result != RESULTS.successful)
            & (result != RESULTS.control_weight_indefinite)
            & (result != RESULTS.cost_not_convex)
        )
        Ph0 = result.error_if(Ph0, other & ~blown & ~hush)
    Jhat = Lam = None
    if segment_start:
        Jhat = Ph0
        if Nh0 is not None:
            # after a failed solve (a lost control weight, an overflow, a stiff stage) W
            # is meaningless: report that cause alone
            singular = _gramian_is_singular(W0, V0) & (result == RESULTS.successful)
            if options.throw:
                W0 = eqx.branched_error_if(W0, singular & ~hush, check[0], check[1])
            result = RESULTS.where(singular, RESULTS.singular_gramian, result)
            Lam = jnp.linalg.solve(W0, Nh0.T)  # of the scaled rows: D^{-1} Lambda
            Jhat = Ph0 + Nh0 @ Lam
            Lam = Lam if D is None else D[:, None] * Lam
        Jhat = 0.5 * (Jhat + Jhat.T)
    # never a success with a value, multiplier or gain that overflowed (the gains at
    # the two ends, through the rates that hold them)
    finite = _all_finite(Ph0, Jhat, Lam, _riccati_rhs(one, jax.lax.stop_gradient(y0), args))
    finite &= _all_finite(rate)
    overflow = (~finite & (result == RESULTS.successful)) | blown
    if options.throw and len(check) > 3:
        Ph0, Jhat, Lam = eqx.branched_error_if(
            (Ph0, Jhat, Lam), overflow & ~hush, check[0], check[3]
        )
    elif options.throw:
        Ph0 = RESULTS.where(overflow, RESULTS.non_finite, result).error_if(Ph0, overflow & ~hush)
    result = RESULTS.where(overflow, RESULTS.non_finite, result)
    if Nh0 is not None and D is not None:  # the fields hold the constraints as given
        _, Nh0, W0, V0 = unscaled((Ph0, Nh0, W0, V0), D)
    saved = None
    if grid is not None:  # the saved times, the last first (the solve runs backward)
        values = jax.vmap(lambda y: unscaled(unpack_riccati(y, n1, p), D))(sol.ys[-2::-1])
        times = stage_times(grid, t_start, stage.t1)
        saved = stage_grid(stage, times, *values[:3])
    # a filled buffer is what the retry looks for, whatever the sweep then made of it
    result = RESULTS.where(full, RESULTS.max_steps_reached, result)
    return StageSolution(
        t0=t_start,
        t1=stage.t1,
        terminal=y1[0],
        Phat0=Ph0,
        Nhat0=Nh0,
        W0=W0,
        W_scale=V0,
        Jhat=Jhat,
        multiplier_map=Lam,
        riccati=sol if options.dense else None,
        result=result,
        num_steps=sol.stats["num_steps"],
        segment_start=segment_start,
        row_scale=D,
        grid=saved,
    )


def _save_at(grid, t_start, t1, length, dense: bool) -> dfx.SaveAt:
    """The sweep's `SaveAt`: its end, the dense solution if asked for, and the grid's
    times clipped into the stage, in the normalised time $s$ (decreasing: the sweep runs
    from $s = 1$ back to $s = 0$)."""
    if grid is None:
        return dfx.SaveAt(t1=True, dense=dense)
    s = (stage_times(grid, t_start, t1) - t_start) / length
    return dfx.SaveAt(ts=jnp.clip(s, 0, 1)[::-1], t1=True, dense=dense)


def _all_finite(*arrays) -> Array:
    """Whether every entry of the arrays given (None skipped) is finite."""
    checks = [jnp.all(jnp.isfinite(a)) for a in arrays if a is not None]
    return jnp.all(jnp.stack(checks))


def row_scale(C: Float[Array, "p n"]) -> Float[Array, " p"]:
    r"""The powers of two $D$ that bring each row of `C` to a largest entry in $[1, 2)$.

    Scaling a constraint's rows, $E\{D C X\} = D \alpha$, leaves it the same
    constraint; the sweep integrates $\hat N$, $W$ of the scaled rows, so that its
    absolute tolerance sees a row of norm 1e-150 (whose $W$ is 1e-300) as it sees one of
    norm 1. Powers of two make the scaling and its undoing exact. A row of zeros (a
    singular Gramian, reported as such) keeps the scale 1. The largest entry, not the
    2-norm, whose squares would underflow below 1e-154 and overflow above 1e154.
    """
    norms = jax.lax.stop_gradient(jnp.max(jnp.abs(C), axis=1))
    _, e = jnp.frexp(norms)  # largest = f 2^e, f in [0.5, 1)
    ones = jnp.ones_like(norms)
    return jnp.where(norms > 0, jnp.ldexp(ones, 1 - e), ones)


FORMULATIONS = ("stagewise", "precommitted")


def check_formulation(formulation) -> None:
    """Refuse a `formulation` that is not one of [`FORMULATIONS`][], naming it."""
    if formulation not in FORMULATIONS:
        raise ValueError(
            f"`formulation` must be one of {', '.join(map(repr, FORMULATIONS))}; "
            f"got {formulation!r}."
        )


_SINGULAR_MESSAGE = (
    "the Gramian W(t_k) of this stage's constraint is singular, so the waypoint "
    "E{C X(t_{k+1})} = alpha cannot be reached from every state. Likely causes: the "
    "pair (A, B) is not controllable on the stage; the constraint C asks for an "
    "output that the control cannot move; the stage is too short for the tolerances. "
    "Pass `throw=False` to get `plan.result` instead of this error."
)


def _penalty_matrix(stage: Stage, n: int, dtype) -> Float[Array, "n1 n1"]:
    """$w \\hat C(\\beta)^T \\hat C(\\beta)$ (or $\\hat C^T W \\hat C$ for a matrix weight),
    or zero without a penalty."""
    if stage.penalty is None:
        return jnp.zeros((n + 1, n + 1), dtype)
    return penalty_form(stage.penalty.weight, hat_output(*stage.penalised_output()))


@raises_solve_error
def solve(
    problem: Problem,
    *,
    solver: dfx.AbstractSolver = ODEOptions.solver,
    stepsize_controller: dfx.AbstractStepSizeController = ODEOptions.stepsize_controller,
    adjoint: dfx.AbstractAdjoint = ODEOptions.adjoint,
    dt0: float | None = ODEOptions.dt0,
    max_steps: int | None = ODEOptions.max_steps,
    dense: bool = ODEOptions.dense,
    throw: bool = ODEOptions.throw,
    formulation: str = "stagewise",
    ts: ArrayLike | None = None,
) -> Plan:
    """Solve the problem by a backward sweep: stagewise (Prop. 2.3) or precommitted.

    On each stage, from $t_{k+1}$ back to $t_k$, diffrax integrates the perturbed
    Riccati equation for $\\hat P$ (with $\\Pi(P)_{kl} = \\mathrm{tr}(G_k^T P G_l)$), the
    closed-loop adjoint $\\hat N$ and the Gramian $W$. At a constrained waypoint the
    cost-to-go $\\hat J_{k+1} = \\hat P_{k+1} + \\hat N_{k+1} W_{k+1}^{-1} \\hat N_{k+1}^T$
    (at $t_{k+1}$) plus the penalty $w \\hat C(\\beta)^T \\hat C(\\beta)$ gives the
    terminal value of the previous stage, and $\\hat N = \\hat C(\\alpha)^T$, $W = 0$ start
    afresh. A stage boundary without a constraint is not a re-planning point: $\\hat P$
    takes the penalty jump only and $\\hat N$, $W$ run on, so the multiplier is computed
    at the previous constrained waypoint (or $t_0$) and held until the next one. Splitting
    a stage without adding a constraint therefore leaves the problem unchanged.

    With `formulation="precommitted"` the constraints hold for the unconditional mean,
    $E^{t_0, x_0}\\{C X(t_{k+1})\\} = \\alpha_{k+1}$, as problems (2.1)/(2.2) are printed.
    All multipliers are fixed at $t_0$: $\\hat P$ takes the penalty jumps only, each
    waypoint's $\\hat N_j$ starts at $\\hat C_j^T$ at $t_j$ and runs back through every
    earlier stage (stage $k$'s $\\hat N$ holds the columns of the waypoints after $t_k$,
    the latest first), the joint Gramian $W$ has blocks
    $W_{ij}' = -N_i^T \\hat B M^{-1} \\hat B^T N_j$ ($M = R + \\Lambda(P)$, just $R$
    without `H`), zero at $\\min(t_i, t_j)$, and
    $\\lambda = W(t_0)^{-1} \\hat N(t_0)^T \\hat x_0$. On stage $k$ the policy uses the
    first $p_k$ entries of $\\lambda$ (the waypoints still ahead). For two or more
    constrained waypoints its value is lower than the stagewise one (which it
    relaxes); it is not time-consistent.

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `solver`, `stepsize_controller`, `adjoint`, `max_steps`: passed to
      `diffrax.diffeqsolve` for every stage. Each stage is integrated in its normalised
      time $s = (t - t_k)/(t_{k+1} - t_k)$, from 1 back to 0, so a controller's `dtmin`,
      `dtmax`, `step_ts` and `jump_ts` are read in $s$ (`dt0` is in $t$ and converted).
      The waypoint times therefore reach diffrax as arguments, and every adjoint gives
      gradients with respect to every leaf of the problem, the times included: the
      default `RecursiveCheckpointAdjoint` (discretise-then-optimise), `DirectAdjoint`,
      `BacksolveAdjoint` (optimise-then-discretise, O(1) memory; needs `dense=False`),
      and `ForwardMode` under `jax.jacfwd`. The default `RecursiveCheckpointAdjoint()`
      keeps one checkpoint per step under reverse-mode differentiation while those
      take at most 64 MiB for the whole sweep (a faster backward pass, the same
      gradient), else diffrax's own number; give `checkpoints=` to choose. The
      default 8th-order Dopri8 at `rtol = atol = 1e-12` gives about 1e-14 relative
      error on the robot's value and about 1e-9 on the (badly scaled, ~3e10)
      investment problem; Tsit5 needs several times more steps for the same accuracy.
    - `dt0`: the initial step size (its magnitude; the sweep runs backward). None lets
      the step-size controller choose; a `ConstantStepSize` needs it.
    - `dense`: keep the dense solution, needed for $P(t)$, the policy and the moments.
      `dense=False` keeps only the values at the waypoints (less memory). Called
      eagerly, the dense solution is held in a buffer sized by the steps the sweep
      takes (64 steps per stage, or 4, 16... times more where a stage needs them;
      the sweep is then run again); under `jax.jit`, `jax.grad` or `jax.vmap` it holds
      `max_steps` steps per stage, so pass a smaller `max_steps` there to bound it.
    - `throw`: raise on a singular Gramian, a failed ODE solve, or values the
      constructors would refuse (set under `jax.jit`, `jax.grad`, `jax.vmap` or with
      `eqx.tree_at`); with False, report it in `plan.result` (and
      `plan.stages[k].result`) and compute the value anyway, e.g. for finite
      differences that step just outside the valid set (`RESULTS.invalid_problem`).
    - `formulation`: `"stagewise"` (the paper's dynamic programme: each constraint holds
      given the state at the previous constrained waypoint) or `"precommitted"` (each
      holds for the mean from $(t_0, x_0)$). `plan.formulation` records it.
    - `ts`: times in $[t_0, t_N]$, non-decreasing, at which each stage's sweep saves
      $\\hat P$, $\\hat N$, $W$ and the gains $K$, $L$ as it passes them (no dense
      solution needed): [`stochplan_jax.Plan.on_grid`][] reads them. With
      `dense=False` this is how a plan's policy is tabulated under `jax.jit` without a
      dense buffer of `max_steps` steps per stage; each stage holds the whole grid
      (its times clipped into the stage), so the grid costs `len(ts)` values per
      stage. None (the default) saves no grid.

    A problem whose stages have `bounds` ([`stochplan_jax.SecondMomentBound`][],
    [`stochplan_jax.ChanceConstraint`][]) is solved through their multipliers $w$: for
    fixed $w$ the problem with the penalties $w_k |C_k X - \\beta_k|^2$ added has the
    value $V(w)$, and a projected Newton search maximises the concave dual
    $g(w) = V(w) - \\sum_k \\langle w_k, b_k \\rangle$ over $w \\ge 0$ (a handful of
    sweeps, each with its first and second derivatives in $w$). The plan is the sweep of
    the penalised problem at $w^*$, `plan.value` is $g(w^*)$ and `plan.bounds` reports
    the search. Precommitted, this is the optimum over all policies; stagewise, a plan
    that meets the bounds (see the page "Bounds and chance constraints"). A bound that
    cannot be met raises a `ValueError` naming the stage and the bound, with the
    smallest second moment reached (`RESULTS.bounds_infeasible` with `throw=False`).

    **Returns:**

    A [`stochplan_jax.Plan`][].
    """
    check_type(
        problem,
        Problem,
        "problem",
        "a stochplan_jax.Problem (e.g. `sp.Problem(x0, t0, stages)` or "
        "`sp.load_problem(path)`)",
    )
    check_formulation(formulation)
    check_problem_shapes(problem, "problem")
    check_one_dtype(problem, "problem")
    check_precision(problem.x0.dtype, "The problem's arrays")
    check_tolerances(problem.x0.dtype, stepsize_controller)
    if dense and isinstance(adjoint, dfx.BacksolveAdjoint):
        raise ValueError(
            "`adjoint=BacksolveAdjoint()` cannot differentiate a dense solution (diffrax "
            "supports it only for values at the end of each solve): pass `dense=False` "
            "(the value, cost-to-go and multipliers need no dense output), or use the "
            "default `RecursiveCheckpointAdjoint()`."
        )
    n1, p = problem.n + 1, constraint_rows(problem)
    size = n1 * n1 + n1 * p + p * p + p  # the packed (P, N, W, V), at most
    options = dict(  # the ODEOptions, built by `sized_solve` with their dense buffer
        solver=solver,
        stepsize_controller=stepsize_controller,
        adjoint=step_checkpointed(
            adjoint, max_steps, size, len(problem.stages), problem.x0.dtype.itemsize
        ),
        dt0=dt0,
        max_steps=max_steps,
        dense=dense,
        throw=throw,
    )
    failed, messages = _value_checks(problem, throw)
    inner, bounds = problem, None
    refused = failed is not None and is_concrete(failed) and bool(np.any(failed))
    if any(stage.bounds for stage in problem.stages) and not refused:
        # the bounds' multipliers first; the plan is the sweep of the penalised problem
        inner, bounds = _multipliers(problem, options, formulation, throw)
    prestacked = _stacked_runs(inner) if formulation == "stagewise" else None
    if ts is not None:
        ts = checked_grid(ts, problem.t0, problem.stages[-1].t1).astype(problem.x0.dtype)

    def solve_once(opts: ODEOptions) -> tuple[Plan, tuple]:
        pieces, value, result, report = _solve(
            inner, opts, formulation, failed, messages, prestacked, ts
        )
        stages = []
        for piece in pieces:  # a run holds its stages from the last back
            if isinstance(piece, Stacked):
                stages.extend(reversed(unstack(piece)))
            elif isinstance(piece, tuple):
                stages.extend(reversed(piece))
            else:
                stages.append(piece)
        summary = None
        if bounds is not None:  # the dual value: V(w*) - sum_k <w_k*, b_k>
            from . import _dual

            search, where, weights, decided = bounds
            value = value - _dual.price(weights, problem, where)
            summary = _dual.report(search, problem, where, value, decided)
            # a failed search is the first cause (its plan is the unbounded one)
            result = RESULTS.where(summary.result != RESULTS.successful, summary.result, result)
        plan = Plan(
            problem=problem,
            stages=tuple(stages),
            value=value,
            result=result,
            formulation=formulation,
            ts=ts,
            bounds=summary,
        )
        return plan, report

    return sized_solve(solve_once, inner, options, formulation)


def _multipliers(problem: Problem, options: dict, formulation: str, throw: bool) -> tuple:
    """The bounds' multipliers (`_dual.search`) and the penalised problem they make.

    After a failed search (eagerly), each violated bound's floor is computed (the
    smallest second moment any policy meeting the mean constraints reaches,
    `_dual.floor`): a bound below its floor is infeasible. With `throw` a failed search
    raises: eagerly a `ValueError` naming each bound below its floor, with the floor,
    else a `SolveError`; under a transform the search's program raises (Equinox's
    run-time error).

    **Returns:**

    `(inner, (search, slots, weights, decided))`: the problem to sweep, and what the
    report needs (`decided`: a failed search's code from the bounds' floors, eagerly).
    """
    from . import _dual  # it sweeps with this module's `sweep_value`

    where = _dual.slots(problem)
    traced = inside_a_transform((problem,), {})
    checks = (throw and traced, _dual.failure_messages(problem, where))
    search_options = _dual.search_options(options)
    search = _dual.search(problem, search_options, formulation, where, checks, not traced)
    decided = None
    if not traced and int(search.status) in (2, 3, 4):
        # feasibility decided by each violated bound's floor, the smallest second moment
        # any policy reaches, computed: not by the search's failure
        floors = _dual.floors_of_violated(search, problem, search_options, formulation, where)
        decided = _dual.verdict(floors, search, where)
        if throw:
            message = _dual.failure_message(search, problem, where, floors)
            infeasible = decided == RESULTS.bounds_infeasible
            raise (ValueError if infeasible else SolveError)(message)
    # the multipliers are held fixed: by the envelope theorem the dual value's derivative
    # in the problem's leaves is its derivative at fixed multipliers (so that in a bound
    # b_k it is -w_k)
    weights = jax.lax.stop_gradient(search.planned)
    inner = search.inner if search.inner is not None else _dual.penalised(problem, weights, where)
    return inner, (search, where, weights, decided)


def _value_checks(problem: Problem, throw: bool):
    """The constructors' value checks, for values they never saw.

    Concrete leaves are checked now (with `throw`, a failure raises now); traced ones
    are returned as `(failed, messages)` for the compiled sweep. `(None, ())` if there is
    nothing left to check.
    """
    leaves = [x for x in jax.tree_util.tree_leaves(problem) if isinstance(x, jax.Array)]
    if not all(is_concrete(x) for x in leaves):
        return violations(problem, jnp)
    failed, messages = concrete_violations(problem)
    if not np.any(failed):
        return None, ()
    if throw:
        raise ValueError(messages[int(np.argmax(failed))])
    return jnp.asarray(failed), messages  # reported in `plan.result`


def _stacked_runs(problem: Problem):
    """Each run of identical stages' scan inputs, stacked before the compiled sweep.

    So the sweep's program takes one array per leaf of a run, not one per stage and
    leaf, and its compile time does not grow with the run's length (see
    `_runs.stack_before_the_program`). A run of at most `_runs.SHORT_RUN` stages is
    stacked inside the program (None), and so are traced values (under `jit`, `grad`
    or `vmap`): None for all.

    **Arguments:**

    - `problem`: the problem.

    **Returns:**

    A tuple with one entry per run of `_runs.runs(problem.stages)`, or None.
    """
    stages = problem.stages
    if len(stages) <= SHORT_RUN or not all(
        is_concrete(x) for x in jax.tree_util.tree_leaves(problem)
    ):
        return None
    starts = _stage_starts(problem)
    return tuple(
        None
        if len(run) <= SHORT_RUN
        else stack_before_the_program(_run_inputs(stages, starts, run, np.asarray))
        for run in _runs(stages)
    )


def _stage_starts(problem: Problem) -> list:
    """Each stage's start time: $t_0$, then the previous stage's end."""
    return [problem.t0, *(s.t1 for s in problem.stages[:-1])]


def _run_inputs(stages, starts, run, index=jnp.asarray) -> list:
    """What the scan over a run reads per stage: the stage, its start, and its place in
    the run as `index(i)` (numpy's, on the host, costs no device array per stage)."""
    return [(stages[k], starts[k], index(i)) for i, k in enumerate(run)]


@filter_jit
def _solve(
    problem: Problem, options: ODEOptions, formulation: str, failed, messages, prestacked, grid
):
    """The compiled sweep: `(pieces, value, result, report)`.

    `pieces` are the stage solutions from the first stage to the last, a run of
    identical stages as one [`Stacked`][] (its stages from the last back), so that the
    program does not unstack them (see `_runs.Stacked`), or, for a short run, as a
    tuple of its stage solutions (the last first); the report is for
    `_dense_buffer.sized_solve`. The plan is assembled by `solve`. `prestacked` holds
    the runs' inputs stacked before the program (see `_stacked_runs`), or None; `grid`
    the times of `solve(..., ts=...)`, or None.
    """
    invalid = None
    if failed is not None:  # traced values: the constructors' checks, at run time
        invalid = jnp.any(failed)
        if options.throw:
            problem = eqx.branched_error_if(problem, invalid, jnp.argmax(failed), messages)
    pieces, value, result = _sweep_pieces(problem, options, formulation, prestacked, grid)
    report = buffer_report(options, result, _per_piece(pieces, lambda s: s.num_steps, jnp.max))
    if invalid is not None:  # the first cause: what the sweep of bad values then did
        result = RESULTS.where(invalid, RESULTS.invalid_problem, result)
    # a finite cost-to-go may still overflow at a large x0
    overflow = ~jnp.isfinite(value) & (result == RESULTS.successful)
    if options.throw:
        value = eqx.error_if(value, overflow & ~report[0], _VALUE_OVERFLOW)
    result = RESULTS.where(overflow, RESULTS.non_finite, result)
    return tuple(_cut_if_short(piece) for piece in pieces), value, result, report


def _sweep_pieces(
    problem: Problem, options: ODEOptions, formulation: str, prestacked=None, grid=None
):
    """The sweep's `(pieces, value, result)`: the stage solutions (as `_solve` returns
    them, before the short runs are cut), $J_0(x_0)$, and the sweep's first failure;
    `prestacked` and `grid` as for `_solve`."""
    if formulation == "precommitted":
        pieces = tuple(reversed(_sweep_precommitted(problem, options, grid)))
    else:
        pieces = tuple(reversed(_sweep_stagewise(problem, options, prestacked, grid)))
    result = RESULTS.successful
    # Report the first failure of the backward sweep (the latest failing stage): the
    # stages before it inherit non-finite terminal values and fail as a consequence.
    for code in _per_piece(pieces, lambda s: s.result, _latest_failure):
        result = RESULTS.where(code != RESULTS.successful, code, result)
    xh0 = hat(problem.x0)
    first = pieces[0]  # the first stage: a run's last element
    first = first.element(len(first) - 1) if isinstance(first, Stacked) else first
    return pieces, xh0 @ first.Jhat @ xh0, result


def sweep_value(problem: Problem, options: ODEOptions, formulation: str) -> tuple:
    """The value $J_0(x_0)$ and the sweep's result code, without a plan: the inner solve
    of the bounds' multiplier search (`_dual.py`), which differentiates it.

    **Arguments:**

    - `problem`: the problem (traced, inside the search's program).
    - `options`: the [`ODEOptions`][]; `dense=False` and `throw=False` in the search.
    - `formulation`: `"stagewise"` or `"precommitted"`.

    **Returns:**

    `(value, result)`.
    """
    _, value, result = _sweep_pieces(problem, options, formulation)
    return value, result


_VALUE_OVERFLOW = (
    "the value J_0(x0) = xhat0^T Jhat_0 xhat0 is infinite or NaN although the cost-to-go "
    "Jhat_0 is finite: `x0` is beyond what float64 can carry in it (its square "
    "overflows above about 1e154). Scale the problem: choose units that bring the "
    "state, the control and the targets near 1. Pass `throw=False` to get "
    "`plan.result` instead of this error."
)


def _cut_if_short(piece):
    """A short [`Stacked`][] run (see `_runs.SHORT_RUN`) as a tuple of its stage
    solutions (the last first), cut inside the program."""
    if isinstance(piece, Stacked) and len(piece) <= SHORT_RUN:
        return tuple(piece.element(i) for i in range(len(piece)))
    return piece


def _per_piece(pieces, get, reduce) -> list:
    """`get(solution)` for each piece, from the first stage to the last; a [`Stacked`][]
    run's `get` is taken on its stacked arrays and reduced over the run by `reduce`.

    So the program holds a few operations per run, not a slice per stage (whose number
    would grow the compile time with the run's length).
    """
    return [reduce(get(p.arrays)) if isinstance(p, Stacked) else get(p) for p in pieces]


def _latest_failure(codes: RESULTS) -> RESULTS:
    """Of a run's stacked result codes (its last stage first), the latest failing
    stage's code, or `RESULTS.successful`."""
    latest = jnp.argmax(codes != RESULTS.successful)  # 0, a success, if none failed
    return jax.tree_util.tree_map(lambda c: c[latest], codes)


def _sweep_stagewise(problem, options, prestacked=None, grid=None) -> list[StageSolution | Stacked]:
    """The stagewise sweep (Prop. 2.3); the stage solutions from the last stage back,
    each run of identical stages as one [`Stacked`][] (its stages from the last back).
    `prestacked`, `grid`: as for `_solve`."""
    n, dtype = problem.n, problem.x0.dtype
    stages = problem.stages
    starts = _stage_starts(problem)
    solutions: list[StageSolution | Stacked] = []  # filled from the last stage backward
    weight = tuple(_control_message(stages[k], k) for k in range(len(stages)))
    quiet = jnp.asarray(False)
    for r, run in enumerate(_runs(stages)):
        constrained = stages[run[0]].constraint is not None
        if solutions:
            last = solutions[-1]  # the earliest stage swept so far
            last = last.element(len(last) - 1) if isinstance(last, Stacked) else last
            carry = _carry(last, constrained)
        else:
            carry = (jnp.zeros((n + 1, n + 1), dtype), None, None, None, None)
        if len(run) == 1:
            k = run[0]
            y1 = terminal_values(stages[k], carry, n, dtype)
            messages = ((_singular_message(stages, k),), (weight[k],), (_non_finite_message(k),))
            check = (0, *messages)
            segment_start = _starts_segment(stages, k)
            sol = sweep_stage(stages[k], starts[k], y1, segment_start, options, check, quiet, grid)
            solutions.append(sol)
            quiet = _still_quiet(quiet, sol, options)
        else:
            inputs = None if prestacked is None else prestacked[r]
            run_solutions, quiet = _sweep_run(
                stages, starts, run, (carry, quiet), options, n, dtype, weight, inputs, grid
            )
            solutions.append(run_solutions)
    return solutions


def _still_quiet(quiet, sol: StageSolution, options: ODEOptions):
    """Whether the stages before `sol` raise nothing: it or a later stage filled a
    short dense buffer (see [`sweep_stage`][])."""
    if not may_fill(options):
        return quiet
    return quiet | (sol.result == RESULTS.max_steps_reached)


def _sweep_precommitted(problem, options, grid=None) -> list[StageSolution]:
    r"""The precommitted sweep: one segment from $t_0$, every constraint's $\hat N$ kept.

    Returns the stage solutions from the last stage back. `grid`: as for `_solve`.
    """
    n, dtype = problem.n, problem.x0.dtype
    stages = problem.stages
    starts = _stage_starts(problem)
    carry = (jnp.zeros((n + 1, n + 1), dtype), None, None, None, None)
    message = (
        "the joint Gramian W(t_0) of the waypoint constraints is singular, so the "
        "unconditional means E{C_k X(t_k)} = alpha_k cannot all be reached from x0. "
        "Likely causes: an output the control cannot move, or constraints at different "
        "waypoints that ask for dependent things. Pass `throw=False` to get "
        "`plan.result` instead of this error."
    )
    solutions: list[StageSolution] = []
    quiet = jnp.asarray(False)
    # stage by stage (no scan): the width of N grows at every constrained waypoint
    for k in reversed(range(len(stages))):
        y1 = _terminal_precommitted(stages[k], carry, n, dtype)
        check = (0, (message,), (_control_message(stages[k], k),), (_non_finite_message(k),))
        sol = sweep_stage(stages[k], starts[k], y1, k == 0, options, check, quiet, grid)
        solutions.append(sol)
        quiet = _still_quiet(quiet, sol, options)
        carry = _carry(sol, False)
    return solutions


def _terminal_precommitted(stage: Stage, carry: tuple, n: int, dtype) -> tuple:
    r"""Precommitted jump at a stage's end: the penalty on $\hat P$; a new block of $\hat N$.

    A constraint appends its $\hat C^T$ as new columns of $\hat N$, and zero rows and
    columns to $W$ and its scale $V$: the new blocks $W_{ij}$ start at zero at $t_j$.
    """
    P, Nh, W, V, D = carry
    P = P + _penalty_matrix(stage, n, dtype)
    if stage.constraint is None:
        return (P,) if Nh is None else (P, Nh, W, V, D)
    Chat_T, scale = _scaled_output(stage.constraint)
    p = Chat_T.shape[1]
    if Nh is None:
        return P, Chat_T, jnp.zeros((p, p), dtype), jnp.zeros((p,), dtype), scale
    q = Nh.shape[1]
    W = jnp.zeros((q + p, q + p), dtype).at[:q, :q].set(W)
    V = jnp.concatenate([V, jnp.zeros(p, dtype)])
    return P, jnp.concatenate([Nh, Chat_T], axis=1), W, V, jnp.concatenate([D, scale])


def _scaled_output(constraint) -> tuple:
    r"""$(D \hat C(\alpha))^T$ and $D$: a constraint with its rows scaled by
    [`row_scale`][]."""
    D = row_scale(constraint.C)
    return (D[:, None] * hat_output(constraint.C, constraint.alpha)).T, D


def _non_finite_message(k: int) -> str:
    """The error for a stage whose cost-to-go, multiplier map or gains overflowed."""
    return (
        f"stages[{k}]: the sweep produced an infinite or NaN value (the cost-to-go, the "
        "multiplier map or the feedback gains at the stage's ends) from finite problem "
        "values: they are beyond what float64 can carry. Likely causes: a waypoint "
        "target `alpha` or `beta`, a weight or a coefficient so large that its square "
        "overflows (above about 1e154), or `R` so small that its inverse does. Scale the "
        "problem: choose units that bring the state, the control and the targets near "
        "1. Pass `throw=False` to get `plan.result` instead of this error."
    )


def _control_message(stage: Stage, k: int) -> str:
    """The error for a stage's control that loses its cost: [`_weight_message`][] with
    control-dependent noise, else [`_convexity_message`][] (checked only for a running
    cost that depends on time)."""
    return _weight_message(k) if stage.H is not None else _convexity_message(k)


def _convexity_message(k: int) -> str:
    """The error for a running cost that breaks condition (2.3) inside a stage."""
    return (
        f"stages[{k}]: the running cost breaks condition (2.3) on this stage: `R(t)` "
        "is not positive definite, or `[[Q, S], [S^T, R]](t)` not positive "
        "semidefinite, at a time before the stage's end `t1` (where the stage was "
        "checked when it was built): `Q`, `S` or `R` depend on time and lose "
        "convexity there. Keep `R(t)` positive definite on the whole stage (e.g. "
        "`R(t) = L(t) L(t)^T + eps I`). Pass `throw=False` to get `plan.result` "
        "instead of this error."
    )


def _weight_message(k: int) -> str:
    """The error for a control weight $M(P) = R + \\Lambda(P)$ that is not positive definite."""
    return (
        f"stages[{k}]: the control weight plus the control-noise term, M(P(t)) = R + "
        "Lambda(P(t)) with Lambda_jl = tr(H_j^T P(t) H_l), lost positive definiteness on "
        "this stage, so the problem has no regular solution: the control-dependent noise "
        "`H` does not make the (singular or indefinite) `R` positive. Likely causes: `R` "
        "too negative, or `H` of lower rank than the number of controls with `R` "
        "singular. Pass `throw=False` to get `plan.result` instead of this error."
    )


def _singular_message(stages, k: int) -> str:
    """The error for a singular Gramian at $t_k$, naming the constraint it serves."""
    j = next((i for i in range(k, len(stages)) if stages[i].constraint is not None), k)
    return f"stages[{j}]: " + _SINGULAR_MESSAGE


def terminal_values(stage: Stage, carry: tuple, n: int, dtype) -> tuple:
    r"""The stagewise values at a stage's end from those at the next stage's start.

    **Arguments:**

    - `stage`: the stage whose end $t_{k+1}$ this is.
    - `carry`: what the next stage left at $t_{k+1}$ (see `_carry`): its cost-to-go
      $(\hat J, None, None, None[, None])$ if `stage` ends at a constrained waypoint
      (zeros after the last stage), else its $(\hat P, \hat N D, D W D, D^2 V, D)$ at
      its start, of the rows scaled by $D$ (`StageSolution.row_scale`).
    - `n`: the state dimension.
    - `dtype`: the float dtype of the problem.

    **Returns:**

    `y1` for [`sweep_stage`][]: $\hat P$ plus the stage's penalty; at a constrained
    waypoint with $\hat N = (D \hat C(\alpha))^T$, $W = 0$, $V = 0$ started afresh
    (and the row scale $D$); otherwise with $\hat N$, $W$, $V$, $D$ run on through
    the boundary.
    """
    P, Nh, W, V = carry[:4]
    P = P + _penalty_matrix(stage, n, dtype)
    if stage.constraint is not None:
        # a constrained waypoint: jump by the next cost-to-go, start N and W afresh
        Chat_T, D = _scaled_output(stage.constraint)
        p = Chat_T.shape[1]
        return P, Chat_T, jnp.zeros((p, p), dtype), jnp.zeros((p,), dtype), D
    # no constraint: P takes the penalty jump only, N and W run on through the boundary
    return (P,) if Nh is None else (P, Nh, W, V, carry[4])


def _carry(sol: StageSolution, constrained: bool) -> tuple:
    """What the previous stage needs from `sol`: $\\hat J$, or $(\\hat P, \\hat N, W, V)$
    of the scaled rows and their scale $D$ (exact: powers of two)."""
    if constrained or sol.Nhat0 is None:
        return (sol.Jhat if constrained else sol.Phat0), None, None, None, None
    D = sol.row_scale
    # one factor at a time: D_i D_j alone may overflow where W D_i D_j does not
    scaled = (sol.Nhat0 * D[None, :], sol.W0 * D[:, None] * D[None, :], sol.W_scale * D * D)
    return sol.Phat0, *scaled, D


def _sweep_run(stages, starts, run, carry, options, n, dtype, weight, prestacked=None, grid=None):
    """Sweep a run of structurally identical stages (last first) with one scan.

    `carry` is `(values, quiet)`; `prestacked` the run's inputs stacked before the
    program, or None (see `_stacked_runs`); `grid` as for `_solve`. Returns the run's
    stage solutions as one [`Stacked`][] (the last stage first) and the final `quiet`.
    """
    messages = tuple(_singular_message(stages, k) for k in run)
    weight_messages = tuple(weight[k] for k in run)
    non_finite_messages = tuple(_non_finite_message(k) for k in run)
    constrained = stages[run[0]].constraint is not None
    segment_start = _starts_segment(stages, run[0])

    def body(carry, x):
        (values, quiet), (stage, t_start, i) = carry, x
        y1 = terminal_values(stage, values, n, dtype)
        check = (i, messages, weight_messages, non_finite_messages)
        sol = sweep_stage(stage, t_start, y1, segment_start, options, check, quiet, grid)
        return (_carry(sol, constrained), _still_quiet(quiet, sol, options)), sol

    xs = _run_inputs(stages, starts, run)
    carry, solutions = _scan_trees(body, carry, xs, stacked=True, prestacked=prestacked)
    return solutions, carry[1]
