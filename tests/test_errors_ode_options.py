"""The ODE options of `solve`, `moments` and `search_route` (`max_steps`, `dt0`, `dense`,
`throw`, `solver`, `stepsize_controller`, `adjoint`): bad ones refused naming the
argument, numpy integers and bools accepted, tolerances finer than the problem's dtype
resolves refused."""

import numpy as np
import pytest

import stochplan_jax as sp


# (not in the strict step: there its type checker refuses these kinds first)
@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(max_steps=-3), r"`max_steps` must be a positive integer or None; got -3 \(int\)"),
        (dict(max_steps=0), r"`max_steps` must be a positive integer or None; got 0"),
        (
            dict(max_steps=4096.0),
            r"`max_steps` must be a positive integer or None; got 4096.0 \(float\)",
        ),
        (dict(max_steps=True), r"`max_steps` must be a positive integer .*got True \(bool\)"),
        (dict(dt0="a"), r"`dt0` must be None or a nonzero finite real number .*got 'a' \(str\)"),
        (dict(dt0=0.0), r"`dt0` must be None or a nonzero finite real number"),
        (dict(dt0=np.nan), r"`dt0` must be .*got nan"),
        (dict(dt0=np.ones(2)), r"`dt0` must be .*\(ndarray\)"),
        (dict(dense="yes"), r"`dense` must be True or False; got 'yes' \(str\)"),
        (dict(throw=1), r"`throw` must be True or False; got 1 \(int\)"),
        (
            dict(solver="dopri8"),
            r"`solver` must be a diffrax Solver, e.g. `diffrax.Dopri8\(\)`; got 'dopri8'",
        ),
        (
            dict(stepsize_controller=1e-12),
            r"`stepsize_controller` must be a diffrax StepSizeController",
        ),
        (dict(adjoint=None), r"`adjoint` must be a diffrax Adjoint.*got None \(NoneType\)"),
    ],
)
def test_ode_arguments_of_solve_are_checked(robot, kw, match):
    # before these checks a bad `max_steps` failed deep inside JAX (a negative shape, or
    # a numpy integer traced as an array) and a bad `dt0` with a bare TypeError
    with pytest.raises(ValueError, match=match):
        sp.solve(robot, **kw)


def test_ode_arguments_are_checked_by_moments_and_route_search_and_under_jit(robot, robot_plan):
    import jax

    plan, _ = robot_plan
    with pytest.raises(ValueError, match=r"`max_steps` must be a positive integer .*got 0"):
        sp.moments(plan, max_steps=0)
    with pytest.raises(ValueError, match=r"`solver` must be a diffrax Solver.*got 3 \(int\)"):
        sp.moments(plan, solver=3)
    with pytest.raises(ValueError, match=r"`max_steps` must be a positive integer .*got -1"):
        jax.jit(lambda p: sp.solve(p, max_steps=-1).value)(robot)
    route = sp.examples.robot_route()
    with pytest.raises(ValueError, match=r"`max_steps` must be a positive integer .*got 2.5"):
        sp.search_route(route, max_steps=2.5)


def test_numpy_integers_and_bools_are_accepted_as_ode_arguments(robot):
    # a static numpy integer used to reach diffrax as a traced array and fail there
    plan = sp.solve(robot, max_steps=np.int64(4096), dense=np.bool_(False), throw=np.bool_(True))
    assert plan.stages[0].riccati is None
    np.testing.assert_allclose(float(plan.value), 27.7512873123695, rtol=1e-12)


def test_float32_with_float64_tolerances_is_a_clear_error(robot):
    import jax

    problem32 = jax.tree_util.tree_map(lambda a: a.astype(np.float32), robot)
    with pytest.raises(
        ValueError,
        match=r"`stepsize_controller` asks for rtol = 1e-12, below what float32 resolves",
    ):
        sp.solve(problem32)
