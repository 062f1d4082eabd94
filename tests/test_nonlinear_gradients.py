"""Gradients of a nonlinear problem's converged value (notes §10): implicit
differentiation of the iteration's fixed point against central differences of values
re-solved at theta +- h, with noise (where the envelope shortcut is not exact) and
without."""

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
import pytest
from helpers import cubic_problem

import stochplan_jax as sp

jax.config.update("jax_enable_x64", True)


# each leaf differentiated: where it sits in the problem
LEAVES = {
    "args a": lambda p: p.args["a"],
    "args q": lambda p: p.args["q"],
    "target": lambda p: p.stages[0].constraint.alpha,
    "weight": lambda p: p.stages[0].penalty.weight,
    "x0": lambda p: p.x0,
    "t1": lambda p: p.stages[0].t1,
}


def _resolved(problem, plan, where, h):
    """The converged value with one leaf moved by h (warm-started, tight tolerance)."""
    moved = eqx.tree_at(where, problem, where(problem) + h)
    again = sp.solve_nonlinear(moved, knots_per_stage=9, nominal=plan.nominal, tolerance=1e-10, max_iterations=200)
    return float(again.value)


# with noise (the case the envelope shortcut gets wrong) in CI's extended step; without
# it, with the slow studies
@pytest.mark.parametrize(
    "sigma", [pytest.param(0.0, marks=pytest.mark.slow), pytest.param(0.3, marks=pytest.mark.extended)]
)
def test_the_gradient_of_the_converged_value_is_that_of_re_solved_values(sigma):
    problem = cubic_problem(sigma)
    plan = sp.solve_nonlinear(problem, knots_per_stage=9, tolerance=1e-10, max_iterations=200)
    # the same sweep as the iteration's last, compiled in another program: to rounding
    assert float(sp.converged_value(problem, plan)) == pytest.approx(float(plan.value), rel=1e-13)
    grad = jax.grad(sp.converged_value)(problem, plan)
    for name, where in LEAVES.items():
        h = 1e-4
        fd = (_resolved(problem, plan, where, h) - _resolved(problem, plan, where, -h)) / (2 * h)
        ours = float(jnp.sum(where(grad)))
        # measured: within 1e-7 relative of the differences (sigma = 0.3)
        assert ours == pytest.approx(fd, rel=1e-5, abs=1e-9), name


def test_converged_value_refuses_a_plan_that_is_not_a_fixed_point():
    problem = cubic_problem(0.0)
    with pytest.raises(ValueError, match=r"`plan` must be a stochplan_jax.NonlinearPlan"):
        sp.converged_value(problem, "a plan")


@pytest.mark.slow  # sixty solves and gradients: about 2 minutes on 2 cores
def test_tune_finds_the_best_target_of_a_nonlinear_problem():
    # the value as a function of the waypoint's target: tune (descent on the implicit
    # gradient, each step re-solved) against the values re-solved beside its optimum
    problem = cubic_problem(0.3)
    tuned = sp.tune(
        problem,
        lambda p, plan: sp.converged_value(p, plan),
        where=lambda p: p.stages[0].constraint.alpha,
        optimizer=optax.sgd(0.2),  # a smooth scalar: gradient descent converges linearly
        steps=60,
        gtol=1e-7,
        solve_options=dict(knots_per_stage=9, tolerance=1e-10, max_iterations=200),
    )
    assert tuned.status == "converged", (tuned.status, tuned.grad_norm[-1])
    assert float(tuned.value) < float(tuned.objective[0])
    best = float(tuned.params[0])
    where = LEAVES["target"]
    plan = sp.solve_nonlinear(tuned.problem, knots_per_stage=9, tolerance=1e-10, max_iterations=200)
    for h in (-1e-2, 1e-2):
        assert _resolved(tuned.problem, plan, where, h) > float(plan.value), (best, h)
    with pytest.raises(ValueError, match=r"`solve_options` go with a NonlinearProblem"):
        sp.tune(sp.examples.robot(), lambda p: 0.0, where=lambda p: p.x0, solve_options={})


@pytest.mark.extended
def test_study_runs_the_variants_of_a_nonlinear_problem():
    problem = cubic_problem(0.3)
    targets = jnp.array([[0.4], [0.6]])

    def value(p):
        return sp.solve_nonlinear(p, knots_per_stage=9, tolerance=1e-10, max_iterations=200).value

    values = sp.study(value, problem, where=LEAVES["target"], values=targets)
    assert values.shape == (2,)
    for v, alpha in zip(values, targets, strict=True):
        alone = value(eqx.tree_at(LEAVES["target"], problem, alpha))
        assert float(v) == pytest.approx(float(alone), rel=1e-12)
    assert float(values[0]) != pytest.approx(float(values[1]), rel=1e-3)


@pytest.mark.slow  # four converged solves to 1e-10
def test_the_value_tends_to_the_deterministic_optimum_as_the_noise_vanishes():
    # V(sigma) - V(0) = a sigma^2 + O(sigma^4): halving the noise quarters the gap
    def value(sigma):
        plan = sp.solve_nonlinear(
            cubic_problem(sigma), knots_per_stage=9, tolerance=1e-10, max_iterations=200
        )
        return float(plan.value)

    v0 = value(0.0)
    gaps = [value(s) - v0 for s in (0.2, 0.1, 0.05)]
    assert all(g > 0 for g in gaps)
    ratios = [gaps[0] / gaps[1], gaps[1] / gaps[2]]
    assert abs(ratios[1] - 4) < abs(ratios[0] - 4) + 1e-9
    assert ratios[1] == pytest.approx(4.0, rel=0.02), ratios
