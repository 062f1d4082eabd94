"""Bad input to `moments` and the objectives read from them: a plan without a dense
solution or that did not solve, a time grid or cutoff out of range (eagerly and at run
time), a waypoint index or output of the wrong shape, and moments that overflow."""

import equinox as eqx
import jax
import numpy as np
import pytest
from helpers import _uncontrollable_problem, _with_values

import stochplan_jax as sp


def test_moments_needs_dense_plan(robot):
    plan = sp.solve(robot, dense=False)
    with pytest.raises(ValueError, match=r"no dense solution: call `solve\(problem, dense=True\)`"):
        sp.moments(plan)


def test_moments_grid_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(
        ValueError, match=r"`ts` must be non-decreasing times within \[t0, t_N\] = \[0.0, 6.0\]"
    ):
        sp.moments(plan, np.array([0.0, 7.0]))
    with pytest.raises(ValueError, match=r"`ts` must be a 1-D array"):
        sp.moments(plan, np.zeros((2, 2)))


def test_moments_of_a_failed_plan_is_a_clear_error():
    plan = sp.solve(_uncontrollable_problem(), throw=False)
    with pytest.raises(
        ValueError, match=r"`plan` did not solve, so its policy has no moments: The Gramian"
    ):
        sp.moments(plan)


@pytest.mark.extended
def test_moments_of_a_failed_plan_is_refused_under_jit_and_grad():
    """Traced, `plan.result` cannot be read: the check runs inside the computation."""
    import jax

    plan = sp.solve(_uncontrollable_problem(), throw=False)
    message = r"The Gramian W\(t_k\) of a constrained stage is singular"
    # under `jax.jit` the error surfaces as JAX's runtime error (eqx.filter_jit: Equinox's)
    runtime = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)
    with pytest.raises(runtime, match=message):
        jax.jit(lambda p: sp.moments(p).expected_cost)(plan)
    target = lambda p: p.stages[0].constraint.alpha  # noqa: E731

    def cost(alpha):
        problem = eqx.tree_at(target, _uncontrollable_problem(), alpha)
        return sp.moments(sp.solve(problem, throw=False)).expected_cost

    with pytest.raises(runtime, match=message):
        jax.jit(jax.grad(cost))(np.array([1.0]))


def test_grid_may_end_at_the_horizon_up_to_rounding():
    A, B = np.zeros((1, 1)), np.ones((1, 1))
    stages = tuple(
        sp.Stage(0.7 * (k + 1), A, B, constraint=sp.Constraint([[1.0]], [1.0])) for k in range(3)
    )
    problem = sp.Problem([0.0], 0.0, stages)
    assert float(problem.stages[-1].t1) != 2.1
    mom = sp.moments(sp.solve(problem), np.linspace(0.0, 2.1, 8))
    assert float(mom.ts_mean[-1][0]) == pytest.approx(1.0, abs=1e-9)


def test_objective_arguments_are_checked(robot_plan):
    import jax

    plan, mom = robot_plan
    c, C = np.eye(4)[0], np.eye(4)[:2]
    for call, match in [
        # an index past the last waypoint was clamped by JAX: the last waypoint's value
        (
            lambda: sp.output_mean_and_variance(mom, 99, c),
            r"`k` must be a waypoint index in 0..2; got 99",
        ),
        (
            lambda: sp.output_mean_and_variance(mom, -1, c),
            r"`k` must be a waypoint index in 0..2; got -1",
        ),
        (
            lambda: sp.output_mean_and_variance(mom, 1.0, c),
            r"`k` must be a waypoint index .*got 1.0",
        ),
        (
            lambda: sp.output_mean_and_variance(mom, 1, np.ones(3)),
            r"`c` must have shape \(4,\); got \(3,\)",
        ),
        (
            lambda: sp.position_spread(mom, 1, np.ones(4)),
            r"`C` must have shape \(p, 4\); got \(4,\)",
        ),
        (
            lambda: sp.ball_exit_bound(mom, 1, C, np.ones(3), 1.0),
            r"`centre` must have shape \(2,\)",
        ),
        (
            lambda: sp.ball_exit_bound(mom, 1, C, np.zeros(2), 0.0),
            r"`radius` must be a positive, finite number; got 0.0",
        ),
        (lambda: sp.gaussian_tail(mom, 1, c, np.nan), r"`level` must be finite; got nan"),
        (
            lambda: sp.cantelli_tail(mom, 1, c, np.ones(3)),
            r"`level` must be a scalar; got shape \(3,\)",
        ),
        (
            lambda: sp.expected_energy(plan),
            r"`mom` must be the Moments from `sp.moments\(plan\)`; got Plan",
        ),
    ]:
        with pytest.raises(ValueError, match=match):
            call()
    with pytest.raises(Exception, match=r"`k` must be a waypoint index in 0..2"):
        jax.block_until_ready(jax.jit(lambda k: sp.output_mean_and_variance(mom, k, c)[0])(5))
    # X(t0) = x0 is deterministic: the tails are the probabilities themselves, not 0/0
    mu0 = float(c @ np.asarray(mom.mean[0]))
    assert float(sp.gaussian_tail(mom, 0, c, mu0 - 1.0)) == 1.0
    assert float(sp.gaussian_tail(mom, 0, c, mu0)) == 0.0
    assert float(sp.cantelli_tail(mom, 0, c, mu0)) == 1.0
    assert float(sp.cantelli_tail(mom, 0, c, mu0 + 1.0)) == 0.0


def test_moments_grid_and_cutoff_are_checked_now_and_at_run_time(robot_plan):
    import jax
    import jax.numpy as jnp

    plan, _ = robot_plan
    # a lone NaN passed the sortedness check and ended in max_steps
    with pytest.raises(
        ValueError,
        match=r"`ts` must be non-decreasing times within \[t0, t_N\] = \[0.0, 6.0\]; got \[nan\]",
    ):
        sp.moments(plan, [np.nan])
    for bad in (None, "abc", True):
        with pytest.raises(ValueError, match=r"`cutoff` must be in \(0, 0.5\); got "):
            sp.Replanning(bad)
    # traced, an unsorted grid reached diffrax ("saveat.ts must be increasing"), and a
    # cutoff outside (0, 0.5) ran into max_steps
    with pytest.raises(Exception, match=r"`ts` must be non-decreasing times within \[t0, t_N\]"):
        jax.block_until_ready(
            jax.jit(lambda ts: sp.moments(plan, ts).ts_mean)(jnp.array([2.0, 1.0, 5.0]))
        )
    # (the moments read the cutoff through `checked_cutoff`: checked here alone, which
    # compiles a tiny program instead of the re-planning moments)
    with pytest.raises(Exception, match=r"`cutoff` must be in \(0, 0.5\)"):
        jax.block_until_ready(jax.jit(lambda c: sp.Replanning(c).checked_cutoff())(5.0))
    assert float(jax.jit(lambda c: sp.Replanning(c).checked_cutoff())(0.25)) == 0.25


def test_moments_that_overflow_are_never_a_success(robot_plan):
    """The plan is finite, its moments' sum is not (penalty weights of a plan edited
    to overflow the expected cost): an error naming the cause, not a success."""
    plan, exact = robot_plan
    # each penalty's expected cost near 1e308: finite alone, their sum is not
    weights = [
        1e308 / float(c) * float(s.penalty.weight)
        for c, s in zip(exact.penalty_cost, plan.problem.stages, strict=True)
    ]
    pick = lambda p: [s.penalty.weight for s in p.problem.stages]  # noqa: E731
    edited = _with_values(plan, pick, [jax.numpy.asarray(w) for w in weights])
    with pytest.raises(sp.SolveError, match=r"the moments came out infinite or NaN"):
        sp.moments(edited)
