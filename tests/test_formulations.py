"""The precommitted formulation against the stagewise one, exact moments, a brute-force
dual, Monte Carlo and finite differences."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import random_problem

import stochplan_jax as sp
from stochplan_jax import cli

PRE = "precommitted"


def _scaled_investment():
    return sp.examples.investment(P0=1.0, weight=0.5)


@pytest.mark.strict
@pytest.mark.parametrize("name", ["robot", "investment"])
def test_identity_and_unconditional_residuals(name, robot):
    problem = robot if name == "robot" else _scaled_investment()
    plan = sp.solve(problem, formulation=PRE)
    assert plan.formulation == PRE
    mom = sp.moments(plan)
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-8)
    for k, stage in enumerate(problem.stages):
        if stage.constraint is not None:  # E{C X(t_k)} = alpha_k for the mean from x0
            np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-8)
    stagewise = sp.solve(problem)
    assert float(plan.value) < float(stagewise.value)  # two or more constraints: lower


@pytest.mark.slow
def test_never_above_stagewise_and_equal_for_one_stage():
    """Six random 3-stage problems of one structure (one compilation), then the cases."""
    for seed in range(6):
        multi = random_problem(seed, 3, 2, 2, 3, constraint_ranks=[2, 0, 1])
        pre = sp.solve(multi, formulation=PRE, dense=False).value
        stw = sp.solve(multi, dense=False).value
        assert float(pre) <= float(stw) * (1 + 1e-10), seed
    pre = sp.solve(multi, formulation=PRE)  # the last of the six, now dense
    assert float(pre.value) < float(sp.solve(multi, dense=False).value)
    mom = sp.moments(pre)
    assert float(mom.expected_cost) == pytest.approx(float(pre.value), rel=1e-8)
    for k, r in enumerate(mom.residuals):
        if r is not None:
            np.testing.assert_allclose(r, 0.0, atol=1e-8, err_msg=f"stage {k}")
    one = random_problem(0, 3, 2, 2, 1, constraint_ranks=[2])
    assert float(sp.solve(one, formulation=PRE).value) == pytest.approx(
        float(sp.solve(one).value), rel=1e-11
    )


def _with_multiplier(plan, lam):
    """The plan whose policy holds the multiplier `lam` (whatever x0 is)."""
    Lam = plan.stages[0].multiplier_map
    fixed = jnp.zeros_like(Lam).at[:, -1].set(lam)  # lam = fixed @ (x0, 1)
    return eqx.tree_at(lambda p: p.stages[0].multiplier_map, plan, fixed)


def test_multipliers_maximise_the_lagrangian_dual(robot):
    """Brute force: g(lam) = E{cost} + 2 lam . r, from exact moments, maximised directly.

    For a fixed multiplier the plan's policy minimises the Lagrangian, so g is the dual
    function: concave, maximal where every residual r vanishes, its maximum the value.
    The multiplier enters the closed loop as a constant input, so the moments, and g,
    are exactly quadratic in it: 1 + p + p(p+1)/2 values of g give its gradient and
    Hessian by differences, and scipy solves for the maximiser. The quadratic model is
    checked against g at points it was not built from.
    """
    plan = sp.solve(robot, formulation=PRE)
    constrained = [k for k, s in enumerate(robot.stages) if s.constraint is not None]

    @jax.jit
    def dual(lam):
        mom = sp.moments(_with_multiplier(plan, lam))
        r = jnp.concatenate([mom.residuals[k] for k in reversed(constrained)])  # latest first
        return mom.expected_cost + 2 * lam @ r, r

    def g(x):
        return float(dual(jnp.asarray(x, dtype=jnp.float64))[0])

    lam_star = np.asarray(plan.multiplier(0, robot.x0))
    p = lam_star.size
    eye = np.eye(p)
    g0 = g(np.zeros(p))
    plus = np.array([g(e) for e in eye])
    minus = np.array([g(-e) for e in eye])
    grad = (plus - minus) / 2
    hess = np.diag(plus + minus - 2 * g0)
    for i in range(p):
        for j in range(i + 1, p):
            hess[i, j] = hess[j, i] = g(eye[i] + eye[j]) - plus[i] - plus[j] + g0
    assert np.all(scipy.linalg.eigvalsh(hess) < 0)  # concave: a unique maximum
    x = scipy.linalg.solve(hess, -grad, assume_a="sym")

    def model(y):
        return g0 + grad @ y + 0.5 * y @ hess @ y

    rng = np.random.default_rng(0)
    for y in [x, *rng.normal(size=(3, p))]:  # the quadratic model is g itself
        assert model(y) == pytest.approx(g(y), rel=1e-9, abs=1e-9)
    assert g(x) == pytest.approx(float(plan.value), rel=1e-8)  # the dual's maximum
    np.testing.assert_allclose(x, lam_star, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(dual(jnp.asarray(lam_star))[1], 0.0, atol=1e-8)
    assert g(lam_star + 0.1) < float(plan.value)  # a maximum


def test_monte_carlo_agrees(robot):
    plan = sp.solve(robot, formulation=PRE)
    mc = sp.monte_carlo(plan, jax.random.key(3), n_paths=20_000, dt=1e-3, progress=False)
    mom = sp.moments(plan)
    assert abs(float(mc.cost_mean) - float(mom.expected_cost)) <= 4 * float(mc.cost_stderr) + 0.05
    for k in (1, 2):
        err = np.abs(np.asarray(mc.mean[k]) - np.asarray(mom.mean[k]))
        assert np.all(err <= 4 * np.asarray(mc.mean_stderr[k]) + 5e-3), (k, err)


def test_value_gradients_match_finite_differences(robot):
    def value(w, beta):
        p = eqx.tree_at(
            lambda p: (p.stages[0].penalty.weight, p.stages[1].constraint.alpha), robot, (w, beta)
        )
        return sp.solve(p, formulation=PRE, dense=False).value

    w, beta = jnp.array(7.0), robot.stages[1].constraint.alpha
    gw, gb = jax.jit(jax.grad(value, argnums=(0, 1)))(w, beta)
    h = 1e-5
    fd_w = (value(w + h, beta) - value(w - h, beta)) / (2 * h)
    assert float(gw) == pytest.approx(float(fd_w), rel=1e-6)
    e = jnp.eye(beta.shape[0])[2]
    fd_b = (value(w, beta + h * e) - value(w, beta - h * e)) / (2 * h)
    assert float(gb[2]) == pytest.approx(float(fd_b), rel=1e-6)


@pytest.mark.strict
def test_precommitted_plan_refuses_what_it_does_not_have(robot):
    plan = sp.solve(robot, formulation=PRE)
    with pytest.raises(ValueError, match=r"cost-to-go from t0 only \(stage 0\); got stage 1"):
        plan.cost_to_go(1, robot.x0)
    with pytest.raises(ValueError, match=r"multiplier at t0 only \(stage 0\); got stage 1"):
        plan.multiplier(1, robot.x0)
    with pytest.raises(ValueError, match=r"`formulation` must be one of 'stagewise', "):
        sp.solve(robot, formulation="pre")
    lam = plan.multiplier(0, robot.x0)
    p1 = plan.stages[1].W0.shape[0]  # stage 1 holds the first p_1 entries
    u = plan.control(1, 4.0, robot.x0, lam[:p1])
    assert u.shape == (2,) and bool(jnp.all(jnp.isfinite(u)))


def test_cli_formulation_flag(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert cli.main(["solve", "--formulation", PRE, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "precommitted (each waypoint constraint holds for the mean from (t0, x0))" in printed
    result = json.loads(out.read_text())
    assert result["formulation"] == PRE
    assert result["value"] == pytest.approx(
        float(sp.solve(sp.examples.robot(), formulation=PRE).value)
    )


def test_compare_command_and_the_replanning_policy(tmp_path, capsys):
    """`stochplan compare`: precommitted <= stagewise <= re-planning, constraints hold."""
    out = tmp_path / "cmp.json"
    assert cli.main(["compare", "--cutoff", "0.01", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| replanning (cutoff 0.01) | - |" in printed
    rows = {r["policy"]: r for r in json.loads(out.read_text())["policies"]}
    stw, pre, rp = rows["stagewise"], rows["precommitted"], rows["replanning"]
    assert stw["expected_cost"] == pytest.approx(stw["value"], rel=1e-8)
    assert pre["expected_cost"] == pytest.approx(pre["value"], rel=1e-8)
    assert pre["value"] < stw["value"] < rp["expected_cost"]
    for r in rows.values():
        assert r["max_residual"] < 1e-8, r["policy"]
    # it pins the constrained outputs: far smaller waypoint variances than the optimum
    assert rp["waypoint_variance"][0][0] < 1e-2 * stw["waypoint_variance"][0][0]


def test_replanning_equals_the_optimum_without_noise_and_costs_more_with_it(robot):
    quiet = eqx.tree_at(
        lambda p: (p.stages[0].G, p.stages[1].G),
        robot,
        (jnp.zeros_like(robot.stages[0].G), jnp.zeros_like(robot.stages[1].G)),
    )
    plan = sp.solve(quiet)
    mom = sp.moments(plan, policy=sp.Replanning(cutoff=1e-2))
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-7)
    # with noise, by Monte Carlo (the fast engine; the gain at each step's left end).
    # Euler's bias near a waypoint, where the gain is ~1/dt, is O(dt): at dt = 1e-2 the
    # final velocity's mean is off by 0.04, at 1e-3 by 0.004 (measured)
    noisy = sp.solve(robot)
    mc = sp.monte_carlo(noisy, jax.random.key(4), n_paths=4096, dt=1e-3, policy=sp.Replanning())
    assert float(mc.cost_mean) - 4 * float(mc.cost_stderr) > float(noisy.value)
    for k in (1, 2):
        C, alpha = robot.stages[k - 1].constraint.C, robot.stages[k - 1].constraint.alpha
        mean = C @ mc.mean[k]
        se = jnp.sqrt(jnp.diag(C @ jnp.diag(mc.mean_stderr[k] ** 2) @ C.T))
        assert bool(jnp.all(jnp.abs(mean - alpha) <= 4 * se + 6e-3)), (k, mean, alpha, se)


def test_policy_arguments_are_checked(robot):
    plan = sp.solve(robot)
    with pytest.raises(
        ValueError,
        match=r"`policy` must be a policy \(a `stochplan_jax.AbstractPolicy`, such as `stochplan_jax.Optimal\(\)` or `stochplan_jax.Replanning\(cutoff\)`\); got 'x'",
    ):
        sp.moments(plan, policy="x")
    with pytest.raises(ValueError, match=r"needs a stagewise plan, got a precommitted one"):
        sp.moments(sp.solve(robot, formulation=PRE), policy=sp.Replanning())
    with pytest.raises(ValueError, match=r"`cutoff` must be in \(0, 0.5\); got 0.0"):
        sp.Replanning(cutoff=0.0)
    with pytest.raises(ValueError, match=r"runs on the `EulerMaruyama` engine.*DiffraxEngine"):
        sp.monte_carlo(
            plan,
            jax.random.key(0),
            n_paths=8,
            dt=0.1,
            policy=sp.Replanning(),
            engine=sp.DiffraxEngine(),
        )
