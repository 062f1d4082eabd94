"""Closed forms and scipy's algebraic Riccati solver: references sharing no code."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import stochplan_jax as sp


@pytest.mark.strict
@pytest.mark.parametrize("x0,a,t0,T", [(0.0, 1.0, 0.0, 2.0), (1.5, -0.5, 0.5, 1.7)])
def test_steer_integrator_to_a_point(x0, a, t0, T):
    """dx = u dt, x(T) = a: value (a - x0)^2 / (T - t0), constant control."""
    stage = sp.Stage(T, [[0.0]], [[1.0]], constraint=sp.Constraint([[1.0]], [a]))
    plan = sp.solve(sp.Problem([x0], t0, (stage,)))
    assert plan.value == pytest.approx((a - x0) ** 2 / (T - t0), rel=1e-9)
    lam = plan.multiplier(0, jnp.array([x0]))
    expected_u = (a - x0) / (T - t0)
    # along the noiseless optimal path x(t) = x0 + u t the control stays constant
    for t in np.linspace(t0, T, 5):
        x = x0 + expected_u * (t - t0)
        u = plan.control(0, t, jnp.array([x]), lam)
        assert float(u[0]) == pytest.approx(expected_u, rel=1e-8)


@pytest.mark.strict
def test_geometric_brownian_second_moment():
    """dx = x dZ, no control: E x(T)^2 = x0^2 e^{T - t0} (Pi without the factor 1/2)."""
    x0, T = 1.3, 1.5
    stage = sp.Stage(
        T, [[0.0]], [[0.0]], G=[[[1.0]]], penalty=sp.Penalty(1.0, [[1.0]], [0.0])
    )
    plan = sp.solve(sp.Problem([x0], 0.0, (stage,)))
    assert plan.value == pytest.approx(x0**2 * np.exp(T), rel=1e-9)
    mom = sp.moments(plan)
    assert mom.cov[-1][0, 0] + mom.mean[-1][0] ** 2 == pytest.approx(x0**2 * np.exp(T), rel=1e-9)
    assert mom.mean[-1][0] == pytest.approx(x0, rel=1e-12)


@pytest.mark.strict
def test_riccati_approaches_care():
    """G = 0, a long stage, no constraint: P(t0) -> solve_continuous_are."""
    rng = np.random.default_rng(0)
    n, m = 3, 2
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    Lq = rng.standard_normal((n, n))
    Q = Lq @ Lq.T + 0.1 * np.eye(n)
    R = np.diag([1.0, 2.0])
    stage = sp.Stage(40.0, A, B, Q=Q, R=R)
    plan = sp.solve(sp.Problem(np.ones(n), 0.0, (stage,)))
    P_care = scipy.linalg.solve_continuous_are(A, B, Q, R)
    np.testing.assert_allclose(plan.stages[0].P(0.0), P_care, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(plan.stages[0].Phat0[:n, :n], P_care, rtol=1e-8, atol=1e-8)
