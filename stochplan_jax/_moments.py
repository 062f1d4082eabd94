"""Exact first and second moments of the closed loop under the stagewise policy.

On stage $k$ the vector $z = (x, \\lambda_k, 1)$ obeys the linear SDE
$dz = F(t) z\\,dt + \\sum_i x_i H_i\\,dZ$ with $H_i = [G_i; 0; 0]$, so its second moment
$M = E\\{z z^T\\}$ satisfies $M' = F M + M F^T + \\sum_{ij} M_{ij} H_i H_j^T$ exactly.
At each segment start (the first stage, or after a constrained waypoint) the multiplier
is reset from the realised state, $\\lambda = \\Lambda_k \\hat x$, which maps
$E\\{\\hat x \\hat x^T\\}$ linearly into the next stage's $M$; at a boundary without a
constraint $M$ runs on unchanged.
"""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._augmented import coefficient_source, hat, hat_output
from ._checks import concrete_numpy
from ._custom_types import Scalar, as_float_array
from ._solution import RESULTS, Plan, stage_gains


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
    - `expected_cost`: the policy's total expected cost; equals `plan.value`.
    - `ts`, `ts_mean`, `ts_cov`: the requested grid and the moments on it (None if no
      grid was asked for).
    - `result`: a [`stochplan_jax.RESULTS`][] code.
    """

    times: Float[Array, " N+1"]
    mean: Float[Array, "N+1 n"]
    cov: Float[Array, "N+1 n n"]
    residuals: tuple[Float[Array, " p"] | None, ...]
    output_variance: tuple[Float[Array, "p p"] | None, ...]
    running_cost: Float[Array, " N"]
    penalty_cost: Float[Array, " N"]
    energy: Float[Array, " N"]
    expected_cost: Scalar
    ts: Float[Array, " T"] | None
    ts_mean: Float[Array, "T n"] | None
    ts_cov: Float[Array, "T n n"] | None
    result: RESULTS


def _moment_rhs(t, y, args):
    """$d/dt$ of $(M, \\text{running cost}, \\text{energy})$ on one stage."""
    plan, k, source = args
    M = y[0]
    c = source(t)
    n = c.A.shape[0]
    K, L = stage_gains(plan.stages[k], c, t)
    # u = Uu z with z = (x, lambda, 1)
    parts = [-K[:, :n]] + ([] if L is None else [-L]) + [-K[:, n:]]
    Uu = jnp.concatenate(parts, axis=1)
    nz = Uu.shape[1]
    Ex = jnp.eye(n, nz, dtype=M.dtype)
    F = jnp.zeros((nz, nz), M.dtype).at[:n].set(c.A @ Ex + c.B @ Uu)
    dM = F @ M + M @ F.T
    dM = dM.at[:n, :n].add(c.noise_covariance(M[:n, :n]))
    # the running cost is y^T Sigma y with y = (x, u, 1) = U z
    U = jnp.concatenate([Ex, Uu, jnp.eye(1, nz, nz - 1, dtype=M.dtype)], axis=0)
    Sigma = jnp.block(
        [
            [c.Q, c.S, c.q[:, None]],
            [c.S.T, c.R, c.r[:, None]],
            [c.q[None, :], c.r[None, :], c.rho[None, None]],
        ]
    )
    cost = jnp.sum(Sigma * (U @ M @ U.T))
    energy = jnp.sum(Uu * (Uu @ M))
    return 0.5 * (dM + dM.T), cost, energy


def _reset_map(Lam, n: int, dtype) -> Float[Array, "n+p+1 n+1"]:
    """$z = T \\hat x$ at the start of a stage: $z = (x, \\Lambda \\hat x, 1)$."""
    top = jnp.eye(n, n + 1, dtype=dtype)
    last = jnp.eye(1, n + 1, n, dtype=dtype)
    rows = [top] + ([] if Lam is None else [Lam]) + [last]
    return jnp.concatenate(rows, axis=0)


def _check_grid(ts, t0, tN):
    ts = as_float_array(ts, "ts")
    if ts.ndim != 1:
        raise ValueError(f"`ts` must be a 1-D array of times; got shape {ts.shape}.")
    tv, a, b = concrete_numpy(ts), concrete_numpy(t0), concrete_numpy(tN)
    if tv is not None and a is not None and b is not None:
        if tv.size and (tv.min() < a or tv.max() > b or not (tv[1:] >= tv[:-1]).all()):
            raise ValueError(
                f"`ts` must be non-decreasing times within [t0, t_N] = [{float(a)}, "
                f"{float(b)}]; got {tv.tolist()}."
            )
    return ts


def moments(
    plan: Plan,
    ts: ArrayLike | None = None,
    *,
    solver: dfx.AbstractSolver = dfx.Dopri8(),
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-10, atol=1e-12),
    max_steps: int | None = 4096,
    throw: bool = True,
) -> Moments:
    """Propagate the exact mean and covariance of the closed loop under the plan's policy.

    The multiplier $\\lambda_k$ is computed from the realised $X(t_k)$ at each waypoint
    and held until $t_{k+1}$ (the optimal stagewise policy).

    **Arguments:**

    - `plan`: a [`stochplan_jax.Plan`][] from `solve(..., dense=True)`.
    - `ts`: optional non-decreasing times in $[t_0, t_N]$ at which to report the mean and
      covariance of $X$.
    - `solver`, `stepsize_controller`, `max_steps`, `throw`: passed to diffrax.

    **Returns:**

    A [`stochplan_jax.Moments`][].
    """
    if ts is not None:  # checked here, outside jit, while the values are visible
        ts = _check_grid(ts, plan.problem.t0, plan.problem.stages[-1].t1)
    for sol in plan.stages:
        sol._dense(sol.t1)  # a clear error now if the plan has no dense solution
    return _moments(plan, ts, solver, stepsize_controller, max_steps, throw)


@eqx.filter_jit
def _moments(plan, ts, solver, stepsize_controller, max_steps, throw) -> Moments:
    problem = plan.problem
    n, dtype = problem.n, problem.x0.dtype
    times = problem.times
    xh0 = hat(problem.x0)
    S = jnp.outer(xh0, xh0)  # E{xhat xhat^T} at the current waypoint
    means, covs = [xh0[:n]], [jnp.zeros((n, n), dtype)]
    residuals, out_vars, running, penalties, energies = [], [], [], [], []
    ts_mean = jnp.zeros((0 if ts is None else ts.shape[0], n), dtype)
    ts_cov = jnp.zeros((ts_mean.shape[0], n, n), dtype)
    result = RESULTS.successful
    for k, stage in enumerate(problem.stages):
        ta, tb = times[k], times[k + 1]
        if plan.stages[k].segment_start:  # the multiplier is reset from X(t_k)
            T = _reset_map(plan.stages[k].multiplier_map, n, dtype)
            M = T @ S @ T.T
        save = jnp.array([tb], dtype) if ts is None else jnp.append(jnp.clip(ts, ta, tb), tb)
        zero = jnp.zeros((), dtype)
        sol = dfx.diffeqsolve(
            dfx.ODETerm(_moment_rhs),
            solver,
            t0=ta,
            t1=tb,
            dt0=None,
            y0=(M, zero, zero),
            args=(plan, k, coefficient_source(stage)),
            saveat=dfx.SaveAt(ts=save),
            stepsize_controller=stepsize_controller,
            max_steps=max_steps,
            throw=throw,
        )
        result = RESULTS.where(result == RESULTS.successful, RESULTS.promote(sol.result), result)
        Ms = sol.ys[0]
        idx = jnp.array([*range(n), Ms.shape[-1] - 1])
        M = Ms[-1]
        S = M[idx][:, idx]
        mean = S[:n, n]
        cov = S[:n, :n] - jnp.outer(mean, mean)
        means.append(mean)
        covs.append(0.5 * (cov + cov.T))
        running.append(sol.ys[1][-1])
        energies.append(sol.ys[2][-1])
        if stage.penalty is None:
            penalties.append(jnp.zeros((), dtype))
        else:
            Ch = hat_output(stage.penalty.C, stage.penalty.beta)
            penalties.append(stage.penalty.weight * jnp.sum((Ch.T @ Ch) * S))
        if stage.constraint is None:
            residuals.append(None)
            out_vars.append(None)
        else:
            C = stage.constraint.C
            residuals.append(C @ mean - stage.constraint.alpha)
            out_vars.append(C @ covs[-1] @ C.T)
        if ts is not None:
            grid_mean = Ms[:-1, :n, -1]
            grid_cov = Ms[:-1, :n, :n] - grid_mean[:, :, None] * grid_mean[:, None, :]
            lower = (ts >= ta) if k == 0 else (ts > ta)
            inside = lower & (ts <= tb)
            ts_mean = jnp.where(inside[:, None], grid_mean, ts_mean)
            ts_cov = jnp.where(inside[:, None, None], grid_cov, ts_cov)
    running, penalties = jnp.stack(running), jnp.stack(penalties)
    return Moments(
        times=times,
        mean=jnp.stack(means),
        cov=jnp.stack(covs),
        residuals=tuple(residuals),
        output_variance=tuple(out_vars),
        running_cost=running,
        penalty_cost=penalties,
        energy=jnp.stack(energies),
        expected_cost=jnp.sum(running) + jnp.sum(penalties),
        ts=ts,
        ts_mean=None if ts is None else ts_mean,
        ts_cov=None if ts is None else ts_cov,
        result=result,
    )
