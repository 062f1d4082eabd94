"""Monte Carlo of a nonlinear plan on the nonlinear SDE itself, and the correction that
puts the SDE's mean on the waypoints (notes §10): the engine against an Euler-Maruyama
loop written here from the model's functions and the plan's `control`, and the
corrected mean against the targets on paths the correction never saw."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cubic_problem

import stochplan_jax as sp

jax.config.update("jax_enable_x64", True)


# a cubic drift with state-multiplicative noise (sigma = 0.3): the SDE's mean falls below
# the noise-free nominal (E x^3 > x^3 where x > 0), by a few hundredths at t = 1
@pytest.fixture(scope="module")
def cubic():
    # the variance penalty makes the feedback act (without it the plan is open loop)
    return sp.solve_nonlinear(cubic_problem(0.3, q=0.0), knots_per_stage=9)


def _euler(plan, key, n_paths: int, steps: int):
    """The plan's closed loop on the nonlinear SDE by Euler-Maruyama, written from the
    model's functions and `plan.control` (no code of the library's engines): the
    states at t = 1 and the costs, the running cost by the trapezoidal rule plus the
    penalty |x(1) - 0.5|^2."""
    stage = plan.problem.stages[0]
    h = 1.0 / steps
    x = jnp.ones((n_paths, 1))
    lam = jax.vmap(lambda x: plan.multiplier(0, x))(x)
    control = jax.jit(jax.vmap(lambda t, x, lam: plan.control(0, t, x, lam), in_axes=(None, 0, 0)))
    cost = jnp.zeros(n_paths)
    for j in range(steps):
        t = j * h
        u = control(t, x, lam)
        dZ = jnp.sqrt(h) * jax.random.normal(jax.random.fold_in(key, j), (n_paths, 1))
        f = jax.vmap(stage.drift, in_axes=(None, 0, 0, None))(t, x, u, plan.problem.args)
        s = jax.vmap(stage.diffusion, in_axes=(None, 0, 0, None))(t, x, u, plan.problem.args)
        cost = cost + h * jnp.sum(u * u, axis=1)
        x = x + h * f + jnp.einsum("pad,pd->pa", s, dZ)
        if j == 0:
            cost = cost - 0.5 * h * jnp.sum(u * u, axis=1)
    u = control(1.0, x, lam)
    cost = cost + 0.5 * h * jnp.sum(u * u, axis=1) + (x[:, 0] - 0.5) ** 2
    return np.asarray(x[:, 0]), np.asarray(cost)


@pytest.mark.extended
def test_the_engine_simulates_the_nonlinear_sde_under_the_plan(cubic):
    assert cubic.result == sp.RESULTS.successful
    n, steps = 8192, 50
    mc = sp.monte_carlo(cubic, jax.random.key(0), n_paths=n, dt=1.0 / steps)
    x, cost = _euler(cubic, jax.random.key(1), n, steps)
    # the waypoint mean and variance, and the expected cost: two independent
    # estimates of one value each, their difference within 4 standard errors
    var_se = np.sqrt(np.mean((x - x.mean()) ** 4) - x.var() ** 2) / np.sqrt(n)
    assert cost.std() > 0.1 * cost.mean()  # the feedback acts on a random state
    for engine, own, own_se in (
        (mc.mean[1, 0], x.mean(), x.std() / np.sqrt(n)),
        (mc.cov[1, 0, 0], x.var(), var_se),
        (mc.cost_mean, cost.mean(), cost.std() / np.sqrt(n)),
    ):
        se = float(np.sqrt(2) * own_se)
        assert abs(float(engine) - own) < 4 * se, (float(engine), own, se)
    # the mean misses the target by far more than its standard error: nominal is not mean
    miss = float(mc.residuals[0][0])
    assert miss < -10 * float(mc.output_mean_stderr[0][0])
    # the residual is that of the model's state against the problem's target
    np.testing.assert_allclose(mc.residuals[0], mc.output_mean[0] - 0.5, rtol=1e-12)


@pytest.mark.extended
def test_a_sweep_that_fills_the_iterations_dense_buffer_is_run_again(cubic, monkeypatch):
    """The iteration's sweeps keep a short dense buffer, grown fourfold where a stage
    fills it: from a buffer of 4 steps (this problem's stages take more) the plan is
    the same, to rounding, as from the default one."""
    from stochplan_jax._nonlinear import _iteration

    steps = max(int(s.num_steps) for s in cubic.deviation.stages)
    assert steps > 4
    monkeypatch.setattr(_iteration, "FIRST_LENGTH", 4)
    again = sp.solve_nonlinear(cubic.problem, knots_per_stage=9)
    assert again.result == sp.RESULTS.successful and again.iterations == cubic.iterations
    np.testing.assert_allclose(again.value, cubic.value, rtol=1e-12)
    np.testing.assert_allclose(again.nominal.us, cubic.nominal.us, rtol=0, atol=1e-12)


@pytest.mark.extended
def test_the_corrected_plan_puts_the_mean_on_the_waypoint(cubic):
    fit = sp.correct_mean(cubic, jax.random.key(2), n_paths=8192, dt=0.02)
    assert fit.converged
    first, last = float(fit.miss[0][0][0]), float(fit.miss[-1][0][0])
    assert abs(last) <= 0.5 * float(fit.stderr[-1][0][0]) < abs(first)
    # the nominal is aimed past the target by about the uncorrected miss
    assert float(fit.plan.shift[0][0]) == pytest.approx(-first, rel=0.2)
    np.testing.assert_allclose(fit.plan.nominal.xs[0, -1, 0], 0.5 + fit.plan.shift[0][0], atol=1e-7)
    # on paths the correction never saw, the mean meets the target within 4 SE
    check = sp.monte_carlo(fit.plan, jax.random.key(3), n_paths=8192, dt=0.02)
    assert abs(float(check.residuals[0][0])) < 4 * float(check.output_mean_stderr[0][0])
    assert "round" in str(fit)


@pytest.mark.extended
def test_a_nonlinear_run_is_refused_what_it_cannot_do(cubic):
    with pytest.raises(ValueError, match=r"`engine` must simulate a nonlinear model"):
        sp.monte_carlo(cubic, jax.random.key(0), n_paths=16, dt=0.1, engine=sp.DiffraxEngine())
    with pytest.raises(ValueError, match=r"`plan` must be a stochplan_jax.NonlinearPlan"):
        sp.correct_mean(cubic.deviation, jax.random.key(0), n_paths=16, dt=0.1)
    with pytest.raises(ValueError, match=r"`tolerance` must be a finite real number > 0"):
        sp.correct_mean(cubic, jax.random.key(0), n_paths=16, dt=0.1, tolerance=0.0)
    with pytest.raises(ValueError, match=r"`options` must not set `nominal`"):
        sp.correct_mean(cubic, jax.random.key(0), n_paths=16, dt=0.1, options=dict(nominal=None))


def test_a_bad_shift_is_refused_before_any_work():
    problem = cubic_problem(0.3)
    (stage,) = problem.stages
    free = sp.NonlinearStage(2.0, stage.drift, stage.diffusion, stage.cost)
    two = sp.NonlinearProblem(problem.x0, [stage, free], m=1, args=problem.args)
    with pytest.raises(ValueError, match=r"`shift\[0\]` must have the shape of stage 0's target"):
        sp.solve_nonlinear(problem, shift=[jnp.zeros(2)])
    with pytest.raises(ValueError, match=r"`shift` must list one entry per stage \(1\)"):
        sp.solve_nonlinear(problem, shift=[None, None])
    with pytest.raises(ValueError, match=r"`shift\[1\]` must be None: stage 1 has no constraint"):
        sp.solve_nonlinear(two, shift=[None, [0.1]])
    with pytest.raises(ValueError, match=r"`shift\[0\]` must be finite"):
        sp.solve_nonlinear(problem, shift=[[np.nan]])


def _chemostat_plan():
    start = sp.examples.chemostat_start()
    return sp.solve_nonlinear(sp.examples.chemostat(nonlinear=True), nominal=start)


def _unicycle_plan():
    return sp.solve_nonlinear(sp.examples.unicycle(), nominal=sp.examples.unicycle_start())


@pytest.mark.slow
@pytest.mark.parametrize("build, dt", [(_chemostat_plan, 0.02), (_unicycle_plan, 0.01)])
def test_at_a_hundred_thousand_paths_the_corrected_mean_meets_every_waypoint(build, dt):
    """The criterion of the worked examples: at 10^5 paths on the nonlinear SDE, the
    corrected plan's mean of every constrained output within 4 SE of its target, on
    paths independent of the correction's (its own error counted: as many paths); the
    uncorrected plan misses some waypoint by more than 4 SE at that many paths (the
    second-order miss the correction removes). Printed for the record."""
    n = 100_000
    plan = build()
    assert plan.result == sp.RESULTS.successful
    fit = sp.correct_mean(plan, jax.random.key(10), n_paths=n, dt=dt)
    assert fit.converged
    before = sp.monte_carlo(plan, jax.random.key(11), n_paths=n, dt=dt)
    after = sp.monte_carlo(fit.plan, jax.random.key(11), n_paths=n, dt=dt)
    z_before, z_after = [], []
    for i, k in enumerate(fit.stages):
        own = np.asarray(fit.stderr[-1][i])
        miss, se = np.asarray(after.residuals[i]), np.asarray(after.output_mean_stderr[i])
        z_after.append(miss / np.hypot(se, own))
        z_before.append(np.asarray(before.residuals[i]) / np.asarray(before.output_mean_stderr[i]))
        print(f"stage {k}: uncorrected miss {z_before[-1]} SE, corrected {z_after[-1]} SE")
    assert np.all(np.abs(np.concatenate(z_after)) <= 4), z_after
    assert np.max(np.abs(np.concatenate(z_before))) > 4, z_before
