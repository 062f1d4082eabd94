"""Exact first and second moments of the closed loop under the stagewise policy.

On stage $k$ the vector $z = (x, \\lambda_k, 1)$ obeys the linear SDE
$dz = F(t) z\\,dt + \\sum_k z_k \\hat D_k\\,dZ$ with $\\hat D_k = [D_k; 0; 0]$, where
$D_k = [k < n] G_k + \\sum_j (U_u)_{jk} H_j + [k = n_z - 1] G_0$ is the noise through the
state, the control $u = U_u z$ and the constant (see `noise_map`), so its second moment
$M = E\\{z z^T\\}$ satisfies $M' = F M + M F^T + \\sum_{kl} M_{kl} \\hat D_k \\hat D_l^T$
exactly.
At each segment start (the first stage, or after a constrained waypoint) the multiplier
is reset from the realised state, $\\lambda = \\Lambda_k \\hat x$, which maps
$E\\{\\hat x \\hat x^T\\}$ linearly into the next stage's $M$; at a boundary without a
constraint $M$ runs on unchanged.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._augmented import coefficient_source, hat, hat_output
from ._bounds import bound_values
from ._checks import checked_grid
from ._closed_loop import noise_map, optimal_loop
from ._custom_types import ArrayLike, Scalar, is_concrete
from ._errors import raises_solve_error
from ._jit import filter_jit
from ._ode_options import ODEOptions, refuse_backsolve, step_checkpointed
from ._policies import AbstractPolicy, Optimal, check_policy
from ._precision import check_tolerances
from ._problem import constraint_rows, penalty_form
from ._runs import SHORT_RUN, Stacked, stack_before_the_program, unstack
from ._runs import runs as _runs
from ._runs import scan_trees as _scan_trees
from ._sampled import stage_knots, with_knots
from ._small_products import congruence_sum
from ._small_products import matmul as mm
from ._solution import RESULTS, Plan, check_dense, check_plan, classify_failure


class Moments(eqx.Module):
    """Exact moments of the closed loop, from [`stochplan_jax.moments`][].

    **Fields:**

    - `times`: $(t_0, \\ldots, t_N)$.
    - `mean`, `cov`: $E\\{X(t_k)\\}$ and $\\mathrm{Cov}\\{X(t_k)\\}$, shapes `(N+1, n)` and
      `(N+1, n, n)`.
    - `residuals`: per stage, $C E\\{X(t_{k+1})\\} - \\alpha$ (None without a constraint).
    - `output_variance`: per stage, $\\mathrm{Cov}\\{C X(t_{k+1})\\}$, `(p, p)` (None
      without a constraint).
    - `running_cost`, `penalty_cost`, `energy`: per stage, the expected running cost
      $E\\int \\sigma\\,dt$, the expected penalty, and $E\\int |u|^2 dt$; shapes `(N,)`.
    - `expected_cost`: the policy's total expected cost; equals `plan.value` (for a plan
      with bounds, `plan.value + plan.bounds.gap`: the value is the dual value).
    - `ts`, `ts_mean`, `ts_cov`: the requested grid and the moments on it (None if no
      grid was asked for).
    - `result`: a [`stochplan_jax.RESULTS`][] code.
    - `bound_moments`, `bound_slacks`: per second-moment bound or chance constraint of
      the problem, in the order of `plan.bounds` (stage by stage, then each stage's
      `bounds`): the second moment $E|C X(t_{k+1}) - \\beta|^2$ under the policy (the
      matrix $E\\{(C X - \\beta)(C X - \\beta)^T\\}$ for a matrix bound) and its
      slack, the bound minus it (non-negative where the bound holds; for a matrix bound
      the matrix $\\Sigma - E\\{\\cdot\\}$, positive semidefinite where it holds).
      Empty tuples without bounds.
    """

    # `N1` is N + 1, the number of waypoint times: jaxtyping evaluates a symbolic "N+1"
    # only once `N` is bound, and the first field to bind it comes later.
    times: Float[Array, " N1"]
    mean: Float[Array, "N1 n"]
    cov: Float[Array, "N1 n n"]
    # p differs from stage to stage: `_p` names the dimension without binding it
    residuals: tuple[Float[Array, " _p"] | None, ...]
    output_variance: tuple[Float[Array, "_p _p"] | None, ...]
    running_cost: Float[Array, " N"]
    penalty_cost: Float[Array, " N"]
    energy: Float[Array, " N"]
    expected_cost: Scalar
    ts: Float[Array, " T"] | None
    ts_mean: Float[Array, "T n"] | None
    ts_cov: Float[Array, "T n n"] | None
    result: RESULTS
    bound_moments: tuple[Float[Array, "..."], ...] = ()
    bound_slacks: tuple[Float[Array, "..."], ...] = ()


def _moment_rhs(s, y, args):
    """$d/ds$ of $(M, \\text{running cost}, \\text{energy})$ on one stage.

    As in the sweep, the stage is mapped onto $s \\in [0, 1]$, so the stage's times reach
    the solve through `args` and every adjoint differentiates them. The plan is read at
    the offset $s L$ into the stage, carried as such: rebuilding $t = t_k + s L$ and
    reading the plan at $(t - t_k)/L$ would keep only a few digits of $s$ at a large
    $t_k$. Only the coefficients see the absolute time.
    """
    sol, source, t_start, length, loop_fn = args
    offset = s * length
    rate = _moment_rate(offset, t_start + offset, y[0], sol, source, loop_fn)
    return jax.tree_util.tree_map(lambda r: length * r, rate)


def _moment_rate(offset, t, M, sol, source, loop_fn=optimal_loop):
    """$d/dt$ of $(M, \\text{running cost}, \\text{energy})$ at `offset` $= t - t_k$ into
    the stage, `t` the same time in absolute terms (for the coefficients)."""
    c = source(t)
    n = c.A.shape[0]
    loop = loop_fn(sol, c, offset)
    nz = loop.F.shape[1]
    F = jnp.zeros((nz, nz), M.dtype).at[:n].set(loop.F)
    FM = mm(F, M)
    dM = FM + FM.T
    if c.H is None and c.G0 is None:  # noise on x only: sum_ij M_ij G_i G_j^T
        dM = dM.at[:n, :n].add(c.noise_covariance(M[:n, :n]))
    else:  # noise linear in z through u = U_u z and the constant: sum_kl M_kl D_k D_l^T
        D = noise_map(c, loop.Uu)
        dM = dM.at[:n, :n].add(congruence_sum(D.swapaxes(0, 1), M))
    cost = jnp.sum(loop.cost * M)
    energy = jnp.sum(loop.Uu * mm(loop.Uu, M))
    return 0.5 * (dM + dM.T), cost, energy


def _reset_map(Lam, n: int, dtype) -> Float[Array, "nz n1"]:
    """$z = T \\hat x$ at the start of a stage: $z = (x, \\Lambda \\hat x, 1)$.

    Shape `(n+p+1, n+1)`; the dimensions have names of their own, since `n` is an
    integer argument here, not a dimension jaxtyping has bound.
    """
    top = jnp.eye(n, n + 1, dtype=dtype)
    last = jnp.eye(1, n + 1, n, dtype=dtype)
    rows = [top] + ([] if Lam is None else [Lam]) + [last]
    return jnp.concatenate(rows, axis=0)


def held_multipliers(sol) -> int:
    """$p_k$: how many multiplier entries stage solution `sol`'s policy uses."""
    return 0 if sol.Nhat0 is None else sol.Nhat0.shape[1]


def _keep_multipliers(M, n: int, p: int):
    r"""$E\{z z^T\}$ for $z = (x, \lambda_{:p}, 1)$ from that of $(x, \lambda, 1)$."""
    if M.shape[0] == n + p + 1:
        return M
    idx = jnp.array([*range(n + p), M.shape[0] - 1])
    return M[idx][:, idx]


@raises_solve_error
def moments(
    plan: Plan,
    ts: ArrayLike | None = None,
    *,
    solver: dfx.AbstractSolver = ODEOptions.solver,
    stepsize_controller: dfx.AbstractStepSizeController = ODEOptions.stepsize_controller,
    adjoint: dfx.AbstractAdjoint = ODEOptions.adjoint,
    dt0: float | None = ODEOptions.dt0,
    max_steps: int | None = ODEOptions.max_steps,
    throw: bool = ODEOptions.throw,
    policy: AbstractPolicy = Optimal(),
) -> Moments:
    """Propagate the exact mean and covariance of the closed loop under a policy of the plan.

    With the default `policy=Optimal()`, the plan's own policy: for a stagewise plan the
    multiplier $\\lambda_k$ is computed from the realised $X(t_k)$ at each constrained
    waypoint and held until the next (the optimal stagewise policy); for a precommitted
    plan $\\lambda$ is computed once at $t_0$ and stage $k$ uses its first $p_k$ entries.

    **Arguments:**

    - `plan`: a [`stochplan_jax.Plan`][] from `solve(..., dense=True)`.
    - `ts`: optional non-decreasing times in $[t_0, t_N]$ at which to report the mean and
      covariance of $X$.
    - `solver`, `stepsize_controller`, `adjoint`, `dt0`, `max_steps`, `throw`: passed
      to `diffrax.diffeqsolve` on every stage, as [`stochplan_jax.solve`][] passes
      them (the same names and defaults). Each stage is integrated forward in its
      normalised time $s = (t - t_k)/(t_{k+1} - t_k) \\in [0, 1]$, so a controller's
      `dtmin`, `dtmax`, `step_ts` and `jump_ts` are read in $s$; `dt0` is in $t$ (its
      magnitude), converted to $|dt_0|/(t_{k+1} - t_k)$ on each stage; None lets the
      controller choose, and a `ConstantStepSize` needs it. The default adjoint
      differentiates with respect to every leaf, the waypoint times included, with one
      checkpoint per step where that fits (as in `solve`); `DirectAdjoint` and
      `ForwardMode` run as well. `BacksolveAdjoint` is refused: the moments save each
      stage at its grid times and at its last step (`SaveAt(subs=...)`, which tells a
      stiff stage from one that needed more steps), which diffrax's `BacksolveAdjoint`
      does not support. With `throw=False` a failure is reported in `result` instead
      of raised: a failed solve here, or a plan that did not solve (`plan.result`,
      e.g. from `solve(..., throw=False)`), so that under `jax.vmap` each element has
      its own code. The stages after a failure are not integrated, and every value of
      a failed result is NaN. There is no `dense`: the moments keep no dense solution
      (the values on a grid come from `ts`).

    - `policy`: [`stochplan_jax.Optimal`][]`()` (the plan's own policy, above) or
      [`stochplan_jax.Replanning`][]`(cutoff)`: the multiplier re-solved from the
      current state at every instant, $\\lambda(t) = W(t)^{-1} \\hat N(t)^T \\hat x(t)$
      (the paper's "equivalent feedback form", stagewise plans only). Without noise it
      is the same policy; with noise it is *not optimal*: it pins $C X(t_{k+1})$ itself
      near $\\alpha_{k+1}$, with a gain that grows like $1/(t_{k+1} - t)$, at a higher
      expected cost. With its cutoff $\\delta$ each stage that ends at a constrained
      waypoint is integrated over $[t_k, t_{k+1} - \\delta L]$ ($L = t_{k+1} - t_k$),
      where $W > 0$, and the multiplier re-solved there is held for the last
      $\\delta L$ (so the constraint holds exactly). The adaptive solver resolves the
      growing gain up to the cutoff to its tolerances. When noise acts on the pinned
      outputs at the waypoint, the expected energy of this policy diverges like
      $\\log(1/\\delta)$ as $\\delta \\to 0$ (a Brownian-bridge effect), so report it
      with its $\\delta$. With control-dependent noise `H` it is far worse: the noise
      grows with the gain, and the second moments grow like $e^{c/\\delta}$.

    **Returns:**

    A [`stochplan_jax.Moments`][].
    """
    check_policy(policy, plan)
    plan = check_plan(plan, "its policy has no moments", throw=False)  # its type alone
    problem = plan.problem
    # every ODE argument checked first, naming it (as `solve` checks them)
    nz = problem.n + 1 + constraint_rows(problem)  # z = (x, 1, the held multipliers)
    options = ODEOptions(
        solver=solver,
        stepsize_controller=stepsize_controller,
        adjoint=step_checkpointed(
            adjoint, max_steps, nz * nz + 2, len(problem.stages), problem.x0.dtype.itemsize
        ),
        dt0=dt0,
        max_steps=max_steps,
        dense=False,
        throw=throw,
    )
    refuse_backsolve(
        adjoint,
        "the moments",
        "they save each stage at its grid times and its last step (`SaveAt(subs=...)`)",
        "the default `RecursiveCheckpointAdjoint()`, or `DirectAdjoint()`",
    )
    check_tolerances(problem.x0.dtype, stepsize_controller)
    # throw=False: a failed plan's code is the result (per element under jax.vmap)
    plan = check_plan(plan, "its policy has no moments", options.throw)
    if ts is not None:  # checked here, outside jit, while the values are visible
        ts = checked_grid(ts, problem.t0, problem.stages[-1].t1)
    check_dense(plan)  # a clear error now if the plan has no dense solution
    fields, constraint_pieces = _moments(plan, ts, options, policy, _stacked_runs(plan, policy))
    residuals, output_variance = [], []
    for piece in constraint_pieces:  # per stage; a run's cut after the program
        for r, v in unstack(piece) if isinstance(piece, Stacked) else [piece]:
            residuals.append(r)
            output_variance.append(v)
    second, slack = bound_values(problem, fields["mean"], fields["cov"])
    return Moments(
        **fields,
        residuals=tuple(residuals),
        output_variance=tuple(output_variance),
        bound_moments=second,
        bound_slacks=slack,
    )


def _moment_runs(plan: Plan, policy: AbstractPolicy) -> list[list[int]]:
    """The stages one scan propagates, forward in time, the first run first; stage by
    stage for a precommitted plan or a policy that holds no multiplier (re-planning)."""
    stages = plan.problem.stages
    if plan.formulation == "precommitted" or not policy.holds_multiplier:
        return [[k] for k in range(len(stages))]
    return [run[::-1] for run in reversed(_runs(stages))]


def _stacked_runs(plan: Plan, policy: AbstractPolicy):
    """Each run's scan inputs stacked before the compiled moments, as the sweep's are
    (`_sweep._stacked_runs`): so the program takes one array per leaf of a run, and its
    compile time does not grow with the run's length. None for a run of at most
    `_runs.SHORT_RUN` stages, and for traced values.

    **Arguments:**

    - `plan`, `policy`: as for [`stochplan_jax.moments`][].

    **Returns:**

    A tuple with one entry per run of `_moment_runs`, or None.
    """
    problem = plan.problem
    if len(problem.stages) <= SHORT_RUN or not all(
        is_concrete(x) for x in jax.tree_util.tree_leaves(plan)
    ):
        return None
    times, out = problem.times, []
    for run in _moment_runs(plan, policy):
        if len(run) <= SHORT_RUN:
            out.append(None)
            continue
        stages, solutions = stack_before_the_program(
            [(problem.stages[k], plan.stages[k]) for k in run]
        )
        a, b = run[0], run[-1] + 1  # the run's stages are consecutive
        first = jnp.asarray([k == 0 for k in run])
        out.append((stages, solutions, times[a:b], times[a + 1 : b + 1], first))
    return tuple(out)


@filter_jit
def _moments(plan: Plan, ts, options: ODEOptions, policy: AbstractPolicy, prestacked):
    """The compiled moments: `(fields, constraint_pieces)`, the [`Moments`][] fields but
    the per-stage `residuals` and `output_variance`, which `constraint_pieces` holds per
    stage, or for a constrained run as one [`Stacked`][] (cut by `moments` after the
    program, so that the program does not cut it per stage). `prestacked`: from
    `_stacked_runs`, or None."""
    problem = plan.problem
    n, dtype = problem.n, problem.x0.dtype
    times = problem.times
    xh0 = hat(problem.x0)
    n_grid = 0 if ts is None else ts.shape[0]
    # carry: E{xhat xhat^T} at the last waypoint, M = E{z z^T}, the grid moments, result
    carry = (
        jnp.outer(xh0, xh0),
        None,
        jnp.zeros((n_grid, n), dtype),
        jnp.zeros((n_grid, n, n), dtype),
        plan.result,  # successful, unless a failed plan was let through (throw=False)
    )
    pieces = []  # per single stage its outputs, per run one Stacked of them
    for r, run in enumerate(_moment_runs(plan, policy)):
        if len(run) == 1:
            k = run[0]
            args = (problem.stages[k], plan.stages[k], times[k], times[k + 1], k == 0)
            carry, out = _stage_moments(carry, args, ts, options, policy)
            pieces.append(out)
        else:
            inputs = None if prestacked is None else prestacked[r]
            carry, run_outs = _run_moments(plan, run, carry, ts, options, policy, inputs)
            pieces.append(run_outs)
    _, _, ts_mean, ts_cov, result = carry

    def per_stage(name):  # one array, the first stage first
        return jnp.concatenate(
            [p.arrays[name] if isinstance(p, Stacked) else p[name][None] for p in pieces]
        )

    running, penalties = per_stage("running"), per_stage("penalty")
    constraint_pieces = []  # (residual, output_variance) per stage, or a run's Stacked
    for p in pieces:
        if not isinstance(p, Stacked):
            constraint_pieces.append((p["residual"], p["output_variance"]))
        elif p.arrays["residual"] is None:  # the run's stages have no constraint
            constraint_pieces.extend([(None, None)] * len(p))
        else:
            arrays = (p.arrays["residual"], p.arrays["output_variance"])
            constraint_pieces.append(Stacked(arrays, (None, None)))
    fields = dict(
        times=times,
        mean=jnp.concatenate([xh0[:n][None], per_stage("mean")]),
        cov=jnp.concatenate([jnp.zeros((1, n, n), dtype), per_stage("cov")]),
        running_cost=running,
        penalty_cost=penalties,
        energy=per_stage("energy"),
        expected_cost=jnp.sum(running) + jnp.sum(penalties),
        ts_mean=None if ts is None else ts_mean,
        ts_cov=None if ts is None else ts_cov,
    )
    # never a success with an expected cost or a moment that overflowed (the plan's
    # own values are finite: `solve` reports those)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(fields)]))
    overflow = ~finite & (result == RESULTS.successful)
    if options.throw:
        fields = eqx.error_if(fields, overflow, _MOMENTS_OVERFLOW)
    result = RESULTS.where(overflow, RESULTS.non_finite, result)
    # after a failure (throw=False) no value is a plausible number: the stages after it
    # were not integrated
    failed = result != RESULTS.successful
    fields, constraint_pieces = jax.tree_util.tree_map(
        lambda a: jnp.where(failed, jnp.nan, a), (fields, constraint_pieces)
    )
    return dict(fields, times=times, ts=ts, result=result), constraint_pieces


_MOMENTS_OVERFLOW = (
    "the moments came out infinite or NaN (the expected cost, the energy, a mean or a "
    "covariance) from a plan whose values are finite: they are beyond what float64 can "
    "carry. Likely causes: a state, control or cost so large that its square overflows "
    "(above about 1e154), e.g. a control scale with `R` near 1e-300. Scale the problem: "
    "choose units that bring the state, the control and the targets near 1. Pass "
    "`throw=False` to get `moments.result` instead of this error."
)


def _stage_moments(carry, args, ts, options: ODEOptions, policy: AbstractPolicy):
    """Propagate the moments over one stage; return the new carry and its outputs."""
    S, M, ts_mean, ts_cov, result = carry
    stage, sol, ta, tb, is_first = args
    n, dtype = S.shape[0] - 1, S.dtype
    # a policy of the current state alone (re-planning) holds no multiplier, and may
    # stop short of a constrained waypoint, where its gain is unbounded
    cutoff = None if policy.holds_multiplier else policy.waypoint_cutoff()
    cut = cutoff is not None and stage.constraint is not None
    loop_fn, zero = policy.loop, jnp.zeros((), dtype)
    # the stage's end in s, or 0 after a failure (a failed plan let through by
    # throw=False, or an earlier stage): no number of steps makes NaN finite, and one
    # element's max_steps would hold up a whole jax.vmap batch
    one = jnp.where(result == RESULTS.successful, 1.0, zero)
    end = one
    if not policy.holds_multiplier:  # z = xhat: no held multiplier
        M = S
        if cut:  # W -> 0 at the waypoint: stop short of it
            end = one * (1 - cutoff)
    elif sol.segment_start:  # the multiplier is reset from X(t_k)
        T = _reset_map(sol.multiplier_map, n, dtype)
        M = T @ S @ T.T
    else:  # the multiplier is held: its first p_k entries (precommitted: fewer ahead)
        M = _keep_multipliers(M, n, held_multipliers(sol))
    length = tb - ta
    if ts is None:
        save = one[None]
    else:  # the grid in the stage's normalised time, and its end
        save = jnp.append(jnp.clip((ts - ta) / length, 0.0, one), one)
    source = coefficient_source(stage)

    # `dt0` is in t: in s it is |dt0| / L on the whole stage, on both of its pieces
    # when a cutoff splits it (the pieces are in the same s)
    dt0 = None if options.dt0 is None else abs(options.dt0) / length

    def integrate(M, s0, s1, save_s, loop_fn):
        """(M, cost, energy) at `save_s` from s0 to s1, and the solve's result code."""
        args = (sol, source, ta, length, loop_fn)
        ode = dfx.diffeqsolve(
            dfx.ODETerm(_moment_rhs),
            options.solver,
            t0=s0,
            t1=s1,
            dt0=dt0,
            y0=(M, zero, zero),
            args=args,
            # the last accepted state too: what tells an overflow or a stiff stage from
            # a solve that needed more steps
            saveat=dfx.SaveAt(subs=[dfx.SubSaveAt(ts=save_s), dfx.SubSaveAt(t1=True)]),
            stepsize_controller=with_knots(
                options.stepsize_controller, stage_knots(stage, ta, length)
            ),
            adjoint=options.adjoint,
            max_steps=options.max_steps,
            throw=False,  # raised below, with its cause
        )
        s_last = ode.ts[1][-1]
        y_last = jax.tree.map(lambda y: y[-1], ode.ys[1])
        rate = _moment_rhs(s_last, y_last, args)
        covered = (s_last - s0) / jnp.where(s1 > s0, s1 - s0, 1.0)
        code = classify_failure(RESULTS.promote(ode.result), y_last, rate, covered)
        ys = ode.ys[0]
        if options.throw:
            ys = code.error_if(ys, code != RESULTS.successful)
        return ys, code

    ys, code = integrate(M, zero, end, jnp.minimum(save, end), loop_fn)
    result = RESULTS.where(result == RESULTS.successful, code, result)
    Ms = ys[0]
    M = Ms[-1]
    running, energy = ys[1][-1], ys[2][-1]
    if cut:
        # the last delta L: hold the multiplier re-solved at the cutoff (the optimal
        # policy from there on), so E{C X(t_{k+1}) | X(cutoff)} = alpha exactly
        _, Nh_c, W_c, _ = sol._dense_at(end * length)  # unchecked: no run-time check
        T = _reset_map(jnp.linalg.solve(W_c, Nh_c.T), n, dtype)
        tail, code = integrate(
            T @ M @ T.T, end, one, jnp.clip(save, end, one).at[-1].set(one), optimal_loop
        )
        result = RESULTS.where(result == RESULTS.successful, code, result)
        idx = jnp.array([*range(n), n + T.shape[0] - n - 1])
        tail_Ms = tail[0][:, idx][:, :, idx]
        Ms = jnp.where((save < end)[:, None, None], Ms, tail_Ms)
        Ms = Ms.at[-1].set(tail_Ms[-1])
        M = Ms[-1]
        running, energy = running + tail[1][-1], energy + tail[2][-1]
    idx = jnp.array([*range(n), M.shape[-1] - 1])
    S = M[idx][:, idx]
    mean = S[:n, n]
    cov = S[:n, :n] - jnp.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    out = dict(mean=mean, cov=cov, running=running, energy=energy)
    out["penalty"] = jnp.zeros((), dtype)
    if stage.penalty is not None:
        form = penalty_form(stage.penalty.weight, hat_output(*stage.penalised_output()))
        out["penalty"] = jnp.sum(form * S)
    out["residual"] = out["output_variance"] = None
    if stage.constraint is not None:
        C = stage.constraint.C
        out["residual"] = C @ mean - stage.constraint.alpha
        out["output_variance"] = C @ cov @ C.T
    if ts is not None:
        grid_mean = Ms[:-1, :n, -1]
        grid_cov = Ms[:-1, :n, :n] - grid_mean[:, :, None] * grid_mean[:, None, :]
        inside = jnp.where(is_first, ts >= ta, ts > ta) & (ts <= tb)
        ts_mean = jnp.where(inside[:, None], grid_mean, ts_mean)
        ts_cov = jnp.where(inside[:, None, None], grid_cov, ts_cov)
    return (S, M, ts_mean, ts_cov, result), out


def _run_moments(plan, run, carry, ts, options, policy, prestacked=None):
    """`_stage_moments` over a run of structurally identical stages (forward in time),
    with one scan; its outputs as one [`Stacked`][]. `prestacked`: the run's inputs
    stacked before the program (see `_stacked_runs`), or None."""
    problem = plan.problem
    times = problem.times
    if carry[1] is None or plan.stages[run[0]].segment_start:
        # the M coming in is replaced at the segment start: give it the run's shape
        Lam = plan.stages[run[0]].multiplier_map
        nz = problem.n + 1 + (0 if Lam is None else Lam.shape[0])
        carry = (carry[0], jnp.zeros((nz, nz), carry[0].dtype), *carry[2:])
    xs = [
        (problem.stages[k], plan.stages[k], times[k], times[k + 1], jnp.asarray(k == 0))
        for k in run
    ]

    def body(carry, x):
        return _stage_moments(carry, x, ts, options, policy)

    return _scan_trees(body, carry, xs, stacked=True, prestacked=prestacked)
