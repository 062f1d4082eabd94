"""The closed loop on one stage as a linear system in $z = (x, \\lambda, 1)$."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._augmented import Coefficients
from ._small_products import matmul as mm
from ._solution import StageSolution, stage_gains


class ClosedLoop(eqx.Module):
    """The optimal policy's closed loop at one time, in $z = (x, \\lambda, 1)$.

    With the held multiplier $\\lambda$ (absent without a constraint ahead):

    - `F`: the drift, $A x + B u + c = F z$, shape `(n, nz)`;
    - `Uu`: the control, $u = U_u z$, shape `(m, nz)`;
    - `cost`: the running cost $\\sigma = z^T \\Sigma_z z$, shape `(nz, nz)`
      (symmetric), with `nz = n + p + 1`.
    """

    F: Float[Array, "n nz"]
    Uu: Float[Array, "m nz"]
    cost: Float[Array, "nz nz"]


def optimal_loop(sol: StageSolution, c: Coefficients, offset) -> ClosedLoop:
    """The [`ClosedLoop`][] of stage solution `sol` at `offset` $= t - t_k$ into the stage.

    A time within a stage is carried as its offset from the stage's start $t_k$ (see
    `StageSolution._dense_at`): $t_k + \\tau$ would lose the digits of $\\tau$ at a large
    $t_k$. Only the coefficients are evaluated at the absolute time.

    **Arguments:**

    - `sol`: the stage's solution (dense).
    - `c`: the stage's coefficients at $t = t_k + $ `offset`.
    - `offset`: the time since the stage's start.

    **Returns:**

    The [`ClosedLoop`][].
    """
    n = c.A.shape[0]
    K, L = stage_gains(sol, c, offset)
    parts = [-K[:, :n]] + ([] if L is None else [-L]) + [-K[:, n:]]
    return _loop(c, jnp.concatenate(parts, axis=1))


def replanning_loop(sol: StageSolution, c: Coefficients, offset) -> ClosedLoop:
    r"""The closed loop of the re-planning policy, in $z = \hat x = (x, 1)$.

    The multiplier is re-solved from the current state at every instant,
    $\lambda(t) = W(t)^{-1} \hat N(t)^T \hat x(t)$, so
    $u = -M^{-1}(\hat B^T(\hat P + \hat N W^{-1} \hat N^T) + \hat S^T + \hat\Gamma(P)^T)\hat x$
    with $M = R + \Lambda(P)$: the paper's "equivalent feedback form" (there $M = R$ and
    $\hat\Gamma = 0$). Its gain grows like $1/(t_{k+1} - t)$ towards a
    constrained waypoint, where $W \to 0$.

    **Arguments:**

    - `sol`: the stage's solution (dense, stagewise).
    - `c`: the stage's coefficients at $t = t_k + $ `offset`.
    - `offset`: the time since the stage's start (as for [`optimal_loop`][]), before
      the stage's end if a constraint ends it.

    **Returns:**

    The [`ClosedLoop`][], with `nz = n + 1`.
    """
    K, L = stage_gains(sol, c, offset)
    if L is not None:
        _, Nh, W, _ = sol._dense_at(offset)  # unchecked: no run-time check in the program
        K = K + L @ jnp.linalg.solve(W, Nh.T)
    return _loop(c, -K)


def noise_map(c: Coefficients, Uu: Float[Array, "m nz"]) -> Float[Array, "nz n d"]:
    r"""The closed loop's noise as linear in $z$: $\sigma = \sum_k z_k D_k$.

    With $u = U_u z$, $\sigma(x, u) = \sum_i x_i G_i + \sum_j u_j H_j + G_0$ gives
    $D_k = [k < n] G_k + \sum_j (U_u)_{jk} H_j + [k = n_z - 1] G_0$ (the last component
    of $z$ is the constant 1).

    **Arguments:**

    - `c`: the coefficients at the time.
    - `Uu`: the control map $u = U_u z$ of the [`ClosedLoop`][].

    **Returns:**

    `D`, shape `(nz, n, d)`.
    """
    n, nz = c.A.shape[0], Uu.shape[1]
    D = jnp.zeros((nz, *c.G.shape[1:]), Uu.dtype).at[:n].set(c.G)
    if c.H is not None:
        D = D + jnp.einsum("jk,jad->kad", Uu, c.H)
    if c.G0 is not None:
        D = D.at[-1].add(c.G0)
    return D


def _loop(c: Coefficients, Uu) -> ClosedLoop:
    """Drift, control and cost matrices in $z$ from the control map $u = U_u z$."""
    n = c.A.shape[0]
    nz = Uu.shape[1]
    Ex = jnp.eye(n, nz, dtype=Uu.dtype)
    F = jnp.pad(c.A, ((0, 0), (0, nz - n))) + mm(c.B, Uu)
    if c.c is not None:  # the affine drift, on the constant component of z
        F = F.at[:, -1].add(c.c)
    # sigma = y^T Sigma y with y = (x, u, 1) = U z
    U = jnp.concatenate([Ex, Uu, jnp.eye(1, nz, nz - 1, dtype=Uu.dtype)], axis=0)
    Sigma = jnp.block(
        [
            [c.Q, c.S, c.q[:, None]],
            [c.S.T, c.R, c.r[:, None]],
            [c.q[None, :], c.r[None, :], c.rho[None, None]],
        ]
    )
    cost = mm(U.T, mm(Sigma, U))
    return ClosedLoop(F, Uu, 0.5 * (cost + cost.T))


# Transitional (issue 14): `monte_carlo` still names its policy by a string. Once it
# takes the objects of `_policies` (and calls `_policies.check_policy`), remove these two.
