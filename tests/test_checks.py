"""The checks that have one home: condition (2.3) along a stage, the route's side of the
problem's keywords and files."""

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax._routes._files import load_route, read_route_file, route_from_dict

ROUTE_FILE = Path(__file__).parent.parent / "examples" / "robot_route.json"


def _one_control(**kw):
    """A one-state, one-control problem on [0, 1] (tiny: compiled in a second)."""
    stage = sp.Stage(1.0, [[0.0]], [[1.0]], **kw)
    return sp.Problem([1.0], 0.0, (stage,))


def test_a_time_varying_R_is_checked_inside_the_stage():
    """R(t) = t - 0.5 is positive at t1 = 1 (where the constructor checks it) but not
    before t = 0.5: the sweep reports it, and raises it eagerly as a SolveError."""
    problem = _one_control(R=lambda t: jnp.reshape(t - 0.5, (1, 1)))
    plan = sp.solve(problem, throw=False, dense=False)
    assert plan.result == sp.RESULTS.cost_not_convex
    assert plan.stages[0].result == sp.RESULTS.cost_not_convex
    with pytest.raises(sp.SolveError, match=r"stages\[0\]: the running cost breaks condition"):
        sp.solve(problem, dense=False)


def test_the_control_weight_is_checked_at_the_stage_times():
    """The event that checks M(P) = R + Lambda(P) > 0 reads the stage's own times: with
    H(t) = 3 (t + 0.2) and R = -0.01, M is positive on [0, 1] (it would not be at
    t = -0.2, outside the stage)."""
    H = lambda t: jnp.reshape(3.0 * (t + 0.2), (1, 1, 1))  # noqa: E731
    penalty = sp.Penalty(1.0, [[1.0]], [0.0])
    problem = _one_control(H=H, R=[[-0.01]], Q=[[1.0]], penalty=penalty)
    plan = sp.solve(problem, throw=False, dense=False)
    assert plan.result == sp.RESULTS.successful
    assert np.isfinite(float(plan.value))


def test_route_stage_passes_the_stage_keywords_on():
    kw = dict(C=[[1.0, 0.0]], candidates=[[0.0]])
    A, B = np.zeros((2, 2)), [[0.0], [1.0]]
    route_stage = sp.RouteStage(1.0, A, B, R=[[2.0]], rho=0.5, **kw)
    assert float(route_stage.template.R[0, 0]) == 2.0
    assert float(route_stage.template.rho) == 0.5
    with pytest.raises(ValueError, match=r"`Rho` is not an argument of RouteStage.*`rho`"):
        sp.RouteStage(1.0, A, B, Rho=0.5, **kw)


def test_load_route_parallels_load_problem():
    """`load_route` returns the route alone (as `load_problem` the problem); a route
    file's labels are checked as a problem file's."""
    route = load_route(ROUTE_FILE)
    assert isinstance(route, sp.RouteProblem)
    assert route.sizes == read_route_file(ROUTE_FILE)[1].sizes
    data = json.loads(ROUTE_FILE.read_text())
    data["state_names"] = ["x"]
    with pytest.raises(ValueError, match=r"`state_names` must be a list of 4 strings"):
        route_from_dict(data)
