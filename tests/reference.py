"""A numpy + scipy reference for the backward sweep, in the split form (2.6).

This module is independent of `stochplan_jax`'s internals: it only reads the public
fields of a `Problem` (`x0`, `t0`, and per stage `t1, A, B, G, Q, S, R, q, r, rho`,
`constraint.C`, `constraint.alpha`, `penalty.weight`, `penalty.C`, `penalty.beta`).
It serves both as the test oracle and as the scipy baseline of the benchmarks, so the
right-hand side is written with vectorised numpy and no Python loops.

On stage $k$, from $t_{k+1}$ back to $t_k$, with $K = R^{-1}(B^T P + S^T)$ and
$A_{cl} = A - B K$:

- $P' = -(A^T P + P A + Q + \\Pi(P) - (P B + S) K)$, $\\Pi(P)_{kl} = tr(G_k^T P G_l)$;
- $p' = -(A_{cl}^T p + q - (P B + S) R^{-1} r)$;
- $\\rho' = -(\\rho_c - (r + B^T p)^T R^{-1} (r + B^T p))$;
- with a constraint $E\\{C X(t_{k+1})\\} = \\alpha$: $N' = -A_{cl}^T N$, $N(t_{k+1}) = C^T$;
  $m' = N^T B R^{-1}(B^T p + r)$, $m(t_{k+1}) = -\\alpha$;
  $W' = -N^T B R^{-1} B^T N$, $W(t_{k+1}) = 0$.

With control-dependent noise $\\sum_j u_j H_j dZ$ and additive noise $G_0 dZ$ the Itô
term $tr(\\sigma^T P \\sigma)$ adds, at each $P$, $\\Gamma_{ij} = tr(G_i^T P H_j)$ to $S$,
$\\Lambda_{jl} = tr(H_j^T P H_l)$ to $R$, $tr(G_i^T P G_0)$ to $q_i$, $tr(H_j^T P G_0)$ to
$r_j$ and $tr(G_0^T P G_0)$ to $\\rho$; the equations above then hold with these effective
coefficients (and $R^{-1}$ the inverse of the effective $R$).

The cost-to-go at $t_k$ is $J_k(x) = x^T P x + 2 p^T x + \\rho + (N^T x + m)^T W^{-1}
(N^T x + m)$, which (plus stage $k-1$'s penalty) is stage $k-1$'s terminal value when
stage $k-1$ ends in a constraint. After a boundary without a constraint the multiplier
is not re-planned: $P, p, \\rho$ take the penalty jump only and $N, m, W$ run on.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

_NAMES = ("A", "B", "G", "Q", "S", "R", "q", "r", "rho")
_NOISE = ("H", "G0")  # optional: control-dependent and additive noise


def _effective(c: dict[str, np.ndarray], P: np.ndarray) -> dict[str, np.ndarray]:
    """The coefficients with the P-dependent Itô terms of `H` and `G0` added."""
    if "H" not in c and "G0" not in c:
        return c
    c = dict(c)
    G = c["G"]
    if "H" in c:
        H = c["H"]  # (m, n, d)
        PH = np.einsum("ab,jbd->jad", P, H)
        c["S"] = c["S"] + np.einsum("iad,jad->ij", G, PH)
        R = c["R"] + np.einsum("kad,jad->kj", H, PH)
        c["R"] = 0.5 * (R + R.T)
        if "G0" in c:
            c["r"] = c["r"] + np.einsum("ad,jad->j", c["G0"], PH)
    if "G0" in c:
        G0 = c["G0"]  # (n, d)
        PG0 = P @ G0
        c["q"] = c["q"] + np.einsum("iad,ad->i", G, PG0)
        c["rho"] = c["rho"] + np.sum(G0 * PG0)
    Rinv = np.linalg.inv(c["R"])
    c["Rinv"] = 0.5 * (Rinv + Rinv.T)
    return c


def _is_function(x: Any) -> bool:
    """True for a time-dependent coefficient: a callable that is not an array."""
    return callable(x) and not hasattr(x, "shape")


def _coefficient_getter(stage: Any) -> Callable[[float], dict[str, np.ndarray]]:
    """Return `t -> dict` of the stage's coefficients (and derived R^{-1} terms).

    Constant coefficients are converted (and the derived products formed) once; a
    coefficient that is a function of time is called at every evaluation.
    """
    raw = {k: getattr(stage, k) for k in _NAMES}
    raw |= {k: getattr(stage, k) for k in _NOISE if getattr(stage, k, None) is not None}
    const = {k: np.asarray(v, dtype=float) for k, v in raw.items() if not _is_function(v)}
    funcs = {k: v for k, v in raw.items() if _is_function(v)}

    def derived(c: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(c)
        if "H" in c:  # the control weight R + Lambda(P) depends on P: see `_effective`
            out["AT"] = c["A"].T
            return out
        Rinv = np.linalg.inv(c["R"])
        Rinv = 0.5 * (Rinv + Rinv.T)
        out["Rinv"] = Rinv
        out["BRinv"] = c["B"] @ Rinv  # (n, m)
        out["BRinvBT"] = out["BRinv"] @ c["B"].T  # (n, n)
        out["BRinvr"] = out["BRinv"] @ c["r"]  # (n,)
        out["AT"] = c["A"].T
        return out

    if not funcs:
        fixed = derived(const)
        return lambda t: fixed

    def get(t: float) -> dict[str, np.ndarray]:
        c = dict(const)
        for k, f in funcs.items():
            c[k] = np.asarray(f(t), dtype=float)
        return derived(c)

    return get


def _make_rhs(
    stage: Any, n: int, p: int
) -> tuple[Callable[[float, np.ndarray], np.ndarray], Callable[[np.ndarray], tuple]]:
    """Build the flat right-hand side of one stage and the matching unpacker.

    The flat state is `[P (n*n), p (n), rho (1), N (n*p), m (p), W (p*p)]`, the last
    three blocks present only when `p > 0`.
    """
    coef = _coefficient_getter(stage)
    d = np.asarray(stage.G(float(stage.t1)) if _is_function(stage.G) else stage.G).shape[2]
    # Pi(P)_{kl} = sum_{a,b,c} G[k,a,c] P[a,b] G[l,b,c]; fix the contraction order once.
    dummy_G = np.zeros((n, n, d))
    pi_path = np.einsum_path(
        "kac,ab,lbc->kl", dummy_G, np.zeros((n, n)), dummy_G, optimize="optimal"
    )[0]
    i_P, i_p, i_rho = n * n, n * n + n, n * n + n + 1
    i_N, i_m = i_rho + n * p, i_rho + n * p + p

    def unpack(y: np.ndarray) -> tuple:
        P = y[:i_P].reshape(n, n)
        pv = y[i_P:i_p]
        rho = y[i_p]
        if p == 0:
            return P, pv, rho, None, None, None
        return P, pv, rho, y[i_rho:i_N].reshape(n, p), y[i_N:i_m], y[i_m:].reshape(p, p)

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        P, pv, _, N, _, _ = unpack(y)
        c = _effective(coef(t), P)
        PB_S = P @ c["B"] + c["S"]  # (n, m)
        KT = PB_S @ c["Rinv"]  # K^T, (n, m)
        Pi = np.einsum("kac,ab,lbc->kl", c["G"], P, c["G"], optimize=pi_path)
        dP = -(c["AT"] @ P + P @ c["A"] + c["Q"] + Pi - KT @ PB_S.T)
        dP = 0.5 * (dP + dP.T)
        k1 = c["Rinv"] @ (c["B"].T @ pv + c["r"])  # R^{-1}(B^T p + r), (m,)
        # A_cl^T p - (PB + S) R^{-1} r = A^T p - (PB + S) R^{-1}(B^T p + r)
        dp = -(c["AT"] @ pv + c["q"] - PB_S @ k1)
        drho = -(c["rho"] - (c["r"] + c["B"].T @ pv) @ k1)
        if p == 0:
            return np.concatenate((dP.ravel(), dp, drho[None]))
        BTN = c["B"].T @ N  # (m, p)
        dN = -(c["AT"] @ N - KT @ BTN)  # -A_cl^T N
        dm = BTN.T @ k1  # N^T B R^{-1}(B^T p + r)
        dW = -(BTN.T @ (c["Rinv"] @ BTN))
        dW = 0.5 * (dW + dW.T)
        return np.concatenate((dP.ravel(), dp, drho[None], dN.ravel(), dm, dW.ravel()))

    return rhs, unpack


def _penalty_terms(stage: Any, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The penalty's contribution `(w Cp^T Cp, -w Cp^T beta, w beta^T beta)`."""
    if stage.penalty is None:
        return np.zeros((n, n)), np.zeros(n), 0.0
    w = float(np.asarray(stage.penalty.weight))
    # a penalty without its own C and beta is on the constrained output, centred on alpha
    own = stage.penalty.C is not None
    Cp = np.asarray(stage.penalty.C if own else stage.constraint.C, dtype=float)
    beta = np.asarray(stage.penalty.beta if own else stage.constraint.alpha, dtype=float)
    return w * Cp.T @ Cp, -w * Cp.T @ beta, w * float(beta @ beta)


def reference_solve(
    problem: Any,
    method: str = "DOP853",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    dense_output: bool = False,
) -> dict[str, Any]:
    """Solve the stagewise problem by the split-form backward sweep with scipy.

    **Arguments:**

    - `problem`: a `stochplan_jax.Problem` (only its public fields are read).
    - `method`: the `scipy.integrate.solve_ivp` method ("DOP853", "RK45", "Radau", ...).
    - `rtol`, `atol`: the tolerances passed to `solve_ivp`.
    - `dense_output`: keep `solve_ivp`'s dense output in `"ode"`.

    **Returns:**

    A dict with `value` ($J_0(x_0)$) and per-stage lists (index k is stage k, values at
    $t_k$): `P0, p0, rho0, N0, m0, W0` (the last three None without a constraint),
    `J` (the cost-to-go triple `(P, p, rho)` of $J_k$ where stage k starts a segment,
    else None), `terminal` (the triple at
    $t_{k+1}$ after the jump), `multiplier_map` (`(W^{-1} N^T, W^{-1} m)` so that
    $\\lambda_k = W^{-1} N^T x + W^{-1} m$, or None), `nfev`, `ode` (the `solve_ivp`
    results) and `times`.

    **Raises:**

    `RuntimeError` if an integration fails.
    """
    x0 = np.asarray(problem.x0, dtype=float)
    n = x0.shape[0]
    stages = tuple(problem.stages)
    N_st = len(stages)
    times = [float(np.asarray(problem.t0))] + [float(np.asarray(s.t1)) for s in stages]
    keys = ("P0", "p0", "rho0", "N0", "m0", "W0", "J", "terminal", "multiplier_map", "nfev", "ode")
    out: dict[str, Any] = {k: [None] * N_st for k in keys}
    out["times"] = np.asarray(times)

    # Values at the current stage's end: the next stage's cost-to-go (after a
    # constrained waypoint) or its (P, p, rho) and (N, m, W) at its start (after a
    # boundary without a constraint, where the multiplier is not re-planned).
    J_P, J_p, J_rho = np.zeros((n, n)), np.zeros(n), 0.0
    carry = None
    for k in reversed(range(N_st)):
        stage = stages[k]
        pen_P, pen_p, pen_rho = _penalty_terms(stage, n)
        P1, p1, rho1 = J_P + pen_P, J_p + pen_p, J_rho + pen_rho
        out["terminal"][k] = (P1, p1, rho1)
        blocks = [P1.ravel(), p1, np.array([rho1])]
        pc = 0
        if stage.constraint is not None:
            C = np.asarray(stage.constraint.C, dtype=float)
            alpha = np.asarray(stage.constraint.alpha, dtype=float)
            pc = C.shape[0]
            blocks += [C.T.ravel(), -alpha, np.zeros(pc * pc)]
        elif carry is not None:
            N1, m1, W1 = carry
            pc = N1.shape[1]
            blocks += [N1.ravel(), m1, W1.ravel()]
        rhs, unpack = _make_rhs(stage, n, pc)
        sol = solve_ivp(
            rhs,
            (times[k + 1], times[k]),
            np.concatenate(blocks),
            method=method,
            rtol=rtol,
            atol=atol,
            dense_output=dense_output,
        )
        if sol.status != 0:
            raise RuntimeError(f"stages[{k}]: solve_ivp failed: {sol.message}")
        P, pv, rho, Nm, mv, W = unpack(sol.y[:, -1])
        out["P0"][k], out["p0"][k], out["rho0"][k] = P, pv, float(rho)
        out["N0"][k], out["m0"][k], out["W0"][k] = Nm, mv, W
        out["nfev"][k], out["ode"][k] = sol.nfev, sol
        J_P, J_p, J_rho = P, pv.copy(), float(rho)
        segment_start = k == 0 or stages[k - 1].constraint is not None
        carry = None if (segment_start or not pc) else (Nm, mv, W)
        if segment_start and pc:
            WiNT = np.linalg.solve(W, Nm.T)  # (p, n)
            Wim = np.linalg.solve(W, mv)  # (p,)
            out["multiplier_map"][k] = (WiNT, Wim)
            J_P = J_P + Nm @ WiNT
            J_P = 0.5 * (J_P + J_P.T)
            J_p = J_p + Nm @ Wim
            J_rho = J_rho + float(mv @ Wim)
        out["J"][k] = (J_P, J_p, J_rho) if segment_start else None
    out["value"] = float(x0 @ J_P @ x0 + 2.0 * J_p @ x0 + J_rho)
    return out
