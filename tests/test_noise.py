"""Control-dependent noise `H`, additive noise `G0` and indefinite control weights.

Every check here is against something that shares no code with the sweep: the Zhou–Li
closed form of the mean–variance frontier, the Ornstein–Uhlenbeck variance, the same
problem written with an extra constant state, scipy on the split-form equations
(`reference.py`), the exact-moment identity, Monte Carlo and finite differences.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_problem
from reference import reference_solve

import stochplan_jax as sp

# Zhou & Li (2000): a 1-, 2- and 3-stock market; sigma[j, :] is stock j's volatility row
MARKETS = {
    1: (0.04, [0.10], [[0.25]]),
    2: (0.03, [0.08, 0.12], [[0.2, 0.0], [0.1, 0.3]]),
    3: (0.02, [0.06, 0.09, 0.13], [[0.18, 0.0, 0.0], [0.05, 0.22, 0.0], [0.02, 0.08, 0.3]]),
}


def _portfolio(r, b, sigma, T, z, x0=1.0, R=None, mid=None):
    """Wealth dx = (r x + (b - r)^T u) dt + u^T sigma dW; E x(T) = z, Var x(T) penalised.

    `mid = (t, z1)` adds the waypoint E x(t) = z1 (its variance is not penalised).
    """
    b, sigma = jnp.asarray(b), jnp.asarray(sigma)
    m, d = sigma.shape
    R = jnp.zeros((m, m)) if R is None else R
    dyn = dict(A=jnp.full((1, 1), r), B=(b - r)[None, :], H=sigma.reshape(m, 1, d), R=R)
    last = sp.Stage(
        T, constraint=sp.Constraint([[1.0]], jnp.reshape(z, (1,))), penalty=sp.Penalty(1.0), **dyn
    )
    stages = (last,)
    if mid is not None:
        first = sp.Stage(
            mid[0], constraint=sp.Constraint([[1.0]], jnp.reshape(mid[1], (1,))), **dyn
        )
        stages = (first, last)
    return sp.Problem([x0], 0.0, stages)


def _frontier(r, b, sigma, T, z, x0=1.0):
    """Var x(T) on the efficient frontier (Zhou & Li 2000, Theorem 5.1), in numpy."""
    excess = np.asarray(b) - r
    s = np.asarray(sigma)
    rho = excess @ np.linalg.solve(s @ s.T, excess)
    return np.exp(-rho * T) / (1 - np.exp(-rho * T)) * (z - x0 * np.exp(r * T)) ** 2


@pytest.mark.strict
def test_zhou_li_frontier_closed_form_for_one_two_and_three_stocks():
    # the values the notes quote for the 2-stock market (scipy, to 1e-15)
    quoted = {1.2: 0.0780126208255, 1.5: 0.78460452751, 2.0: 3.59695934939}
    for z, value in quoted.items():
        plan = sp.solve(_portfolio(*MARKETS[2], 2.0, z))
        assert float(plan.value) == pytest.approx(value, rel=1e-10)
    for m, market in MARKETS.items():
        for T in (0.5, 2.0, 5.0):
            for z in (0.9, 1.3, 2.5):
                plan = sp.solve(_portfolio(*market, T, z))
                assert plan.result == sp.RESULTS.successful
                exact = _frontier(*market, T, z)
                assert float(plan.value) == pytest.approx(exact, rel=1e-10), (m, T, z)


def _noisy_problem(seed):
    return random_problem(
        seed,
        3,
        2,
        2,
        3,
        constraint_ranks=[1, 0, 2],
        penalty_rows=[1, 2, 2],
        control_noise=True,
        additive_noise=True,
    )


@pytest.fixture(scope="module")
def noisy():
    problem = _noisy_problem(3)
    plan = sp.solve(problem)
    return problem, plan, sp.moments(plan)


def test_sweep_with_control_and_additive_noise_matches_scipy(noisy):
    problem, plan, _ = noisy
    ref = reference_solve(problem, rtol=1e-12, atol=1e-12)
    assert float(plan.value) == pytest.approx(ref["value"], rel=1e-9)
    for k, sol in enumerate(plan.stages):
        np.testing.assert_allclose(sol.Phat0[:-1, :-1], ref["P0"][k], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(sol.Phat0[:-1, -1], ref["p0"][k], rtol=1e-8, atol=1e-9)
    # the feedback law against the reference's K = M^{-1}(B^T P + S^T + Gamma^T) at t0
    stage, P = problem.stages[0], ref["P0"][0]
    H, G = np.asarray(stage.H), np.asarray(stage.G)
    Gamma = np.einsum("iad,ab,jbd->ij", G, P, H)
    M = np.asarray(stage.R) + np.einsum("kad,ab,jbd->kj", H, P, H)
    K_ref = np.linalg.solve(M, np.asarray(stage.B).T @ P + np.asarray(stage.S).T + Gamma.T)
    K, _ = plan.gains(0, problem.t0)
    np.testing.assert_allclose(K[:, :-1], K_ref, rtol=1e-8, atol=1e-9)


def test_exact_moment_identity_with_control_and_additive_noise(noisy):
    problem, plan, mom = noisy
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-9)
    for k, stage in enumerate(problem.stages):
        if stage.constraint is not None:
            np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-9)
    # precommitted: its own value is its policy's expected cost too, and no larger
    pre = sp.solve(problem, formulation="precommitted")
    pre_mom = sp.moments(pre)
    assert float(pre_mom.expected_cost) == pytest.approx(float(pre.value), rel=1e-9)
    assert float(pre.value) <= float(plan.value) * (1 + 1e-12)
    np.testing.assert_allclose(pre_mom.residuals[0], 0.0, atol=1e-9)


@pytest.mark.extended
def test_monte_carlo_engines_agree_with_the_exact_moments(noisy):
    problem, plan, mom = noisy
    checks = [
        (sp.EulerMaruyama(), 20_000, 5e-3),
        (sp.DiffraxEngine(solver=dfx.Heun()), 2_000, 2e-2),  # Stratonovich, corrected
    ]
    for engine, n_paths, dt in checks:
        mc = sp.monte_carlo(
            plan, jax.random.key(5), n_paths=n_paths, dt=dt, engine=engine, progress=False
        )
        z = (mc.mean[1:] - mom.mean[1:]) / mc.mean_stderr[1:]
        assert np.all(np.abs(z) < 4), (type(engine).__name__, z)
        var = np.diagonal(np.asarray(mom.cov[1:]), axis1=1, axis2=2)
        mc_var = np.diagonal(np.asarray(mc.cov[1:]), axis1=1, axis2=2)
        assert np.all(np.abs(mc_var - var) < 4 * np.asarray(mc.var_stderr[1:])), engine
        assert abs(float(mc.cost_mean - plan.value)) < 4 * float(mc.cost_stderr), engine


@pytest.mark.strict
@pytest.mark.extended
def test_replanning_policy_with_control_noise(noisy):
    # With noise proportional to the control, the re-planning gain ~ 1/(t_{k+1} - t)
    # feeds noise ~ x / (t_{k+1} - t) back into the state: the second moments grow like
    # exp(c / delta) as the cutoff delta -> 0 (at delta = 0.05 this problem's expected
    # cost is 6e31). A weak H and a long cutoff keep it finite (same shapes as `noisy`).
    problem, _, _ = noisy
    problem = eqx.tree_at(
        lambda p: [s.H for s in p.stages], problem, [0.2 * s.H for s in problem.stages]
    )
    plan = sp.solve(problem)
    policy = sp.Replanning(0.2)
    mom = sp.moments(plan, policy=policy)
    mc = sp.monte_carlo(
        plan, jax.random.key(2), n_paths=10_000, dt=5e-3, policy=policy, progress=False
    )
    z = (mc.mean[1:] - mom.mean[1:]) / mc.mean_stderr[1:]
    assert np.all(np.abs(z) < 4), z
    # it pins the outputs: a cost no lower than the optimal policy's
    assert float(mom.expected_cost) >= float(plan.value)


def test_frontier_monte_carlo_mean_and_variance():
    market = MARKETS[3]
    plan = sp.solve(_portfolio(*market, 2.0, 1.4))
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=40_000, dt=2e-3, progress=False)
    assert abs(float(mc.mean[-1, 0]) - 1.4) < 4 * float(mc.mean_stderr[-1, 0])
    exact = _frontier(*market, 2.0, 1.4)
    assert abs(float(mc.cov[-1, 0, 0]) - exact) < 4 * float(mc.var_stderr[-1, 0])


def test_additive_noise_equals_an_extra_constant_state():
    problem = random_problem(
        7,
        2,
        1,
        2,
        2,
        constraint_ranks=[1, 1],
        penalty_rows=[1, 2],
        additive_noise=True,
        cross_terms=False,
    )

    def extended(stage):
        """The same stage on (x, 1): G0 becomes the noise of the constant component."""
        n = 2
        pad = lambda M, rows, cols: jnp.pad(M, ((0, rows), (0, cols)))  # noqa: E731
        G = jnp.zeros((n + 1, n + 1, 2)).at[:n, :n].set(stage.G).at[n, :n].set(stage.G0)
        Q = jnp.block([[stage.Q, stage.q[:, None]], [stage.q[None, :], stage.rho[None, None]]])
        con = stage.constraint
        pen = stage.penalty
        return sp.Stage(
            stage.t1,
            pad(stage.A, 1, 1),
            pad(stage.B, 1, 0),
            G=G,
            Q=Q,
            S=jnp.concatenate([stage.S, stage.r[None, :]]),
            R=stage.R,
            constraint=None if con is None else sp.Constraint(pad(con.C, 0, 1), con.alpha),
            penalty=sp.Penalty(pen.weight, pad(pen.C, 0, 1), pen.beta),
        )

    ext = sp.Problem(jnp.append(problem.x0, 1.0), problem.t0, tuple(map(extended, problem.stages)))
    assert float(sp.solve(problem).value) == pytest.approx(float(sp.solve(ext).value), rel=1e-12)


def test_ornstein_uhlenbeck_variance_closed_form():
    a, s, x0, T = 0.7, 0.4, 1.5, 2.0
    # no control: B = 0 (R = 1, nothing to gain); the penalty x(T)^2 is the second moment
    stage = sp.Stage(T, [[-a]], [[0.0]], G0=[[s]], penalty=sp.Penalty(1.0, [[1.0]]))
    plan = sp.solve(sp.Problem([x0], 0.0, (stage,)))
    var = s**2 * (1 - np.exp(-2 * a * T)) / (2 * a)
    assert float(plan.value) == pytest.approx(x0**2 * np.exp(-2 * a * T) + var, rel=1e-12)
    mom = sp.moments(plan)
    assert float(mom.cov[-1, 0, 0]) == pytest.approx(var, rel=1e-10)


@pytest.mark.extended
def test_value_gradient_matches_finite_differences():
    """d value / d (r, sigma, z, t_mid, H) on a two-waypoint portfolio."""
    _, b, _ = MARKETS[2]

    def value(params):
        r, sigma, z, t_mid = params
        problem = _portfolio(r, b, sigma, 2.0, z, mid=(t_mid, 1.1))
        return sp.solve(problem, dense=False).value

    params = (jnp.asarray(0.03), jnp.asarray(MARKETS[2][2]), jnp.asarray(1.5), jnp.asarray(0.8))
    grad = jax.jit(jax.grad(value))(params)
    f = jax.jit(value)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    g = jax.flatten_util.ravel_pytree(grad)[0]
    eps = 1e-6
    for i in range(flat.shape[0]):
        e = jnp.zeros_like(flat).at[i].set(eps)
        fd = (f(unravel(flat + e)) - f(unravel(flat - e))) / (2 * eps)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-6, abs=1e-8), i
    # the gradient reaches H as a leaf of the problem too (the path `tune` takes): sigma
    # is both stages' H, so its derivative is the sum of theirs
    problem = _portfolio(0.03, b, MARKETS[2][2], 2.0, 1.5, mid=(0.8, 1.1))
    dp = jax.jit(jax.grad(lambda p: sp.solve(p, dense=False).value))(problem)
    dH = sum(np.asarray(s.H).reshape(2, 2) for s in dp.stages)
    np.testing.assert_allclose(dH, grad[1], rtol=1e-10, atol=1e-12)


def test_bad_noise_input_and_indefinite_control_weight():
    A, B = [[0.03]], [[0.05, 0.09]]
    with pytest.raises(ValueError, match=r"`H` must have shape \(2, 1, 2\)"):
        sp.Stage(1.0, A, B, H=np.zeros((1, 1, 2)), G=np.zeros((1, 1, 2)))
    with pytest.raises(ValueError, match=r"`G0` must have shape \(1, 3\)"):
        sp.Stage(1.0, A, B, H=np.zeros((2, 1, 3)), G0=np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"`H` must have shape \(m, n, d\)"):
        sp.Stage(1.0, A, B, H=np.zeros((2, 1)))
    # without H, R must still be positive definite
    with pytest.raises(ValueError, match="`R` must be positive definite"):
        sp.Stage(1.0, A, B, R=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="`R` must be symmetric"):
        sp.Stage(1.0, A, B, H=np.ones((2, 1, 1)), R=[[0.0, 1.0], [0.0, 0.0]])
    # R = 0 and two controls on one noise: Lambda(P) has rank 1, M(P) is singular
    bad = _portfolio(0.03, [0.08, 0.12], [[0.2], [0.1]], 2.0, 1.5)
    with pytest.raises(Exception, match=r"stages\[0\]: the control weight plus the control-noise"):
        sp.solve(bad)
    plan = sp.solve(bad, throw=False)
    assert plan.result == sp.RESULTS.control_weight_indefinite
    with pytest.raises(ValueError, match="did not solve"):
        sp.moments(plan)
    # M(P(T)) > 0 at the waypoint, lost further back: R = -0.3 with one stock, rho > 2r
    late = _portfolio(0.01, [0.3], [[0.4]], 6.0, 1.5, R=jnp.asarray([[-0.3 * 0.16]]))
    plan = sp.solve(late, throw=False)
    assert plan.result == sp.RESULTS.control_weight_indefinite
    # under jit the check still holds: never a plausible number
    with pytest.raises(Exception, match="lost positive definiteness"):
        jax.block_until_ready(jax.jit(lambda p: sp.solve(p).value)(late))


def test_problem_files_take_H_and_G0_and_the_cli_reports_a_lost_weight(tmp_path, capsys):
    import json

    from stochplan_jax import cli

    r, b, sigma = MARKETS[2]
    H = np.asarray(sigma).reshape(2, 1, 2).tolist()
    data = {
        "x0": [1.0],
        "dynamics": {"A": [[r]], "B": [[b[0] - r, b[1] - r]], "H": H},
        "cost": {"R": [[0.0, 0.0], [0.0, 0.0]]},
        "stages": [
            {"t": 2.0, "constraint": {"C": [[1.0]], "alpha": [1.5]}, "penalty": {"weight": 1.0}}
        ],
    }
    path = tmp_path / "portfolio.json"
    path.write_text(json.dumps(data))
    plan = sp.solve(sp.load_problem(path))
    assert float(plan.value) == pytest.approx(_frontier(r, b, sigma, 2.0, 1.5), rel=1e-10)
    # one noise source for two controls and R = 0: M(P) singular, a one-line message
    data["dynamics"]["H"] = [[[0.2]], [[0.1]]]
    path.write_text(json.dumps(data))
    assert cli.main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert "stages[0]: the control weight plus the control-noise term" in err
    assert "Traceback" not in err and "jax" not in err.lower()
    # a G0 of the wrong shape, per stage, is named with its key
    data["dynamics"]["H"] = H
    data["stages"][0]["dynamics"] = {"G0": [[0.1, 0.2, 0.3]]}
    path.write_text(json.dumps(data))
    assert cli.main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert "stages[0].dynamics.G0" in err and "(1, 2)" in err


@pytest.mark.extended
def test_route_with_control_noise_is_the_library_monte_carlo():
    """Routes take `H`: the exact search equals brute force, and the open-loop route's
    paths are `monte_carlo`'s on the sequence problem (the tables carry `H` and `G0`)."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    H = np.zeros((1, 2, 1))
    H[0, 1, 0] = 0.4  # the acceleration's own noise, proportional to it
    G0 = np.array([[0.05], [0.0]])
    stages = [
        sp.RouteStage(
            k + 1.0,
            A,
            B,
            C=[[1.0, 0.0]],
            candidates=[[-0.5], [0.5], [1.0 + k]],
            H=H,
            G0=G0,
            R=np.eye(1),
            weight=0.5,
        )
        for k in range(2)
    ]
    route = sp.RouteProblem([0.0, 0.0], 0.0, stages)
    result = sp.search_route(route)
    brute = sp.search_route(route, method=sp.Brute())
    assert float(result.value) == pytest.approx(float(brute.value), rel=1e-9)
    mc = sp.reselect_route(route, result, jax.random.key(0), n_paths=1000, dt=0.02, save_paths=3)
    plan = sp.solve(sp.sequence_problem(route, result.route))
    assert float(plan.value) == pytest.approx(float(result.value), rel=1e-9)
    lib = sp.monte_carlo(
        plan, jax.random.key(0), n_paths=1000, dt=0.02, save_paths=3, progress=False
    )
    np.testing.assert_allclose(mc.open_loop_paths, lib.paths.x, rtol=1e-9, atol=1e-9)
    assert abs(float(lib.cost_mean - plan.value)) < 4 * float(lib.cost_stderr)


def test_tune_finds_the_target_of_a_given_variance():
    """`tune` through a sweep with H: the z whose frontier variance is V, vs the closed form."""
    import optax

    market = MARKETS[2]
    V = 0.5
    problem = _portfolio(*market, 2.0, 1.2)

    def objective(p):
        # the variance penalty follows the constraint: moving the target moves its centre
        return (sp.solve(p, dense=False).value / V - 1.0) ** 2

    tuned = sp.tune(
        problem, objective, where=lambda p: p.stages[0].constraint.alpha,
        optimizer=optax.adam(0.02), steps=300, gtol=1e-10,
    )
    z = float(tuned.problem.stages[0].constraint.alpha[0])
    excess, s = np.asarray(market[1]) - market[0], np.asarray(market[2])
    rho = excess @ np.linalg.solve(s @ s.T, excess)
    z_exact = np.exp(market[0] * 2.0) + np.sqrt(V * (1 - np.exp(-2 * rho)) / np.exp(-2 * rho))
    assert z == pytest.approx(z_exact, rel=1e-5)
