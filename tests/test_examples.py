"""The worked examples' builders: the chemostat's linearisation and its metadata."""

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
    for name in ("robot", "investment", "chemostat"):
        ex = sp.examples.example(name)
        assert ex.name == name
        assert len(ex.state_labels) == ex.problem.n == len(ex.state_offset)
        assert len(ex.control_labels) == ex.problem.stages[0].m == len(ex.control_offset)
    assert sp.examples.example("robot", w1=3.0).problem.stages[0].penalty.weight == 3.0
    with pytest.raises(ValueError, match="`name` must be one of"):
        sp.examples.example("pendulum")
    with pytest.raises(ValueError, match="`D_star` must be in"):
        sp.examples.chemostat(D_star=0.6)
