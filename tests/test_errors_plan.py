"""Bad arguments to a plan's methods (`cost_to_go`, `multiplier`, `control`, `gains`, and
a stage's `P`, `W` and `N`): refused naming the argument, eagerly and at run time under
`jax.jit`."""

import numpy as np
import pytest

import stochplan_jax as sp


def test_plan_method_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match=r"`k` must be a stage index in 0..1; got 2"):
        plan.cost_to_go(2, robot.x0)
    with pytest.raises(
        ValueError, match=r"stage 0 works towards a constraint: pass the held multiplier `lam`"
    ):
        plan.control(0, 0.5, robot.x0)


@pytest.mark.strict
def test_plan_method_argument_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match=r"`x` must be a state of shape \(4,\); got \(3,\)"):
        plan.cost_to_go(0, np.ones(3))
    with pytest.raises(ValueError, match=r"`x` must be a state of shape \(4,\); got \(5,\)"):
        plan.multiplier(0, np.ones(5))
    with pytest.raises(
        ValueError, match=r"`t` must lie in stage 0's interval \[0.0, 3.0\]; got 10.0"
    ):
        plan.control(0, 10.0, robot.x0, np.zeros(1))
    with pytest.raises(
        ValueError, match=r"`lam` must be the multiplier on stage 0 of shape \(1,\); got \(2,\)"
    ):
        plan.control(0, 1.0, robot.x0, np.zeros(2))
    assert float(plan.cost_to_go(np.int64(0), robot.x0)) == pytest.approx(float(plan.value))


# (not in the strict step: there its type checker refuses some of these kinds first)
def test_plan_method_arguments_of_the_wrong_kind_or_value(robot_plan):
    plan, _ = robot_plan
    # each of these returned NaN, a complex number, another stage's value, or a bare
    # error from inside JAX or numpy
    x = np.zeros(4)
    for call, match in [
        (lambda: plan.cost_to_go(0, np.full(4, np.nan)), r"`x` must be finite; got \[nan"),
        (lambda: plan.cost_to_go(0, x + 1j), r"`x` must be real; got dtype complex128"),
        (lambda: plan.cost_to_go(True, x), r"`k` must be a stage index in 0..1; got True"),
        (lambda: plan.cost_to_go(0, "abc"), r"`x` must be an array of real numbers; got str"),
        (lambda: plan.multiplier(0, None), r"`x` must be an array of real numbers; got NoneType"),
        (lambda: plan.control(0, 0.1, x, lam=[np.nan]), r"`lam` must be finite"),
        (
            lambda: plan.gains(0, np.array([0.1, 0.2])),
            r"`t` must be a scalar time; got shape \(2,\)",
        ),
        (lambda: plan.gains(0, 0.1 + 0j), r"`t` must be real"),
        (
            lambda: plan.stages[0].P(100.0),
            r"`t` must lie in the stage's interval \[0.0, 3.0\]; got 100.0",
        ),
        (lambda: plan.stages[0].P(np.nan), r"`t` must lie in the stage's interval .*got nan"),
        (lambda: plan.stages[0].W(-100.0), r"`t` must lie in the stage's interval"),
        (lambda: plan.stages[1].N(np.array([4.0, 5.0])), r"`t` must be a scalar time"),
    ]:
        with pytest.raises(ValueError, match=match):
            call()


def test_plan_method_arguments_are_checked_at_run_time_under_jit(robot_plan):
    import jax
    import jax.numpy as jnp

    plan, _ = robot_plan
    # traced, a time outside the stage extrapolated the dense solution (NaN or worse)
    with pytest.raises(Exception, match=r"`t` must lie in stage 0's interval"):
        jax.block_until_ready(jax.jit(lambda t: plan.gains(0, t)[0])(100.0))
    with pytest.raises(Exception, match=r"`t` must lie in the stage's interval"):
        jax.block_until_ready(jax.jit(lambda t: plan.stages[0].P(t))(jnp.nan))
    with pytest.raises(Exception, match=r"`x` must be finite"):
        jax.block_until_ready(jax.jit(lambda x: plan.cost_to_go(0, x))(jnp.full(4, jnp.nan)))
    # and inside the interval the checked methods are the unchecked evaluation
    ts = jnp.linspace(0.0, 3.0, 4)
    np.testing.assert_array_equal(
        jax.vmap(plan.stages[0].P)(ts),
        jnp.stack([plan.stages[0]._dense(t)[0][:-1, :-1] for t in ts]),
    )
