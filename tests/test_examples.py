"""The worked examples' builders: the chemostat's linearisation, the portfolio's closed
form, and their metadata."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp

PARAMS = dict(sigma=0.1, mu_max=0.5, K_s=0.2, yield_=0.5, S_in=10.0, D_star=0.3)


def _monod(z, D, p):
    """The nonlinear chemostat: drift and noise coefficient at (X, S), dilution D."""
    X, S = z
    mu = p["mu_max"] * S / (p["K_s"] + S)
    drift = np.array([mu * X - D * X, D * (p["S_in"] - S) - mu * X / p["yield_"]])
    noise = p["sigma"] * mu * X * np.array([1.0, -1.0 / p["yield_"]])
    return drift, noise


@pytest.mark.strict
def test_chemostat_is_the_linearised_monod_model():
    """Central differences of the nonlinear model (no code shared with the builder)."""
    p = PARAMS
    ex = sp.examples.example("chemostat", **p)
    X, S = ex.state_offset
    D = ex.control_offset[0]
    drift0, noise0 = _monod((X, S), D, p)
    np.testing.assert_allclose(drift0, 0.0, atol=1e-12)  # a steady state
    stage = ex.problem.stages[0]
    A, B, G, G0 = (np.asarray(getattr(stage, k)) for k in ("A", "B", "G", "G0"))
    eps = 1e-6
    for j, dz in enumerate(np.eye(2) * eps):
        (fp, gp), (fm, gm) = _monod((X, S) + dz, D, p), _monod((X, S) - dz, D, p)
        np.testing.assert_allclose(A[:, j], (fp - fm) / (2 * eps), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(G[j, :, 0], (gp - gm) / (2 * eps), rtol=1e-7, atol=1e-9)
    fp, _ = _monod((X, S), D + eps, p)
    fm, _ = _monod((X, S), D - eps, p)
    np.testing.assert_allclose(B[:, 0], (fp - fm) / (2 * eps), rtol=1e-7)
    # the constant part of the noise is the additive noise G0
    np.testing.assert_allclose(G0[:, 0], noise0, rtol=1e-12)
    np.testing.assert_allclose(ex.problem.x0, 0.0)


@pytest.mark.strict
def test_chemostat_exact_moments_meet_the_targets():
    plan = sp.solve(sp.examples.chemostat())
    mom = sp.moments(plan)
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-8)
    np.testing.assert_allclose(mom.mean[1][0], -1.0, atol=1e-8)  # biomass down 1 g/L
    np.testing.assert_allclose(mom.mean[2][0], 0.0, atol=1e-8)  # back at the steady state


@pytest.mark.strict
def test_example_metadata_and_errors():
    for name in ("robot", "investment", "chemostat", "portfolio"):
        ex = sp.examples.example(name)
        assert ex.name == name
        assert len(ex.state_labels) == ex.problem.n == len(ex.state_offset)
        assert len(ex.control_labels) == ex.problem.stages[0].m == len(ex.control_offset)
    assert sp.examples.example("robot", w1=3.0).problem.stages[0].penalty.weight == 3.0
    with pytest.raises(ValueError, match="`name` must be one of"):
        sp.examples.example("pendulum")
    with pytest.raises(ValueError, match="`D_star` must be in"):
        sp.examples.chemostat(D_star=0.6)


@pytest.mark.strict
def test_chemostat_nonlinear_is_the_monod_model_and_linearises_to_chemostat():
    """The model's functions against `_monod` above, and its derivatives at the steady
    state (by `jax.jacfwd` here, no code shared with either builder) against
    `chemostat()`'s coefficients."""
    p = PARAMS
    problem = sp.examples.chemostat(**p, r=100.0, weight=1.0, nonlinear=True)
    linear = sp.examples.chemostat(**p, r=100.0, weight=1.0)
    X, S = (float(v) for v in problem.x0)
    D = p["D_star"]
    assert (problem.x0.shape, problem.m, problem.d, len(problem.stages)) == ((2,), 1, 1, 2)
    assert (X, S) == pytest.approx(sp.examples.example("chemostat", **p).state_offset)
    args = problem.args
    for z, d in (((X, S), D), ((3.0, 1.2), 0.45)):  # the steady state, and away from it
        drift, noise = _monod(z, d, p)
        x, u = jnp.array(z), jnp.array([d])
        for stage in problem.stages:
            np.testing.assert_allclose(stage.drift(0.0, x, u, args), drift, atol=1e-12)
            np.testing.assert_allclose(stage.diffusion(0.0, x, u, args), noise[:, None], rtol=1e-12)
            assert float(stage.cost(0.0, x, u, args)) == pytest.approx(100.0 * (d - D) ** 2)
    x, u = problem.x0, jnp.array([D])
    np.testing.assert_allclose(problem.stages[0].drift(0.0, x, u, args), 0.0, atol=1e-12)
    for stage, lin in zip(problem.stages, linear.stages, strict=True):
        A = jax.jacfwd(stage.drift, argnums=1)(0.0, x, u, args)
        B = jax.jacfwd(stage.drift, argnums=2)(0.0, x, u, args)
        G = jnp.moveaxis(jax.jacfwd(stage.diffusion, argnums=1)(0.0, x, u, args), -1, 0)
        H = jax.jacfwd(stage.diffusion, argnums=2)(0.0, x, u, args)
        R = jax.hessian(stage.cost, argnums=2)(0.0, x, u, args) / 2
        np.testing.assert_allclose(A, lin.A, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(B, lin.B, rtol=1e-12)
        np.testing.assert_allclose(G, lin.G, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(stage.diffusion(0.0, x, u, args), lin.G0, rtol=1e-12)
        np.testing.assert_allclose(H, 0.0)  # no control-dependent noise, as `chemostat`
        np.testing.assert_allclose(R, lin.R, rtol=1e-12)
        # the same waypoints in absolute coordinates: X* - 1 at 12 h, X* at 24 h
        assert float(stage.t1) == float(lin.t1)
        np.testing.assert_allclose(stage.constraint.C, lin.constraint.C)
        np.testing.assert_allclose(stage.constraint.alpha, lin.constraint.alpha + X, rtol=1e-14)
        assert float(stage.penalty.weight) == float(lin.penalty.weight)
    start = sp.examples.chemostat_start()
    assert start.shape == (2, 33, 1) and np.all(np.asarray(start) == D)
    assert sp.examples.chemostat_start(9, D_star=0.2).shape == (2, 9, 1)
    with pytest.raises(ValueError, match="`D_star` must be in"):
        sp.examples.chemostat(D_star=0.6, nonlinear=True)


@pytest.mark.strict
def test_unicycle_model_slips_across_its_heading_in_proportion_to_its_speed():
    problem = sp.examples.unicycle(sigma=0.05)
    assert (problem.x0.shape, problem.m, problem.d, len(problem.stages)) == ((3,), 2, 2, 3)
    np.testing.assert_allclose(problem.x0, 0.0)
    gates = [(1.0, [1.0, 0.5]), (2.0, [1.5, 1.5]), (3.0, [2.5, 1.5])]  # tests/test_nonlinear
    for stage, (t1, gate) in zip(problem.stages, gates, strict=True):
        assert float(stage.t1) == t1
        np.testing.assert_allclose(stage.constraint.C, [[1, 0, 0], [0, 1, 0]])
        np.testing.assert_allclose(stage.constraint.alpha, gate)
        assert float(stage.penalty.weight) == 1.0
    args = problem.args
    stage = problem.stages[0]
    for theta, v, w in ((0.3, 1.2, -0.4), (2.0, -0.5, 0.7)):
        x, u = jnp.array([0.2, -0.1, theta]), jnp.array([v, w])
        heading = np.array([np.cos(theta), np.sin(theta)])
        np.testing.assert_allclose(stage.drift(0.0, x, u, args), [*(v * heading), w], rtol=1e-14)
        sigma = np.asarray(stage.diffusion(0.0, x, u, args))
        assert sigma.shape == (3, 2)
        # noise 1 moves the position across the heading, by 0.05 |v| per unit noise;
        # noise 2 turns the heading by 0.05 v
        assert abs(sigma[:2, 0] @ heading) < 1e-15
        assert np.linalg.norm(sigma[:2, 0]) == pytest.approx(0.05 * abs(v), rel=1e-14)
        np.testing.assert_allclose(sigma[:, 1], [0.0, 0.0, 0.05 * v], atol=1e-15)
        assert sigma[2, 0] == 0.0
        assert float(stage.cost(0.0, x, u, args)) == pytest.approx(v**2 + w**2)
    at_rest = stage.diffusion(0.0, jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 1.0]), args)
    np.testing.assert_allclose(at_rest, 0.0)  # a unicycle at rest does not slip
    quiet = sp.examples.unicycle(sigma=0.0, weight=0.0)
    assert all(s.penalty is None for s in quiet.stages)
    np.testing.assert_allclose(quiet.stages[0].diffusion(0.0, x, u, quiet.args), 0.0)
    start = sp.examples.unicycle_start()
    assert start.shape == (3, 33, 2)
    np.testing.assert_allclose(start, np.broadcast_to([1.0, 0.0], (3, 33, 2)))
    assert sp.examples.unicycle_start(5).shape == (3, 5, 2)


# The portfolio (Zhou & Li 2000): the closed forms are written here from the paper's
# formulas, sharing no code with `examples.portfolio_frontier`.
MARKET = dict(
    r=0.03,
    b=[0.07, 0.10, 0.13],
    sigma=[[0.15, 0.0, 0.0], [0.06, 0.20, 0.0], [0.05, 0.08, 0.30]],
    T=3.0,
    x0=1.0,
)


def _zhou_li(z, r, b, sigma, T, x0):
    """min Var x(T) s.t. E x(T) = z, and rho = (b - r)' (sigma sigma')^{-1} (b - r)."""
    excess = np.asarray(b) - r
    cov = np.asarray(sigma) @ np.asarray(sigma).T
    rho = float(excess @ np.linalg.inv(cov) @ excess)
    return np.exp(-rho * T) / (1 - np.exp(-rho * T)) * (z - x0 * np.exp(r * T)) ** 2, rho


@pytest.mark.strict
def test_zhou_li_reference_reproduces_the_published_two_stock_numbers():
    # the math notes' 2-stock market (sec. 9), integrated there by scipy to 1e-15
    two = dict(r=0.03, b=[0.08, 0.12], sigma=[[0.2, 0.0], [0.1, 0.3]], T=2.0, x0=1.0)
    var, _ = _zhou_li(np.array([1.2, 1.5, 2.0]), **two)
    np.testing.assert_allclose(var, [0.0780126208255, 0.78460452751, 3.59695934939], rtol=1e-11)
    helper, _ = sp.examples.portfolio_frontier(np.array([1.2, 1.5, 2.0]), **two)
    np.testing.assert_allclose(helper, var, rtol=1e-14)


@pytest.mark.strict
def test_portfolio_value_is_the_zhou_li_variance():
    """plan.value (the backward sweep with control-dependent noise) = the closed form."""
    problem = sp.examples.portfolio()
    stage = problem.stages[0]
    np.testing.assert_allclose(np.asarray(stage.H)[:, 0, :], MARKET["sigma"])  # H[j] = sigma[j]
    assert np.asarray(stage.H).shape == (3, 1, 3) and not np.asarray(stage.R).any()
    for z in (1.2, 1.5, 2.0, 0.9):  # 0.9: below the riskless x0 e^{rT}, the lower branch
        plan = sp.solve(sp.examples.portfolio(z=z), dense=False)
        var, _ = _zhou_li(z, **MARKET)
        assert float(plan.value) == pytest.approx(var, rel=1e-10), z


def test_a_variance_penalty_follows_its_constraint_through_tree_at_and_study():
    """`Penalty(1.0)` is the variance of the constrained output at the target as it is
    when solved: moving the target by `eqx.tree_at` or `study` moves the penalty's centre
    (a frontier drawn over `constraint.alpha` is the frontier), against the closed form."""
    base = sp.examples.portfolio()
    where = lambda p: p.stages[0].constraint.alpha  # noqa: E731
    zs = np.array([1.2, 1.5, 2.0])
    exact, _ = _zhou_li(zs, **MARKET)
    for z, var in zip(zs, exact, strict=True):
        moved = eqx.tree_at(where, base, jnp.array([z]))
        assert float(sp.solve(moved, dense=False).value) == pytest.approx(var, rel=1e-10)
    values = sp.study(
        lambda p: sp.solve(p, dense=False).value, base, where=where, values=jnp.asarray(zs)[:, None]
    )
    np.testing.assert_allclose(values, exact, rtol=1e-10)


@pytest.mark.strict
def test_portfolio_two_waypoints_compose_the_closed_form():
    """Stagewise, E x(T/2) = z_mid then E x(T) = z given x(T/2): the closed form on each half."""
    r, T = MARKET["r"], MARKET["T"]
    half = dict(MARKET, T=T / 2)
    z, z_mid = 1.5, 1.2
    first, rho = _zhou_li(z_mid, **half)  # min Var x(T/2) given E x(T/2) = z_mid
    c = np.exp(-rho * T / 2) / (1 - np.exp(-rho * T / 2))
    # stage 2 from x(T/2) = x: c (z - x e^{rT/2})^2; its mean over stage 1's efficient x(T/2)
    expected = c * (np.exp(r * T) * first + (z_mid * np.exp(r * T / 2) - z) ** 2)
    plan = sp.solve(sp.examples.portfolio(z=z, z_mid=z_mid), dense=False)
    assert float(plan.value) == pytest.approx(expected, rel=1e-10)
    helper, _ = sp.examples.portfolio_frontier(z, z_mid=z_mid)
    assert float(helper) == pytest.approx(expected, rel=1e-13)


@pytest.mark.strict
def test_portfolio_hit_probability_against_a_bridge_corrected_simulation():
    """Phi(s/2) + e^{3 s^2} Phi(-5 s/2), s^2 = rho T, by simulating the distance's log-GBM.

    The log of the distance to the bliss point falls at rate 3 rho / 2 with volatility
    sqrt(rho); the target is reached when it has fallen by rho T. The Brownian-bridge
    crossing probability on each step makes the discrete simulation exact in law.
    """
    _, rho = _zhou_li(1.3, **MARKET)
    T, steps, paths = MARKET["T"], 200, 20_000
    h = T / steps
    rng = np.random.default_rng(0)
    walk = np.cumsum(1.5 * rho * h + np.sqrt(rho * h) * rng.standard_normal((paths, steps)), 1)
    gap = rho * T - np.concatenate([np.zeros((paths, 1)), walk], axis=1)  # distance to the level
    cross = np.exp(-2 * np.clip(gap[:, :-1], 0, None) * np.clip(gap[:, 1:], 0, None) / (rho * h))
    miss = np.prod(1 - cross, axis=1) * (gap[:, 1:].min(axis=1) > 0)
    estimate, se = 1 - miss.mean(), miss.std() / np.sqrt(paths)
    exact = sp.examples.portfolio_hit_probability(rho, T)
    assert abs(estimate - exact) < 4 * se
    assert exact > 0.8072  # Li & Zhou's universal bound


@pytest.mark.strict
def test_portfolio_builder_errors():
    with pytest.raises(ValueError, match=r"`sigma` must be \(m, d\) = \(3, d\)"):
        sp.examples.portfolio(sigma=np.eye(2))
    with pytest.raises(ValueError, match="`sigma sigma\\^T` must be nonsingular"):
        sp.examples.portfolio(sigma=[[0.1, 0.0], [0.2, 0.0], [0.0, 0.1]])
    with pytest.raises(ValueError, match="`T` must be > 0"):
        sp.examples.portfolio(T=0.0)
    problem = sp.examples.portfolio(z_mid=1.1)
    assert [float(s.t1) for s in problem.stages] == [1.5, 3.0]
    assert problem.stages[0].penalty is None


@pytest.mark.strict
def test_portfolio_shortfall_closed_forms_and_builders():
    """Cantelli's largest target meets the frontier's sd with equality; the exact
    shortfall probability against a simulation of x(T) = gamma - e^{rT} D(T) (written
    here); the builders' bound and errors."""
    var, rho = _zhou_li(1.3, **MARKET)
    r, T, x0 = MARKET["r"], MARKET["T"], MARKET["x0"]
    z_max = sp.examples.portfolio_shortfall_target(0.9, 0.05)
    var_max, _ = _zhou_li(z_max, **MARKET)
    assert var_max == pytest.approx(0.05 / 0.95 * (z_max - 0.9) ** 2, rel=1e-12)
    # the efficient wealth: D(T) = D0 exp(-3/2 rho T + sqrt(rho T) N), x(T) = gamma - e^{rT} D
    gamma = (1.3 - x0 * np.exp((r - rho) * T)) / (1 - np.exp(-rho * T))
    d0 = gamma * np.exp(-r * T) - x0
    rng = np.random.default_rng(1)
    xT = gamma - np.exp(r * T) * d0 * np.exp(
        -1.5 * rho * T + np.sqrt(rho * T) * rng.standard_normal(400_000)
    )
    assert xT.mean() == pytest.approx(1.3, abs=4 * xT.std() / 630) and xT.var() == pytest.approx(
        var, rel=0.05
    )
    hits = xT <= 0.9
    exact = float(sp.examples.portfolio_shortfall_probability(0.9, 1.3))
    assert abs(hits.mean() - exact) < 4 * hits.std() / np.sqrt(hits.size)
    problem = sp.examples.portfolio_shortfall()
    (bound,) = problem.stages[0].bounds
    assert bound.bound == "cantelli" and float(bound.probability) == pytest.approx(0.95)
    assert float(bound.beta[0]) == pytest.approx(z_max - 1e-3)
    assert float(bound.second_moment_bound()) == pytest.approx(0.05 / 0.95 * (z_max - 0.901) ** 2)
    with pytest.raises(ValueError, match="`level` must be below the riskless wealth"):
        sp.examples.portfolio_shortfall_target(1.2)
    with pytest.raises(ValueError, match="`z` must be above `level`"):
        sp.examples.portfolio_shortfall(z=0.8)
    # the market by keyword, its defaults filled in; an unknown keyword named
    assert sp.examples.portfolio_shortfall_target(0.9, 0.05, **MARKET) == z_max
    assert sp.examples.portfolio_shortfall_target(0.9, 0.05, T=2.0) != z_max
    with pytest.raises(
        TypeError, match="market's keywords are 'r', 'b', 'sigma', 'T', 'x0'; got 'rate'"
    ):
        sp.examples.portfolio_shortfall_probability(0.9, 1.3, rate=0.03)
    gates = sp.examples.robot_gates((1.0, 2.0), 0.8)
    assert [float(s.bounds[0].second_moment_bound()) for s in gates.stages] == pytest.approx(
        [0.2, 0.8]
    )
