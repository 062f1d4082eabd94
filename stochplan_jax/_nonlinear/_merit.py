"""The merit of a nominal: the expected cost of the linearised model around it under
its deviation plan's feedback, without the feed-forward, plus an exact penalty on the
nominal's waypoint residuals (notes §10)."""

import diffrax as dfx
import jax.numpy as jnp

from .._augmented import coefficients
from .._jit import filter_jit
from .._ode_options import ODEOptions
from .._problem import Problem
from .._solution import Plan, stage_gains
from ._model import NonlinearProblem
from ._nominal import Nominal, across_knots


def residuals(problem: NonlinearProblem, nominal: Nominal) -> list:
    """Each constraint's residual $C_k \\bar x(t_k) - \\alpha_k$ on the nominal."""
    out = []
    for k, stage in enumerate(problem.stages):
        if stage.constraint is not None:
            c = stage.constraint
            out.append(c.C @ nominal.xs[k, -1] - c.alpha)
    return out


@filter_jit
def merit(
    problem: NonlinearProblem,
    nominal: Nominal,
    deviation: Problem,
    plan: Plan,
    options: ODEOptions,
):
    """The merit of `nominal`.

    With $v = -K_x \\xi$ (the plan's feedback on the deviation, its feed-forward and
    multiplier left out) the deviation's mean stays zero and its covariance $\\Sigma$
    follows $\\dot\\Sigma = A_{cl} \\Sigma + \\Sigma A_{cl}^T + G_0 G_0^T +
    \\sum_{ij} \\Sigma_{ij} M_i M_j^T$, $A_{cl} = A - B K_x$,
    $M_i = G_i - \\sum_j (K_x)_{ji} H_j$. The expected cost is then
    $\\int \\ell(t, \\bar x, \\bar u) + \\mathrm{tr}((Q - S K_x - K_x^T S^T + K_x^T R K_x)
    \\Sigma)\\,dt$ plus each penalty's $w(|C \\bar x - \\beta|^2 + \\mathrm{tr}(C^T C
    \\Sigma))$; the merit adds `weight` times the residuals' 1-norm.

    **Arguments:**

    - `problem`, `nominal`: the problem and the nominal.
    - `deviation`, `plan`: the deviation problem around `nominal` and its dense plan.
    - `options`: the ODE options.

    **Returns:**

    `(expected_cost, residual)`: scalars, the residual the 1-norm of every
    constraint's residual.
    """
    n = problem.x0.shape[0]
    dtype = problem.x0.dtype
    Sigma = jnp.zeros((n, n), dtype)
    total = jnp.zeros((), dtype)
    for k, stage in enumerate(problem.stages):
        ts = nominal.times(problem, k)
        t_start = ts[0]
        sol = plan.stages[k]
        dstage = deviation.stages[k]

        def rate(t, y, args, sol=sol, dstage=dstage, t_start=t_start):
            S_, _ = y
            c = coefficients(dstage, t)
            K = stage_gains(sol, c, t - t_start)[0][:, :n]
            Acl = c.A - c.B @ K
            M = c.G
            if c.H is not None:
                M = M - jnp.einsum("ji,jab->iab", K, c.H)
            noise = jnp.einsum("ij,iab,jcb->ac", S_, M, M)
            if c.G0 is not None:
                noise = noise + c.G0 @ c.G0.T
            weight_ = c.Q - c.S @ K - K.T @ c.S.T + K.T @ c.R @ K
            return Acl @ S_ + S_ @ Acl.T + noise, c.rho + jnp.sum(weight_ * S_)

        out = across_knots(rate, ts, (Sigma, jnp.zeros((), dtype)), dfx.SaveAt(t1=True), options)
        Sigma = out.ys[0][-1]
        total = total + out.ys[1][-1]
        end = nominal.xs[k, -1]
        if stage.penalty is not None:
            C, beta = (
                (stage.constraint.C, stage.constraint.alpha)
                if stage.penalty.C is None
                else (stage.penalty.C, stage.penalty.beta)
            )
            gap = C @ end - beta
            total = total + stage.penalty.weight * (gap @ gap + jnp.sum((C.T @ C) * Sigma))
    residual = sum((jnp.sum(jnp.abs(r)) for r in residuals(problem, nominal)), jnp.zeros((), dtype))
    return total, residual
