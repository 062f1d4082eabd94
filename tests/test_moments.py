"""The exact-moment identity (value = expected cost), residuals, and Monte Carlo."""

import numpy as np
import pytest
from helpers import STRUCTURES, euler_maruyama, random_problem
from hypothesis import given, settings
from hypothesis import strategies as st

import stochplan_jax as sp


def _identity_holds(plan, mom, rel=1e-6):
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=rel)


@pytest.mark.strict
@pytest.mark.parametrize("name", ["robot", "investment"])
def test_identity_and_residuals_on_examples(name, request):
    problem = request.getfixturevalue(name)
    plan = sp.solve(problem)
    mom = sp.moments(plan)
    _identity_holds(plan, mom)
    for k, stage in enumerate(problem.stages):
        scale = max(1.0, float(np.max(np.abs(stage.constraint.alpha))))
        np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-7 * scale)


@pytest.mark.strict
def test_investment_targets_as_documented(investment):
    mom = sp.moments(sp.solve(investment))
    P0 = 1e5
    y = mom.mean[1:, 1] - mom.mean[1:, 0]  # E{V - P} at t = 10, 20, 30
    np.testing.assert_allclose(y, P0 * (3.0 ** (np.arange(1, 4) / 3) - 1), rtol=1e-9)
    assert y[-1] == pytest.approx(2 * P0, rel=1e-9)


@pytest.mark.strict
@pytest.mark.parametrize("shape", ["scalar", "scan", "seed7", "seed11"])
@settings(max_examples=3)
@given(seed=st.integers(0, 2**31 - 1), per_stage=st.booleans())
def test_identity_on_random_problems(shape, seed, per_stage):
    """Random values on fixed structures (helpers.STRUCTURES): one compilation each."""
    problem = random_problem(seed, **STRUCTURES[shape], per_stage_dynamics=per_stage)
    plan = sp.solve(problem)
    mom = sp.moments(plan)
    _identity_holds(plan, mom)
    for k, stage in enumerate(problem.stages):
        if stage.constraint is not None:
            np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-7)
        else:
            assert mom.residuals[k] is None


@pytest.mark.strict
@pytest.mark.extended
def test_moments_on_a_time_grid(robot):
    """Grid moments equal the waypoint moments of the same problem split at the grid.

    Splitting a stage without a constraint leaves the problem unchanged, so the split
    problem's stage-end moments (another code path) are the reference.
    """
    plan = sp.solve(robot)
    ts = np.array([0.0, 1.0, 3.0, 4.5, 6.0])
    mom = sp.moments(plan, ts)
    s0, s1 = robot.stages
    fields = ("A", "B", "G", "Q", "S", "R", "q", "r", "rho")
    bare = lambda s, t: sp.Stage(t, **{k: getattr(s, k) for k in fields})  # noqa: E731
    split = sp.Problem(robot.x0, robot.t0, (bare(s0, 1.0), s0, bare(s1, 4.5), s1))
    ref = sp.moments(sp.solve(split))
    for j, k in [(1, 1), (2, 2), (3, 3), (4, 4)]:
        np.testing.assert_allclose(mom.ts_mean[j], ref.mean[k], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(mom.ts_cov[j], ref.cov[k], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(mom.ts_mean[0], robot.x0, atol=1e-12)
    assert float(ref.expected_cost) == pytest.approx(float(plan.value), rel=1e-8)


@pytest.mark.parametrize("name", ["robot", "random"])
def test_monte_carlo_agrees_with_exact_moments(name, request):
    """A numpy Euler-Maruyama run: mean and cost within 4 standard errors."""
    if name == "robot":
        problem, dt = request.getfixturevalue("robot"), 2e-3
    else:
        problem, dt = random_problem(7, 2, 1, 2, 2, constraint_ranks=[0, 2]), 2e-3
    plan = sp.solve(problem)
    mom = sp.moments(plan)
    n_paths = 4000
    sim = euler_maruyama(plan, n_paths, dt, seed=1)
    for k in range(1, len(problem.stages) + 1):
        xs = sim["x"][k]
        se = xs.std(axis=0, ddof=1) / np.sqrt(n_paths)
        assert np.all(np.abs(xs.mean(axis=0) - mom.mean[k]) <= 4 * se + 1e-9), (k, xs.mean(0), mom.mean[k], se)
    se_cost = sim["cost"].std(ddof=1) / np.sqrt(n_paths)
    assert abs(sim["cost"].mean() - float(mom.expected_cost)) <= 4 * se_cost


def _moved(problem, shift):
    """`problem` with its start and every stage's end moved by `shift`, each sum rounded
    as floating point rounds it (at 1e16 only even times are kept: the robot's t_1 = 3
    becomes 4)."""
    import equinox as eqx

    where = lambda p: (p.t0, *(s.t1 for s in p.stages))  # noqa: E731
    return eqx.tree_at(where, problem, tuple(t + shift for t in where(problem)))


@pytest.mark.parametrize("origin", [1e9, 1e16])
def test_moments_do_not_depend_on_the_time_origin(robot, origin):
    """Moving every time by a constant changes nothing but the rounding of the moved
    times. The reference is the moved problem moved back (the differences are exact), so
    it has the times the move made. The plan used to be read at (t_k + s L - t_k) / L,
    which keeps only a few digits of s at a large t_k: max steps at 1e9, and at 1e16 a
    successful result 74% off, with residuals of 0.8."""
    moved = _moved(robot, origin)
    back = _moved(moved, -origin)
    plan, ref_plan = sp.solve(moved), sp.solve(back)
    assert float(plan.value) == pytest.approx(float(ref_plan.value), rel=1e-12)
    ts = np.array([0.0, 1.0, 3.0, 4.5, 6.0]) + origin  # a grid keeps absolute times
    mom, ref = sp.moments(plan, ts), sp.moments(ref_plan, ts - origin)
    assert mom.result == sp.RESULTS.successful
    _identity_holds(plan, mom, rel=1e-9)
    np.testing.assert_array_equal(mom.times, moved.times)
    assert float(mom.expected_cost) == pytest.approx(float(ref.expected_cost), rel=1e-11)
    for name in ("mean", "cov", "ts_mean", "ts_cov", "energy", "penalty_cost"):
        np.testing.assert_allclose(getattr(mom, name), getattr(ref, name), rtol=1e-10, atol=1e-12)
    pairs = zip((*mom.residuals, *mom.output_variance), (*ref.residuals, *ref.output_variance), strict=True)
    for a, b in pairs:
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.extended  # a vmapped moments program of its own
def test_vmapped_moments_report_each_elements_result():
    """`throw=False` under `jax.vmap`, over problems solved with `throw=False` inside: a
    failed element (a singular Gramian: no control) gives its own code and NaN values,
    without raising for the batch or integrating its NaNs up to `max_steps`; the other
    is as alone. It used to raise for the batch."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    problem = random_problem(3, **STRUCTURES["scalar"])

    def both(scale):
        scaled = eqx.tree_at(lambda p: p.stages[0].B, problem, scale * problem.stages[0].B)
        plan = sp.solve(scaled, throw=False)
        mom = sp.moments(plan, throw=False)
        return plan.value, plan.result, mom.result, mom.expected_cost, mom.mean

    value, solved, result, cost, mean = jax.vmap(both)(jnp.array([1.0, 0.0]))
    codes = [int(sp.RESULTS.successful._value), int(sp.RESULTS.singular_gramian._value)]
    assert solved._value.tolist() == result._value.tolist() == codes
    assert float(cost[0]) == pytest.approx(float(value[0]), rel=1e-6)
    assert bool(jnp.all(jnp.isnan(mean[1, 1:]))) and bool(jnp.isnan(cost[1]))
