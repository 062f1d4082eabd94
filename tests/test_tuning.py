"""`tune`, the parametrisations and `study`: the worked examples against brute force."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import stochplan_jax as sp
from stochplan_jax import _tuning

POSITION = jnp.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
ON_LINE = jnp.array([1.0, -1.0])  # the switching line x + y = 0


def _value(problem):
    return sp.solve(problem, dense=False).value


def test_waypoint_on_the_switching_line_matches_a_grid_search(robot):
    """(i) Move the stage-1 waypoint beta = a (1, -1) along x + y = 0 to minimise J_0."""
    where = lambda p: p.stages[0].penalty.beta  # noqa: E731
    grid = jnp.linspace(-4.0, 2.0, 601)
    values = sp.study(_value, robot, where=where, values=grid[:, None] * ON_LINE)
    best = int(jnp.argmin(values))
    on_line = sp.Map(lambda a: a * ON_LINE, lambda beta: beta[0])
    tuned = sp.tune(
        robot,
        _value,
        where=where,
        parametrisation=on_line,
        optimizer=optax.sgd(0.1),
        steps=60,
        gtol=1e-9,
    )
    assert tuned.status == "converged"
    a = float(tuned.params[0])
    assert abs(a - float(grid[best])) <= float(grid[1] - grid[0])
    assert float(tuned.value) <= float(values[best]) + 1e-12
    np.testing.assert_allclose(tuned.params, a * ON_LINE, rtol=1e-15)
    assert tuned.objective[0] == pytest.approx(float(_value(robot)), rel=1e-12)
    assert np.all(np.diff(np.asarray(tuned.objective)) <= 1e-12)  # a convex quadratic


def _spread(problem):
    return sp.position_spread(sp.moments(sp.solve(problem, max_steps=256)), 2, POSITION)


@pytest.mark.slow
def test_final_spread_meets_a_target_like_bisection(robot):
    """(ii) Tune w_2 until the final position's RMS spread equals a target.

    The weight is tuned in log space, u = log w_2; the first recorded gradient norm is
    also checked against central differences of the objective in u (the gradient chain
    through `moments`).
    """
    target = 0.5
    where = lambda p: p.stages[1].penalty.weight  # noqa: E731
    spread_of = jax.jit(lambda w: _spread(eqx.tree_at(where, robot, w)))
    lo, hi = 1.0, 100.0  # the spread decreases in w_2: bisection in log w
    assert float(spread_of(lo)) > target > float(spread_of(hi))
    for _ in range(45):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if float(spread_of(mid)) > target else (lo, mid)
    log_space = sp.Map(jnp.exp, jnp.log)
    tuned = sp.tune(
        robot,
        lambda p: jnp.log(_spread(p) / target) ** 2,
        where=where,
        parametrisation=log_space,
        optimizer=optax.sgd(1.5),
        steps=60,
        gtol=1e-10,
    )
    assert tuned.status == "converged"
    assert float(tuned.params) == pytest.approx(np.sqrt(lo * hi), rel=1e-6)
    assert float(_spread(tuned.problem)) == pytest.approx(target, rel=1e-9)
    objective = lambda u: np.log(float(spread_of(jnp.exp(u))) / target) ** 2  # noqa: E731
    u0, h = np.log(float(where(robot))), 1e-5
    fd = (objective(u0 + h) - objective(u0 - h)) / (2 * h)
    assert float(tuned.grad_norm[0]) == pytest.approx(abs(fd), rel=1e-6)


@pytest.mark.strict
@pytest.mark.extended
def test_waypoint_time_matches_a_grid_search(robot):
    """(iii) Tune the intermediate waypoint time t_1 in (0.5, 5.5) to minimise J_0."""
    where = lambda p: p.stages[0].t1  # noqa: E731
    grid = jnp.linspace(2.5, 4.5, 401)
    values = sp.study(_value, robot, where=where, values=grid, batch_size=134)
    best = int(jnp.argmin(values))
    assert 0 < best < grid.size - 1  # an interior optimum
    tuned = sp.tune(
        robot,
        _value,
        where=where,
        parametrisation=sp.Interval(0.5, 5.5),
        optimizer=optax.sgd(0.05),
        steps=100,
        gtol=1e-8,
    )
    assert abs(float(tuned.params) - float(grid[best])) <= float(grid[1] - grid[0])
    assert float(tuned.value) <= float(values[best]) + 1e-9
    assert 0.5 < float(tuned.problem.stages[0].t1) < 5.5


def test_step_is_traced_once_and_constraints_hold(robot):
    """Joint tuning of w >= 0 (softplus) and R > 0 (factor): one trace for all steps."""
    traces = []

    def objective(p):
        traces.append(1)  # runs at trace time only
        return _value(p) + 10.0 * jnp.sum(p.stages[0].R ** 2)

    where = lambda p: (p.stages[0].penalty.weight, p.stages[0].R)  # noqa: E731
    tuned = sp.tune(
        robot,
        objective,
        where=where,
        parametrisation=(sp.Positive(), sp.PositiveDefinite()),
        optimizer=optax.adam(0.05),
        steps=6,
        progress=True,
    )
    assert len(traces) == 1
    assert tuned.steps == 6 and tuned.objective.shape == (7,) and tuned.status == "max_steps"
    assert float(tuned.objective[-1]) < float(tuned.objective[0])
    w, R = tuned.params
    assert float(w) > 0 and np.all(np.linalg.eigvalsh(np.asarray(R)) > 0)
    np.testing.assert_allclose(R, R.T, rtol=0, atol=1e-15)
    assert tuned.trajectory[0].shape == (7,) and tuned.trajectory[1].shape == (7, 2, 2)
    assert tuned.problem.stages[0].penalty.weight == tuned.params[0]


def test_interrupted_and_non_finite_runs_keep_their_work(robot, monkeypatch):
    where = lambda p: p.stages[0].penalty.weight  # noqa: E731
    calls = []
    real = _tuning._step

    def interrupting(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(_tuning, "_step", interrupting)
    tuned = sp.tune(robot, _value, where=where, optimizer=optax.sgd(0.01), steps=10)
    assert tuned.status == "interrupted" and tuned.objective.shape == (2,)
    monkeypatch.undo()

    blow_up = lambda p: _value(p) + jnp.where(where(p) > 7.02, jnp.nan, 0.0)  # noqa: E731
    tuned = sp.tune(robot, blow_up, where=where, optimizer=optax.sgd(-0.01), steps=10)
    assert tuned.status == "non_finite" and np.all(np.isfinite(tuned.objective))
    assert 7.0 < float(tuned.params) <= 7.02
    with pytest.raises(ValueError, match="not finite at the starting point"):
        sp.tune(robot, lambda p: jnp.nan * _value(p), where=where, steps=2)


def test_parametrisations_round_trip_and_refuse_boundaries():
    u = jnp.array([-3.0, 0.0, 2.5, 8.0])
    for par in (sp.Unconstrained(), sp.Positive(), sp.Positive(0.5), sp.Interval(-1.0, 2.0)):
        np.testing.assert_allclose(par.inverse(par.forward(u)), u, rtol=1e-9, atol=1e-12)
    assert np.all(sp.Positive(0.5).forward(u) > 0.5)
    L = jnp.array([[1.5, 0.0], [-0.4, 0.7]])
    pd = sp.PositiveDefinite(1e-6)
    np.testing.assert_allclose(pd.inverse(pd.forward(L)), L, rtol=1e-12)
    with pytest.raises(ValueError, match=r"`Positive` needs a starting value > 0"):
        sp.Positive().inverse(jnp.array(0.0))
    with pytest.raises(ValueError, match=r"`Interval` needs a starting value in \(0.0, 1.0\)"):
        sp.Interval(0.0, 1.0).inverse(jnp.array(1.0))
    with pytest.raises(ValueError, match="`Interval` needs lower < upper"):
        sp.Interval(1.0, 1.0)
    with pytest.raises(ValueError, match="eigenvalues above"):
        pd.inverse(jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="needs two callables"):
        sp.Map(jnp.exp, None)


def test_tune_refuses_bad_arguments(robot):
    where = lambda p: (p.stages[0].penalty.weight, p.stages[1].penalty.weight)  # noqa: E731
    with pytest.raises(ValueError, match=r"one per tuned leaf \(2 leaves\); got 3"):
        sp.tune(robot, _value, where=where, parametrisation=(sp.Positive(),) * 3)
    with pytest.raises(ValueError, match="`steps` must be an integer >= 0"):
        sp.tune(robot, _value, where=where, steps=-1)
    with pytest.raises(ValueError, match="`optimizer` must be an optax GradientTransformation"):
        sp.tune(robot, _value, where=where, optimizer="adam")
    with pytest.raises(ValueError, match="`where` must be a function"):
        sp.tune(robot, _value, where=[1.0])


@pytest.mark.strict
def test_study_equals_a_loop_and_refuses_bad_values(robot):
    where = lambda p: (p.stages[0].penalty.weight, p.stages[0].constraint.alpha)  # noqa: E731
    ws = jnp.array([0.0, 2.0, 7.0, 50.0])
    alphas = jnp.array([[0.0], [0.5], [-1.0], [2.0]])
    batched = sp.study(_value, robot, where=where, values=(ws, alphas))
    chunked = sp.study(_value, robot, where=where, values=(ws, alphas), batch_size=3)
    looped = [
        float(_value(eqx.tree_at(where, robot, (w, a)))) for w, a in zip(ws, alphas, strict=True)
    ]
    np.testing.assert_allclose(batched, looped, rtol=1e-12)
    np.testing.assert_allclose(chunked, batched, rtol=1e-13)
    with pytest.raises(
        ValueError, match=r"= \(B, \*\(1,\)\) for the leaf it replaces; got \(4,\)"
    ):
        sp.study(_value, robot, where=where, values=(ws, ws))
    with pytest.raises(ValueError, match="must match the structure"):
        sp.study(_value, robot, where=where, values=ws)
    with pytest.raises(ValueError, match="one batch length"):
        sp.study(_value, robot, where=where, values=(ws, alphas[:3]))


def test_tuning_and_study_arguments_are_checked(robot):
    where = lambda q: q.stages[0].penalty.weight  # noqa: E731
    value = lambda q: sp.solve(q, dense=False).value  # noqa: E731
    for call, match in [
        (lambda: sp.tune(robot, value, where=where, steps=True), r"`steps` must be an integer >= 0; got True"),
        # a NaN or negative gtol never stopped, an array one failed inside numpy
        (lambda: sp.tune(robot, value, where=where, gtol=np.nan), r"`gtol` must be None or a finite number >= 0; got nan"),
        (lambda: sp.tune(robot, value, where=where, gtol="abc"), r"`gtol` must be None or a finite number"),
        # a negative floor let the map leave the positive definite matrices
        (lambda: sp.PositiveDefinite(-1.0), r"`PositiveDefinite\(eps=...\)` must be > 0; got -1.0"),
        (lambda: sp.Positive(np.nan), r"`floor` must be finite; got nan"),
        (lambda: sp.Interval(0.0, np.inf), r"`upper` must be finite; got inf"),
        (lambda: sp.study(value, robot, where=where, values=np.array(["a", "b"])), r"`values` must be an array of real numbers"),
        (lambda: sp.study(value, robot, where=where, values=np.ones(2) + 1j), r"`values` must be real"),
        (lambda: sp.study(value, robot, where=where, values=np.zeros(0)), r"`values` must hold at least one variant"),
        (lambda: sp.study(value, robot, where="x0", values=np.ones(2)), r"`where` must be a function"),
        (lambda: sp.study("solve", robot, where=where, values=np.ones(2)), r"`fn` must be a function"),
        (lambda: sp.study(value, robot, where=where, values=np.ones(2), batch_size=True), r"`batch_size` must be a positive integer"),
    ]:
        with pytest.raises(ValueError, match=match):
            call()
