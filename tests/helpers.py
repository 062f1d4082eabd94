"""Shared test helpers: random problems, an independent numpy Euler-Maruyama loop, and the
bad-input tests' small problems, example files and in-process command line."""

import json
from pathlib import Path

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
    penalty_rows: list[int] | None = None,
    penalty_follows: list[bool] | None = None,
    per_stage_dynamics: bool = True,
    cross_terms: bool = True,
    control_noise: bool = False,
    additive_noise: bool = False,
) -> sp.Problem:
    """A random well-scaled problem; controllable with probability one.

    `constraint_ranks[k]` is the number of constrained outputs of stage k (0: none).
    `penalty_rows[k]` is the number of rows of stage k's penalty `C` (where it equals
    `constraint_ranks[k]`, half the seeds give the weight-only penalty that follows the
    constraint, `Penalty(w)`). `penalty_follows[k]` makes that choice instead of the seed
    (a following penalty has no arrays of its own, so it is another structure). They fix
    the problem's structure, hence what `solve` compiles; left None, they are drawn from
    `seed` as before.
    `control_noise` and `additive_noise` add random `H` `(m, n, d)` and `G0` `(n, d)`
    (with both off, a seed draws exactly the problem it drew before they existed).
    """
    rng = np.random.default_rng(seed)
    ranks = (
        constraint_ranks
        if constraint_ranks is not None
        else [int(rng.integers(0, n + 1)) for _ in range(n_stages)]
    )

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
        out = dict(A=A, B=B, G=G, Q=Q, S=S, R=R, q=q, r=r, rho=rho)
        if control_noise:
            out["H"] = 0.3 * rng.standard_normal((m, n, d))
        if additive_noise:
            out["G0"] = 0.3 * rng.standard_normal((n, d))
        return out

    shared = dynamics()
    t, stages = 0.0, []
    for k in range(n_stages):
        t += float(rng.uniform(0.5, 1.2))
        coeffs = dynamics() if per_stage_dynamics else shared
        p = ranks[k]
        constraint = None
        if p:
            constraint = sp.Constraint(rng.standard_normal((p, n)), rng.standard_normal(p))
        if penalty_rows is None:
            weight_only = bool(p) and rng.uniform() < 0.5
        else:
            weight_only = p == penalty_rows[k] and rng.uniform() < 0.5
            if penalty_follows is not None:
                weight_only = penalty_follows[k]
        if weight_only:
            penalty = sp.Penalty(float(rng.uniform(0.1, 2.0)))
        else:
            pp = int(rng.integers(1, n + 1)) if penalty_rows is None else penalty_rows[k]
            penalty = sp.Penalty(
                float(rng.uniform(0.0, 2.0)), rng.standard_normal((pp, n)), rng.standard_normal(pp)
            )
        stages.append(sp.Stage(t, constraint=constraint, penalty=penalty, **coeffs))
    return sp.Problem(rng.standard_normal(n), 0.0, tuple(stages))


def identical_stages(count: int = 9) -> sp.Problem:
    """`count` stages of one structure (n = 3, m = 2, d = 2, a constraint with its
    own target and a penalty each), of length 0.5 from t = 0: a run of the sweep's, the
    moments' and the Monte Carlo's scans."""
    rng = np.random.default_rng(4)
    A, B = rng.standard_normal((3, 3)) * 0.5, rng.standard_normal((3, 2))
    G = 0.2 * rng.standard_normal((3, 3, 2))
    stages = tuple(
        sp.Stage(0.5 * (k + 1), A, B, G=G,
                 constraint=sp.Constraint(rng.standard_normal((1, 3)), rng.standard_normal(1)),
                 penalty=sp.Penalty(0.3))
        for k in range(count)
    )
    return sp.Problem(rng.standard_normal(3), 0.0, stages)


def structure(problem: sp.Problem) -> dict:
    """The arguments of `random_problem` that fix `problem`'s shapes: with them, another
    seed draws new values on the same structure (and `solve` compiles nothing new)."""
    s0 = problem.stages[0]
    ranks = [0 if s.constraint is None else s.constraint.C.shape[0] for s in problem.stages]
    rows = [s.penalised_output()[0].shape[0] for s in problem.stages]
    return dict(
        n=problem.n,
        m=s0.B.shape[1],
        d=s0.G.shape[2],
        n_stages=len(problem.stages),
        constraint_ranks=ranks,
        penalty_rows=rows,
        penalty_follows=[s.penalty.follows_constraint for s in problem.stages],
    )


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
                + 2 * x @ q
                + 2 * u @ r
                + rho
            )
            dW = np.sqrt(h) * rng.standard_normal((n_paths, G.shape[2]))
            noise = np.einsum("pi,iac,pc->pa", x, G, dW)
            x = x + h * (x @ A.T + u @ B.T) + noise
        if stage.penalty is not None:
            # a penalty without its own C and beta follows the constraint
            own = stage.penalty.C is not None
            C = stage.penalty.C if own else stage.constraint.C
            beta = stage.penalty.beta if own else stage.constraint.alpha
            res = x @ np.asarray(C).T - np.asarray(beta)
            cost += float(stage.penalty.weight) * np.sum(res**2, axis=1)
        samples.append(x.copy())
        t_start = t_end
    return {"x": samples, "cost": cost}


# Fixed structures for the property tests: hypothesis draws the values (the seed) on
# these shapes, so `solve` and `moments` compile once per structure and not once per
# example. Each named "seedK" is the structure of a fixed-seed problem elsewhere in the
# suite (same compiled programs); together they cover n = 1..3, m = 1..2, d = 1..2, one
# to four stages, stages without a constraint (first, middle, last), partly and fully
# constrained stages, penalties on other outputs than the constraint's, and a run of
# structurally identical stages (one scan).
STRUCTURES = {
    # a scalar problem, one stage
    "scalar": dict(
        n=1, m=1, d=1, n_stages=1, constraint_ranks=[1], penalty_rows=[1], penalty_follows=[True]
    ),
    # three identical constrained stages: one scan
    "scan": dict(
        n=2, m=1, d=1, n_stages=3, constraint_ranks=[1, 1, 1], penalty_rows=[1, 1, 1],
        penalty_follows=[True, True, True],
    ),
    # random_problem(7, 2, 1, 2, 2, constraint_ranks=[0, 2]): a free first stage
    "seed7": dict(
        n=2, m=1, d=2, n_stages=2, constraint_ranks=[0, 2], penalty_rows=[1, 2],
        penalty_follows=[False, False],
    ),
    # random_problem(1, 3, 2, 2, 3): up to a full-rank constraint
    "seed1": dict(
        n=3, m=2, d=2, n_stages=3, constraint_ranks=[1, 2, 3], penalty_rows=[3, 2, 1],
        penalty_follows=[False, True, False],
    ),
    # random_problem(11, 3, 2, 2, 3, constraint_ranks=[1, 0, 2]): a free middle stage
    "seed11": dict(
        n=3, m=2, d=2, n_stages=3, constraint_ranks=[1, 0, 2], penalty_rows=[3, 3, 2],
        penalty_follows=[False, False, False],
    ),
    # random_problem(5, 3, 2, 1, 4, constraint_ranks=[0, 2, 0, 1]): two free stages
    "seed5": dict(
        n=3, m=2, d=1, n_stages=4, constraint_ranks=[0, 2, 0, 1], penalty_rows=[1, 2, 1, 1],
        penalty_follows=[False, True, False, True],
    ),
}


# The bad-input tests' shared pieces (tests/test_errors_*.py): the shipped example files,
# a small two-state problem and its stage, a problem whose second stage is unreachable,
# and the command line run in this process.

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "examples" / "robot.json"
ROUTE = ROOT / "examples" / "robot_route.json"

A2, B2 = np.zeros((2, 2)), np.array([[0.0], [1.0]])


def stage(**kw):
    base = dict(t1=1.0, A=A2, B=B2)
    base.update(kw)
    return sp.Stage(**base)


def _uncontrollable_problem():
    # x2 is not driven by the control, yet the second stage constrains it
    B = np.array([[1.0], [0.0]])
    s1 = sp.Stage(1.0, A2, B, constraint=sp.Constraint([[1.0, 0.0]], [1.0]))
    s2 = sp.Stage(2.0, A2, B, constraint=sp.Constraint([[0.0, 1.0]], [1.0]))
    return sp.Problem([0.0, 0.0], 0.0, (s1, s2))


def _with_values(problem, pick, values):
    return eqx.tree_at(pick, problem, values)


def _write(tmp_path, data, name="p.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _cli(capsys, *argv) -> tuple[int, str, str]:
    """`cli.main(argv)` in this process: its exit status, stdout and stderr."""
    from stochplan_jax import cli

    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def _one_line_error(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _cubic_drift(t, x, u, args):
    return u - args["a"] * x**3


def _cubic_diffusion(t, x, u, args):
    return args["sigma"] * x[:, None]


def _cubic_cost(t, x, u, args):
    return u @ u + args["q"] * x @ x


def cubic_problem(sigma: float, q: float = 0.3) -> sp.NonlinearProblem:
    """A one-state nonlinear model, cheap to solve: dX = (u - a X^3) dt + sigma X dZ
    from X(0) = 1, the cost u^2 + q X^2, the waypoint E{X(1)} = 0.5 with the penalty
    |X(1) - 0.5|^2. `sigma`, `a` = 1 and `q` are `args` entries (one program for every
    value of them)."""
    stage = sp.NonlinearStage(
        1.0,
        _cubic_drift,
        _cubic_diffusion,
        _cubic_cost,
        constraint=sp.Constraint([[1.0]], [0.5]),
        penalty=sp.Penalty(1.0),
    )
    args = {"a": jnp.asarray(1.0), "q": jnp.asarray(q), "sigma": jnp.asarray(sigma)}
    return sp.NonlinearProblem(jnp.array([1.0]), [stage], m=1, args=args)


def as_nonlinear(problem: sp.Problem) -> sp.NonlinearProblem:
    """A linear problem with constant coefficients written as a nonlinear model: f = A x
    + B u (+ c), sigma = sum_i x_i G_i + sum_j u_j H_j + G0, l = x'Qx + 2x'Su + u'Ru +
    2q'x + 2r'u + rho (the library's convention), the constraints and penalties as they
    are."""

    def stage_of(s):
        A, B, G, Q, S, R = (jnp.asarray(getattr(s, k)) for k in ("A", "B", "G", "Q", "S", "R"))
        q, r, rho = (jnp.asarray(getattr(s, k)) for k in ("q", "r", "rho"))
        c = None if s.c is None else jnp.asarray(s.c)
        H = None if s.H is None else jnp.asarray(s.H)
        G0 = None if s.G0 is None else jnp.asarray(s.G0)

        def drift(t, x, u, args):
            return A @ x + B @ u + (0.0 if c is None else c)

        def diffusion(t, x, u, args):
            out = jnp.einsum("i,iac->ac", x, G)
            if H is not None:
                out = out + jnp.einsum("j,jac->ac", u, H)
            return out if G0 is None else out + G0

        def cost(t, x, u, args):
            return x @ Q @ x + 2 * x @ S @ u + u @ R @ u + 2 * q @ x + 2 * r @ u + rho

        return sp.NonlinearStage(
            s.t1, drift, diffusion, cost, constraint=s.constraint, penalty=s.penalty
        )

    m = int(jnp.asarray(problem.stages[0].B).shape[1])
    return sp.NonlinearProblem(problem.x0, [stage_of(s) for s in problem.stages], m=m, t0=problem.t0)
