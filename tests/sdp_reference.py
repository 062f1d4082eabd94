"""An independent convex transcription of the precommitted problem in second moments.

This module shares no code with `stochplan_jax`: it reads only the public fields of a
`Problem` (`x0`, `t0`, and per stage `t1, A, B, c, G, H, G0, Q, S, R, q, r, rho`,
`constraint.C/alpha`, `penalty.weight/C/beta`, and each bound's `C`, `beta` and `bound`,
or `radius`, `probability` and the method of a chance constraint), and solves the
problem with cvxpy and Clarabel.

With $\\xi = (x, u, 1)$ and $Z(t) = E\\{\\xi \\xi^T\\} \\succeq 0$, everything is linear in
$Z$: the running cost $\\mathrm{tr}(L Z)$ with $L = [[Q, S, q], [S^T, R, r], [q^T, r^T,
\\rho]]$; the dynamics of $M = E\\{\\hat x \\hat x^T\\}$, $\\hat x = (x, 1)$: with
$dx = F \\xi\\,dt + \\sum_a \\xi_a D_a\\,dZ$, $F = [A, B, c]$, $D = (G_1..G_n, H_1..H_m,
G_0)$,

$$M' = \\hat F Z \\hat P^T + \\hat P Z \\hat F^T + \\begin{bmatrix} \\sum_{ab} Z_{ab} D_a D_b^T
& 0 \\\\ 0 & 0\\end{bmatrix},$$

($\\hat F = [F; 0]$, $\\hat P$ picks $\\hat x$ out of $\\xi$); the waypoint means, the
penalties and the bounds at $t_{k+1}$ are linear in $M(t_{k+1})$, and a matrix bound is
a linear matrix inequality. On each stage a uniform grid carries one $Z_i \\succeq 0$ per
node and one per interval's midpoint; the dynamics are collocated by Hermite-Simpson
(the midpoint's $M$ the cubic interpolant's, the step Simpson's rule) and the running
cost integrated by Simpson's rule (error $O(h^4)$), and [`richardson`][] extrapolates
two grids ($h$ and $h/2$).
Relaxing the policy to any $Z \\succeq 0$ loses nothing (math notes 11): the optimum is
the precommitted optimum over all policies.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np
from scipy.special import ndtri


def _array(x: Any, t: float) -> np.ndarray | None:
    if x is None:
        return None
    if callable(x) and not hasattr(x, "shape"):
        raise ValueError("the transcription takes constant coefficients only")
    return np.asarray(x, dtype=float)


def _bound_value(bound: Any) -> tuple[np.ndarray, np.ndarray, Any]:
    """`(C, beta, b)` of a bound: its own `bound`, or a chance constraint's bound by
    Markov, Cantelli or the Gaussian quantile (written out here from the inequalities)."""
    C, beta = np.asarray(bound.C, float), np.asarray(bound.beta, float)
    if hasattr(bound, "radius"):
        r, p = float(bound.radius), float(bound.probability)
        if bound.bound == "markov":  # P(|Y - beta| >= r) <= E|Y - beta|^2 / r^2
            b = (1 - p) * r**2
        elif bound.bound == "cantelli":  # P(Y - mu <= -r) <= var / (var + r^2)
            b = (1 - p) * r**2 / p
        else:  # P(|Y - beta| < r) = 2 Phi(r / sigma) - 1 for a Gaussian Y of mean beta
            b = (r / ndtri((1 + p) / 2)) ** 2
        return C, beta, b
    return C, beta, np.asarray(bound.bound, float)


def _noise_map(G: np.ndarray, H: np.ndarray | None, G0: np.ndarray | None, n: int, m: int):
    """The matrix T with vec(sum_ab Z_ab D_a D_b^T) = T vec(Z) (column-major vec)."""
    d = G.shape[2]
    D = np.zeros((n + m + 1, n, d))
    D[:n] = G
    if H is not None:
        D[n : n + m] = H
    if G0 is not None:
        D[n + m] = G0
    # out[i, j] = sum_ab Z[a, b] D[a, i, :] . D[b, j, :]
    K = np.einsum("aic,bjc->ijab", D, D)  # (n, n, nx, nx)
    nx = n + m + 1
    # vec(out) index i + n j; vec(Z) index a + nx b
    return K.transpose(1, 0, 3, 2).reshape(n * n, nx * nx)


def _UPPER(n: int) -> np.ndarray:
    """The rows of vec(X) (column-major, X of size n + 1) on the upper triangle of X but
    its last diagonal entry."""
    rows, cols = np.triu_indices(n + 1)
    keep = ~((rows == n) & (cols == n))
    index = (rows + (n + 1) * cols)[keep]
    return np.eye((n + 1) ** 2)[index]


def sdp_value(problem: Any, nodes: int | list[int], verbose: bool = False) -> dict:
    """The precommitted optimum on a grid of `nodes` intervals per stage.

    **Arguments:**

    - `problem`: a `stochplan_jax.Problem` with constant coefficients.
    - `nodes`: intervals per stage (one number for all, or one per stage).

    **Returns:**

    `{"value", "second_moments"}`: the optimal expected cost, and per bound (stage by
    stage) its second moment at the optimum (a scalar, or the matrix).
    """
    x0 = np.asarray(problem.x0, float)
    n = x0.shape[0]
    stages = problem.stages
    counts = [nodes] * len(stages) if np.isscalar(nodes) else list(nodes)
    constraints, cost = [], 0.0
    t_start = float(problem.t0)
    M_prev = None
    bound_exprs = []
    for k, stage in enumerate(stages):
        t_end = float(stage.t1)
        A = _array(stage.A, t_end)
        B = _array(stage.B, t_end)
        m = B.shape[1]
        nx = n + m + 1
        c = _array(stage.c, t_end)
        c = np.zeros(n) if c is None else c
        G = _array(stage.G, t_end)
        H, G0 = _array(stage.H, t_end), _array(stage.G0, t_end)
        Q, S, R = (_array(getattr(stage, f), t_end) for f in ("Q", "S", "R"))
        q, r, rho = (_array(getattr(stage, f), t_end) for f in ("q", "r", "rho"))
        L = np.zeros((nx, nx))
        L[:n, :n], L[:n, n : n + m], L[n : n + m, :n] = Q, S, S.T
        L[n : n + m, n : n + m] = R
        L[:n, -1] = L[-1, :n] = q
        L[n : n + m, -1] = L[-1, n : n + m] = r
        L[-1, -1] = float(rho)
        F = np.zeros((n + 1, nx))
        F[:n, :n], F[:n, n : n + m], F[:n, -1] = A, B, c
        P = np.zeros((n + 1, nx))  # picks xhat = (x, 1) out of xi = (x, u, 1)
        P[:n, :n] = np.eye(n)
        P[n, -1] = 1.0
        T = _noise_map(G, H, G0, n, m)
        E = np.zeros((n + 1, n))
        E[:n] = np.eye(n)
        N = counts[k]
        h = (t_end - t_start) / N
        Z = [cp.Variable((nx, nx), PSD=True) for _ in range(N + 1)]
        Zmid = [cp.Variable((nx, nx), PSD=True) for _ in range(N)]

        def rate(Zi, T=T, F=F, P=P, E=E):
            noise = cp.reshape(T @ cp.vec(Zi, order="F"), (n, n), order="F")
            drift = F @ Zi @ P.T
            return drift + drift.T + E @ noise @ E.T

        rates = [rate(Zi) for Zi in Z]
        mid_rates = [rate(Zi) for Zi in Zmid]
        for Zi in Z + Zmid:
            constraints.append(Zi[-1, -1] == 1)
        M = [P @ Zi @ P.T for Zi in Z]
        Mmid = [P @ Zi @ P.T for Zi in Zmid]
        # each equation of M once: its upper triangle, less the constant entry (1 = 1),
        # so that the equality constraints have full row rank

        def upper(X):
            return _UPPER(n) @ cp.vec(X, order="F")

        if M_prev is None:
            xh0 = np.append(x0, 1.0)
            constraints.append(upper(M[0]) == _UPPER(n) @ np.outer(xh0, xh0).ravel(order="F"))
        else:
            constraints.append(upper(M[0] - M_prev) == 0)
        for i in range(N):
            # Hermite-Simpson: the midpoint state by cubic interpolation, the step by
            # Simpson's rule (fourth order)
            hermite = (M[i] + M[i + 1]) / 2 + (h / 8) * (rates[i] - rates[i + 1])
            constraints.append(upper(Mmid[i] - hermite) == 0)
            simpson = (h / 6) * (rates[i] + 4 * mid_rates[i] + rates[i + 1])
            constraints.append(upper(M[i + 1] - M[i] - simpson) == 0)
        weights = np.full(N + 1, h / 3)
        weights[[0, -1]] = h / 6
        cost = cost + sum(w * cp.trace(L @ Zi) for w, Zi in zip(weights, Z, strict=True))
        cost = cost + sum((2 * h / 3) * cp.trace(L @ Zi) for Zi in Zmid)
        Mend = M[-1]
        if stage.constraint is not None:
            Cc, alpha = np.asarray(stage.constraint.C, float), np.asarray(stage.constraint.alpha, float)
            constraints.append(Cc @ Mend[:n, n] == alpha)
        if stage.penalty is not None:
            own = stage.penalty.C is not None
            Cp = np.asarray(stage.penalty.C if own else stage.constraint.C, float)
            bp = np.asarray(stage.penalty.beta if own else stage.constraint.alpha, float)
            Chat = np.hstack([Cp, -bp[:, None]])
            W = np.asarray(stage.penalty.weight, float)
            W = W * np.eye(Cp.shape[0]) if W.ndim == 0 else W
            cost = cost + cp.trace((Chat.T @ W @ Chat) @ Mend)
        for bound in getattr(stage, "bounds", ()):
            Cb, bb, b = _bound_value(bound)
            Chat = np.hstack([Cb, -bb[:, None]])
            second = Chat @ Mend @ Chat.T
            if np.ndim(b) == 0:
                expr = cp.trace(second)
                constraints.append(expr <= float(b))
            else:
                expr = second
                constraints.append(0.5 * (expr + expr.T) << b)
            bound_exprs.append(expr)
        M_prev = Mend
        t_start = t_end
    prob = cp.Problem(cp.Minimize(cost), constraints)
    prob.solve(
        solver=cp.CLARABEL,
        verbose=verbose,
        tol_gap_abs=1e-11,
        tol_gap_rel=1e-11,
        tol_feas=1e-11,
        max_iter=400,
    )
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"the transcription did not solve: {prob.status}")
    return {
        "value": float(prob.value),
        "status": prob.status,
        "second_moments": [np.asarray(e.value) for e in bound_exprs],
    }


def richardson(problem: Any, nodes: int) -> dict:
    """The optimum extrapolated from grids of `nodes` and `2 nodes` intervals per stage.

    Hermite-Simpson's error is $O(h^4)$, so $(16 V_{h/2} - V_h)/15$; `error` is the
    difference between the two grids' values (the coarse grid's error is about 16/15 of
    it, the extrapolation's much smaller where the grids are resolved).
    """
    coarse, fine = sdp_value(problem, nodes), sdp_value(problem, 2 * nodes)
    value = (16 * fine["value"] - coarse["value"]) / 15
    moments = [(16 * f - c) / 15 for f, c in zip(fine["second_moments"], coarse["second_moments"], strict=True)]
    return {
        "value": value,
        "coarse": coarse["value"],
        "fine": fine["value"],
        "error": abs(fine["value"] - coarse["value"]),
        "second_moments": moments,
    }
