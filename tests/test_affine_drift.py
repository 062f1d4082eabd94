"""The affine drift `c`: dX = (A X + B u + c) dt + ..., against the same problem with an
extra state held at 1 (whose column of A is c), which shares no code path with `c`."""

import json
from pathlib import Path

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax._custom_types import COEFFICIENTS

ROOT = Path(__file__).resolve().parents[1]
DRIFT = np.array([0.3, -0.2, 0.1, 0.4])
# tight tolerances: the two problems take different steps, so they agree to the
# integration's error, not to rounding
TIGHT = dict(stepsize_controller=dfx.PIDController(rtol=1e-12, atol=1e-12))


def _rebuilt(stage, **changes):
    """`stage` built again with some of its keywords changed."""
    kwargs = {k: getattr(stage, k) for k in COEFFICIENTS if k not in ("A", "B")}
    kwargs |= dict(constraint=stage.constraint, penalty=stage.penalty) | changes
    return sp.Stage(stage.t1, stage.A, stage.B, **kwargs)


def with_drift(problem, c):
    return sp.Problem(problem.x0, problem.t0, [_rebuilt(s, c=c) for s in problem.stages])


def with_constant_state(problem, c):
    """The same problem in (x, 1): the drift's column in A, every other term padded."""
    n = problem.n
    pad = lambda a, rows=1, cols=1: np.pad(np.asarray(a), ((0, rows), (0, cols)))  # noqa: E731
    stages = []
    for s in problem.stages:
        A = pad(s.A)
        A[:n, n] = c
        G = np.zeros((n + 1, n + 1, s.G.shape[-1]))
        G[:n, :n] = np.asarray(s.G)
        con = None
        if s.constraint is not None:
            con = sp.Constraint(pad(s.constraint.C, 0, 1), s.constraint.alpha)
        pen = s.penalty
        if pen is not None and not pen.follows_constraint:
            pen = sp.Penalty(pen.weight, C=pad(pen.C, 0, 1), beta=pen.beta)
        stages.append(
            sp.Stage(
                s.t1, A, pad(s.B, 1, 0), G=G, Q=pad(s.Q), S=pad(s.S, 1, 0), R=s.R,
                q=np.append(s.q, 0.0), r=s.r, rho=s.rho, constraint=con, penalty=pen,
            )
        )
    return sp.Problem(np.append(problem.x0, 1.0), problem.t0, stages)


def test_an_affine_drift_is_an_extra_constant_state(robot):
    """Value and moments equal those of the problem with a constant state."""
    drifted, extended = with_drift(robot, DRIFT), with_constant_state(robot, DRIFT)
    plan, ext = sp.solve(drifted, **TIGHT), sp.solve(extended, **TIGHT)
    base = sp.solve(robot, **TIGHT)
    assert abs(float(plan.value) / float(base.value) - 1) > 1e-3  # the drift matters
    assert float(plan.value) == pytest.approx(float(ext.value), rel=1e-12)
    m, me = sp.moments(plan, **TIGHT), sp.moments(ext, **TIGHT)
    np.testing.assert_allclose(m.mean, me.mean[:, :4], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(m.cov, me.cov[:, :4, :4], rtol=1e-9, atol=1e-10)
    assert float(m.expected_cost) == pytest.approx(float(plan.value), rel=1e-9)


@pytest.mark.extended
def test_the_gradient_with_respect_to_the_drift_is_that_of_the_constant_state_column(robot):
    drifted, extended = with_drift(robot, DRIFT), with_constant_state(robot, DRIFT)

    def value(c, problem, pick):
        return sp.solve(eqx.tree_at(pick, problem, c), dense=False, **TIGHT).value

    drift_of = lambda q: [s.c for s in q.stages]  # noqa: E731
    g = jax.grad(lambda c: value([c, c], drifted, drift_of))(jnp.asarray(DRIFT))
    column_of = lambda q: [s.A for s in q.stages]  # noqa: E731
    As = [s.A for s in extended.stages]
    ge = jax.grad(lambda c: value([A.at[:4, 4].set(c) for A in As], extended, column_of))(
        jnp.asarray(DRIFT)
    )
    assert np.max(np.abs(np.asarray(g))) > 1e-2  # the drift moves the value
    np.testing.assert_allclose(g, ge, rtol=1e-8)


def test_a_problem_file_takes_the_drift(tmp_path, robot):
    data = json.loads((ROOT / "examples" / "robot.json").read_text())
    data["dynamics"]["c"] = DRIFT.tolist()
    path = tmp_path / "drift.json"
    path.write_text(json.dumps(data))
    loaded = sp.load_problem(path)
    assert all(np.array_equal(s.c, DRIFT) for s in loaded.stages)
    assert float(sp.solve(loaded).value) == pytest.approx(float(sp.solve(with_drift(robot, DRIFT)).value), rel=1e-13)
    data["dynamics"]["c"] = [1.0, 2.0]
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"dynamics.c.*\(4,\)"):
        sp.load_problem(path)


@pytest.mark.extended
@pytest.mark.parametrize("engine", [sp.EulerMaruyama(), sp.DiffraxEngine()], ids=["euler", "diffrax"])
def test_both_engines_simulate_the_drift(robot, engine):
    """Same key, same noise dimension: the two problems' paths are the same paths."""
    plan, ext = sp.solve(with_drift(robot, DRIFT)), sp.solve(with_constant_state(robot, DRIFT))
    kw = dict(n_paths=256, dt=0.01, engine=engine)
    mc, mce = sp.monte_carlo(plan, jax.random.key(4), **kw), sp.monte_carlo(ext, jax.random.key(4), **kw)
    np.testing.assert_allclose(mc.mean, mce.mean[:, :4], rtol=1e-6, atol=1e-6)
    assert float(mc.cost_mean) == pytest.approx(float(mce.cost_mean), rel=1e-6)
    exact = sp.moments(plan)
    z = (np.asarray(mc.mean) - np.asarray(exact.mean)) / np.where(np.asarray(mc.mean_stderr) > 0, mc.mean_stderr, 1)
    assert np.max(np.abs(z)) < 4.5


@pytest.mark.extended
def test_a_route_stage_takes_the_drift():
    route = sp.examples.robot_route()
    def drifted_stage(s):
        t = s.template
        weight = None if t.penalty is None else t.penalty.weight
        keys = {k: getattr(t, k) for k in COEFFICIENTS if k not in ("A", "B", "c")}
        return sp.RouteStage(
            t.t1, t.A, t.B, C=s.C, candidates=s.candidates, successors=s.successors,
            weight=weight, c=DRIFT, **keys,
        )

    drifted = sp.RouteProblem(route.x0, route.t0, [drifted_stage(s) for s in route.stages])
    result = sp.search_route(drifted)
    plan = sp.solve(sp.sequence_problem(drifted, result.route))
    assert float(plan.value) == pytest.approx(float(result.value), rel=1e-9)
    assert float(result.value) != pytest.approx(float(sp.search_route(route).value), rel=1e-3)
