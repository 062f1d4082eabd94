"""Shared test helpers: random problems and an independent numpy Euler-Maruyama loop."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import stochplan_jax as sp


def random_problem(
    seed: int,
    n: int,
    m: int,
    d: int,
    n_stages: int,
    *,
    constraint_ranks: list[int] | None = None,
    per_stage_dynamics: bool = True,
    cross_terms: bool = True,
) -> sp.Problem:
    """A random well-scaled problem; controllable with probability one.

    `constraint_ranks[k]` is the number of constrained outputs of stage k (0: none).
    """
    rng = np.random.default_rng(seed)
    ranks = constraint_ranks if constraint_ranks is not None else [
        int(rng.integers(0, n + 1)) for _ in range(n_stages)
    ]

    def dynamics():
        A = 0.5 * rng.standard_normal((n, n))
        B = rng.standard_normal((n, m)) + 0.3 * np.eye(n, m)
        G = 0.3 * rng.standard_normal((n, n, d))
        Lf = rng.standard_normal((n + m, n + m)) * 0.4
        big = Lf @ Lf.T
        Q = big[:n, :n]
        S = big[:n, n:] if cross_terms else np.zeros((n, m))
        R = big[n:, n:] + np.eye(m)
        q = 0.2 * rng.standard_normal(n) if cross_terms else np.zeros(n)
        r = 0.2 * rng.standard_normal(m) if cross_terms else np.zeros(m)
        rho = float(rng.uniform(0, 0.5)) if cross_terms else 0.0
        return dict(A=A, B=B, G=G, Q=Q, S=S, R=R, q=q, r=r, rho=rho)

    shared = dynamics()
    t, stages = 0.0, []
    for k in range(n_stages):
        t += float(rng.uniform(0.5, 1.2))
        coeffs = dynamics() if per_stage_dynamics else shared
        p = ranks[k]
        constraint = None
        if p:
            constraint = sp.Constraint(rng.standard_normal((p, n)), rng.standard_normal(p))
        if p and rng.uniform() < 0.5:
            penalty = sp.Penalty(float(rng.uniform(0.1, 2.0)))
        else:
            pp = int(rng.integers(1, n + 1))
            penalty = sp.Penalty(
                float(rng.uniform(0.0, 2.0)), rng.standard_normal((pp, n)), rng.standard_normal(pp)
            )
        stages.append(sp.Stage(t, constraint=constraint, penalty=penalty, **coeffs))
    return sp.Problem(rng.standard_normal(n), 0.0, tuple(stages))


@eqx.filter_jit
def _gains_on_grid(plan, k, ts):
    def one(t):
        K, L = plan.gains(k, t)
        return K, L

    return jax.vmap(one)(ts)


def _coeff(stage, name, t):
    value = getattr(stage, name)
    return np.asarray(value(t) if callable(value) else value)


def euler_maruyama(plan: sp.Plan, n_paths: int, dt: float, seed: int) -> dict:
    """Simulate the optimal stagewise policy with a plain numpy Euler-Maruyama loop.

    The multiplier is recomputed from each path's own X(t_k) at each segment start
    (t0 and every constrained waypoint) and held until the next. Costs use the left-point rule.

    **Returns:**

    `{"x": [X(t_k) samples, (n_paths, n)], "cost": per-path cost (n_paths,)}`.
    """
    rng = np.random.default_rng(seed)
    problem = plan.problem
    x = np.tile(np.asarray(problem.x0), (n_paths, 1))
    cost = np.zeros(n_paths)
    samples = [x.copy()]
    t_start = float(problem.t0)
    for k, stage in enumerate(problem.stages):
        t_end = float(stage.t1)
        steps = max(1, round((t_end - t_start) / dt))
        h = (t_end - t_start) / steps
        ts = t_start + h * np.arange(steps)
        K_all, L_all = _gains_on_grid(plan, k, jnp.asarray(ts))
        K_all = np.asarray(K_all)
        xh = np.concatenate([x, np.ones((n_paths, 1))], axis=1)
        if plan.stages[k].segment_start:  # else: keep the multiplier held so far
            Lam = plan.stages[k].multiplier_map
            lam = None if Lam is None else xh @ np.asarray(Lam).T
        for j, t in enumerate(ts):
            A, B, G = (_coeff(stage, s, t) for s in ("A", "B", "G"))
            Q, S, R = (_coeff(stage, s, t) for s in ("Q", "S", "R"))
            q, r, rho = (_coeff(stage, s, t) for s in ("q", "r", "rho"))
            xh = np.concatenate([x, np.ones((n_paths, 1))], axis=1)
            u = -xh @ K_all[j].T
            if lam is not None:
                u -= lam @ np.asarray(L_all[j]).T
            cost += h * (
                np.einsum("pi,ij,pj->p", x, Q, x)
                + 2 * np.einsum("pi,ij,pj->p", x, S, u)
                + np.einsum("pi,ij,pj->p", u, R, u)
                + 2 * x @ q + 2 * u @ r + rho
            )
            dW = np.sqrt(h) * rng.standard_normal((n_paths, G.shape[2]))
            noise = np.einsum("pi,iac,pc->pa", x, G, dW)
            x = x + h * (x @ A.T + u @ B.T) + noise
        if stage.penalty is not None:
            res = x @ np.asarray(stage.penalty.C).T - np.asarray(stage.penalty.beta)
            cost += float(stage.penalty.weight) * np.sum(res**2, axis=1)
        samples.append(x.copy())
        t_start = t_end
    return {"x": samples, "cost": cost}
