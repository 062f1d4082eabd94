"""The backward sweep of Prop. 2.3 (augmented form (2.7), corrected per the notes)."""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._augmented import coefficients, hat, hat_output
from ._custom_types import Scalar
from ._problem import Problem, Stage
from ._solution import RESULTS, Plan, StageSolution

# A Gramian whose smallest eigenvalue is below this fraction of its largest is treated
# as singular: in float64 the rounding floor of an exactly singular W is ~1e-16.
_GRAMIAN_RCOND = 1e-12


def _riccati_rhs(t: Scalar, y: tuple, stage: Stage) -> tuple:
    """$d/dt$ of $(\\hat P, \\hat N, W)$ on one stage (backward-in-time equations)."""
    c = coefficients(stage, t)
    Ph = y[0]
    PB_S = Ph @ c.Bhat + c.Shat
    K = jnp.linalg.solve(c.R, PB_S.T)  # R^{-1}(Bhat^T Phat + Shat^T)
    dP = c.Ahat.T @ Ph + Ph @ c.Ahat + c.Qhat - PB_S @ K
    dP = -dP.at[:-1, :-1].add(c.Pi(Ph[:-1, :-1]))
    dP = 0.5 * (dP + dP.T)
    if len(y) == 1:
        return (dP,)
    Nh = y[1]
    dN = -(c.Ahat - c.Bhat @ K).T @ Nh
    BN = c.Bhat.T @ Nh
    dW = -BN.T @ jnp.linalg.solve(c.R, BN)
    return dP, dN, 0.5 * (dW + dW.T)


def _gramian_is_singular(W: Float[Array, "p p"]):
    eig = jnp.linalg.eigvalsh(W)
    ok = jnp.all(jnp.isfinite(W)) & (eig[0] > _GRAMIAN_RCOND * jnp.abs(eig[-1]))
    return ~ok


def _sweep_stage(k, stage, t_start, y1, segment_start, constraint_stage, options):
    r"""Integrate stage `k` backward from its end `stage.t1` to `t_start`.

    `y1` holds the values at the stage's end: $(\hat P,)$ or $(\hat P, \hat N, W)$.
    At the start of a segment (the first stage after a constrained waypoint, or the
    first stage) the multiplier map and the cost-to-go matrix are formed; the Gramian is
    checked there, naming `constraint_stage`, the stage whose constraint it serves.
    """
    dt0 = options["dt0"]
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_riccati_rhs),
        options["solver"],
        t0=stage.t1,
        t1=t_start,
        dt0=None if dt0 is None else -abs(dt0),
        y0=y1,
        args=stage,
        saveat=dfx.SaveAt(t1=True, dense=options["dense"]),
        stepsize_controller=options["stepsize_controller"],
        adjoint=options["adjoint"],
        max_steps=options["max_steps"],
        throw=options["throw"],
    )
    y0 = tuple(leaf[-1] for leaf in sol.ys)
    Ph0 = y0[0]
    Nh0, W0 = (y0[1], y0[2]) if len(y0) == 3 else (None, None)
    result = RESULTS.promote(sol.result)
    Jhat = Lam = None
    if segment_start:
        Jhat = Ph0
        if Nh0 is not None:
            singular = _gramian_is_singular(W0)
            if options["throw"]:
                W0 = eqx.error_if(W0, singular, f"stages[{constraint_stage}]: " + _SINGULAR_MESSAGE)
            result = RESULTS.where(
                singular & (result == RESULTS.successful), RESULTS.singular_gramian, result
            )
            Lam = jnp.linalg.solve(W0, Nh0.T)
            Jhat = Ph0 + Nh0 @ Lam
        Jhat = 0.5 * (Jhat + Jhat.T)
    return StageSolution(
        t0=t_start,
        t1=stage.t1,
        terminal=y1[0],
        Phat0=Ph0,
        Nhat0=Nh0,
        W0=W0,
        Jhat=Jhat,
        multiplier_map=Lam,
        riccati=sol if options["dense"] else None,
        result=result,
        num_steps=sol.stats["num_steps"],
        segment_start=segment_start,
    )


_SINGULAR_MESSAGE = (
    "the Gramian W(t_k) of this stage's constraint is singular, so the waypoint "
    "E{C X(t_{k+1})} = alpha cannot be reached from every state. Likely causes: the "
    "pair (A, B) is not controllable on the stage; the constraint C asks for an "
    "output that the control cannot move; the stage is too short for the tolerances. "
    "Pass `throw=False` to get `plan.result` instead of this error."
)


def _penalty_matrix(stage: Stage, n: int, dtype) -> Float[Array, "n+1 n+1"]:
    """$w \\hat C(\\beta)^T \\hat C(\\beta)$, or zero without a penalty."""
    if stage.penalty is None:
        return jnp.zeros((n + 1, n + 1), dtype)
    Ch = hat_output(stage.penalty.C, stage.penalty.beta)
    return stage.penalty.weight * Ch.T @ Ch


@eqx.filter_jit
def solve(
    problem: Problem,
    *,
    solver: dfx.AbstractSolver = dfx.Tsit5(),
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-10, atol=1e-12),
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint(),
    dt0: float | None = None,
    max_steps: int | None = 4096,
    dense: bool = True,
    throw: bool = True,
) -> Plan:
    """Solve the stagewise problem by the backward sweep of Prop. 2.3.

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

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `solver`, `stepsize_controller`, `adjoint`, `max_steps`: passed to
      `diffrax.diffeqsolve` for every stage.
    - `dt0`: the initial step size (its magnitude; the sweep runs backward). None lets
      the step-size controller choose; a `ConstantStepSize` needs it.
    - `dense`: keep the dense solution, needed for $P(t)$, the policy and the moments.
      `dense=False` keeps only the values at the waypoints (less memory).
    - `throw`: raise on a singular Gramian or a failed ODE solve; with False, report it
      in `plan.result` and `plan.stages[k].result`.

    **Returns:**

    A [`stochplan_jax.Plan`][].
    """
    options = dict(
        solver=solver,
        stepsize_controller=stepsize_controller,
        adjoint=adjoint,
        dt0=dt0,
        max_steps=max_steps,
        dense=dense,
        throw=throw,
    )
    n, dtype = problem.n, problem.x0.dtype
    stages = problem.stages
    starts = [problem.t0, *(s.t1 for s in stages[:-1])]
    solutions = []
    constraint_stage = None  # the stage whose constraint the current segment serves
    for k in reversed(range(len(stages))):
        stage, pen = stages[k], _penalty_matrix(stages[k], n, dtype)
        if stage.constraint is not None:
            # a constrained waypoint: the next stage starts a segment, jump by J_{k+1}
            Jnext = solutions[-1].Jhat if solutions else jnp.zeros((n + 1, n + 1), dtype)
            Chat = hat_output(stage.constraint.C, stage.constraint.alpha)
            p = Chat.shape[0]
            y1 = (Jnext + pen, Chat.T, jnp.zeros((p, p), dtype))
            constraint_stage = k
        elif solutions:
            # no constraint here: P, N and W run on through the boundary (penalty only)
            nxt = solutions[-1]
            y1 = (nxt.Phat0 + pen,) if nxt.Nhat0 is None else (nxt.Phat0 + pen, nxt.Nhat0, nxt.W0)
        else:
            y1 = (pen,)
        segment_start = k == 0 or stages[k - 1].constraint is not None
        sol = _sweep_stage(k, stage, starts[k], y1, segment_start, constraint_stage, options)
        solutions.append(sol)
    solutions = tuple(reversed(solutions))
    result = RESULTS.successful
    # Report the first failure of the backward sweep (the latest failing stage): the
    # stages before it inherit non-finite terminal values and fail as a consequence.
    for sol in solutions:
        result = RESULTS.where(sol.result != RESULTS.successful, sol.result, result)
    xh0 = hat(problem.x0)
    value = xh0 @ solutions[0].Jhat @ xh0
    return Plan(problem=problem, stages=solutions, value=value, result=result)
