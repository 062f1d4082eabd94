r"""Exact pruning of tails: a tail whose cost-to-go form is dominated is never optimal.

**The argument.** Fix a candidate $j$ of stage $k$ and a tail from stage $k+1$ that may
follow it, with cost-to-go form $\Pi$ at $t_{k+1}$: $J_{k+1}(x) = \hat x^T \Pi \hat x$.
For any prefix (stages $0..k$, ending at candidate $j$), the stagewise value is

$$V(\Pi) = \min_{u} \; E\{\text{prefix cost}(u) + \hat X(t_{k+1})^T \Pi \hat X(t_{k+1})\},$$

the minimum over the prefix's admissible policies, a set that does not depend on $\Pi$.
Each expression is linear in $\Pi$, so $V$ is concave, and monotone in the Loewner
order. Hence if $D = \Pi_T - \sum_i \theta_i \Pi_i$ satisfies
$E\{\hat X^T D \hat X\} \ge 0$ under every prefix policy, for some $\theta$ in the simplex,
then $V(\Pi_T) \ge V(\sum_i \theta_i \Pi_i) \ge \sum_i \theta_i V(\Pi_i) \ge \min_i V(\Pi_i)$:
tail $T$ is never strictly better than the best of the others, for every prefix and every
$x_0$, and can be removed (one at a time, each test against the tails still kept, so a
minimiser always remains).

Two sufficient conditions for $E\{\hat X^T D \hat X\} \ge 0$:

- `"form"`: $D \succeq 0$ (the form dominates a convex combination of the others).
- `"node"` (the default, weaker and still exact): every prefix policy ending at candidate
  $j$ has $E\{C_k X(t_{k+1})\} = \alpha_{k,j}$. Write the mean as
  $\mu = \mu_0 + Z z$ ($\mu_0 = C_k^+ \alpha_{k,j}$, $Z$ a basis of $\ker C_k$) and
  $D = [[E, d], [d^T, e]]$. Then $E\{X^T E X\} \ge \mu^T E \mu$ when $E \succeq 0$, so
  $E \succeq 0$ together with $T^T D T \succeq 0$, $T = [[Z, \mu_0], [0, 1]]$, suffices.
  For $C_k = I$ the second condition compares the forms at the node alone: discrete
  dynamic programming over nodes.

**Finding $\theta$.** Every tail at a stage has the same quadratic block (the Riccati
equation for $P$ and the $N W^{-1} N^T$ jumps do not depend on the targets), so
$E \approx 0$ and the conditions are linear in $\theta$: the linear part of $T^T D T$ must
vanish and its constant be $\ge 0$. A linear programme (scipy's HiGHS) maximises that
margin; its $\theta$ is then certified with the eigenvalues of the actual matrices, with
a relative tolerance `rtol`. A tail is removed only with a certificate; anything the
programme misses (for instance different quadratic blocks) is kept.
"""

import numpy as np
from scipy.optimize import linprog

PRUNINGS = ("node", "form")


def node_frame(C: np.ndarray, alpha: np.ndarray, mode: str) -> np.ndarray:
    """$T = [[Z, \\mu_0], [0, 1]]$ for `"node"`, or the identity for `"form"`."""
    n = C.shape[1]
    if mode == "form":
        return np.eye(n + 1)
    mu0 = np.linalg.lstsq(C, alpha, rcond=None)[0]
    _, s, Vt = np.linalg.svd(C)
    Z = Vt[int(np.sum(s > s[0] * 1e-12)) :].T  # (n, n - p)
    top = np.concatenate([Z, mu0[:, None]], axis=1)
    return np.concatenate([top, np.eye(1, Z.shape[1] + 1, Z.shape[1])], axis=0)


def _certified(M_T, P_T, M, P, theta, tol) -> bool:
    D = M_T - np.einsum("i,iab->ab", theta, M)
    E = P_T - np.einsum("i,iab->ab", theta, P)
    ok = np.linalg.eigvalsh(0.5 * (D + D.T))[0] >= -tol
    return bool(ok and np.linalg.eigvalsh(0.5 * (E + E.T))[0] >= -tol)


def _lp_theta(M_T, M, tol) -> np.ndarray | None:
    """$\\theta$ maximising the constant margin with the linear part matched (to `tol`)."""
    r = len(M)
    g, c = M[:, :-1, -1], M[:, -1, -1]  # linear parts (r, q) and constants (r,)
    # variables (theta, s): maximise s subject to sum theta c + s <= c_T, |theta g - g_T| <= tol
    cost = np.zeros(r + 1)
    cost[-1] = -1.0
    A_ub = [np.concatenate([c, [1.0]])]
    b_ub = [M_T[-1, -1]]
    for a in range(g.shape[1]):
        A_ub += [np.concatenate([g[:, a], [0.0]]), np.concatenate([-g[:, a], [0.0]])]
        b_ub += [M_T[a, -1] + tol, -M_T[a, -1] + tol]
    A_eq = [np.concatenate([np.ones(r), [0.0]])]
    bounds = [(0, None)] * r + [(None, None)]
    res = linprog(
        cost,
        A_ub=np.array(A_ub),
        b_ub=np.array(b_ub),
        A_eq=np.array(A_eq),
        b_eq=[1.0],
        bounds=bounds,
        method="highs",
    )
    if res.status != 0 or -res.fun < -tol:
        return None
    return np.clip(res.x[:r], 0.0, None) / max(np.sum(np.clip(res.x[:r], 0.0, None)), 1e-300)


def prune(forms: np.ndarray, T: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """The indices of the tails kept after removing provably dominated ones.

    **Arguments:**

    - `forms`: the tails' forms $\\Pi_i$ at the waypoint, `(r, n+1, n+1)`, all valid
      after the same candidate.
    - `T`: the frame of [`node_frame`][] (identity: plain form dominance).
    - `rtol`: the certificate's tolerance, relative to the largest entry of the forms.

    **Returns:**

    The sorted indices of the kept tails (never empty).
    """
    forms = np.asarray(forms)
    r = len(forms)
    if r <= 1:
        return np.arange(r)
    M = np.einsum("ai,rab,bc->ric", T, forms, T)
    P = forms[:, :-1, :-1]
    tol = rtol * max(np.max(np.abs(forms)), np.max(np.abs(M)))
    kept = np.ones(r, dtype=bool)
    # the worst at the node's reference point first: the most likely to be dominated
    for i in np.argsort(-M[:, -1, -1], kind="stable"):
        others = np.flatnonzero(kept & (np.arange(r) != i))
        if _dominated(M[i], P[i], M[others], P[others], tol):
            kept[i] = False
    return np.flatnonzero(kept)


def _dominated(M_T, P_T, M, P, tol) -> bool:
    # one other at a time first (a vertex of the simplex): catches duplicates whose
    # linear parts differ by rounding, which the programme's matching would reject
    D = M_T[None] - M
    E = P_T[None] - P
    pair = (np.linalg.eigvalsh(D)[:, 0] >= -tol) & (np.linalg.eigvalsh(E)[:, 0] >= -tol)
    if np.any(pair):
        return True
    if len(M) < 2:
        return False
    theta = _lp_theta(M_T, M, tol)
    return theta is not None and _certified(M_T, P_T, M, P, theta, tol)
