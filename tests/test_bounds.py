"""Second-moment bounds and chance constraints: KKT, the envelope theorem, Monte Carlo,
bad input, matrix penalty weights, and (extended) an independent convex transcription.

The default run solves one bounded structure, the robot with a Markov ball at t_1 and a
Cantelli tail at t_2 (both active), precommitted and stagewise; each further check
reuses its compiled programs (values changed, shapes kept).
"""

import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_problem
from scipy.special import ndtri

import stochplan_jax as sp
from stochplan_jax._value_checks import violations

PRE = "precommitted"
POSITION = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])


def _bounded(robot, radius1=1.0, p1=0.8, radius2=0.5, p2=0.9):
    """The robot with P(|(x, y)(3) - (-1, 1)| < radius1) >= p1 (Markov) and
    P(x(6) <= -1 - radius2) <= 1 - p2 (Cantelli; the constraint fixes E x(6) = -1)."""
    ball = sp.ChanceConstraint(POSITION, [-1.0, 1.0], radius1, p1)
    tail = sp.ChanceConstraint([[1.0, 0, 0, 0]], [-1.0], radius2, p2, bound="cantelli")
    stages = (
        eqx.tree_at(lambda s: s.bounds, robot.stages[0], (ball,)),
        eqx.tree_at(lambda s: s.bounds, robot.stages[1], (tail,)),
    )
    return sp.Problem(robot.x0, robot.t0, stages)


def _promised(radius, probability, method):
    """The second-moment bound of a chance constraint, from the inequalities."""
    if method == "markov":  # P(|Y - beta| >= r) <= E|Y - beta|^2 / r^2
        return (1 - probability) * radius**2
    if method == "cantelli":  # P(Y - mu <= -r) <= var / (var + r^2)
        return (1 - probability) * radius**2 / probability
    return (radius / ndtri((1 + probability) / 2)) ** 2


def _second_moments(problem, mom):
    """E|C X(t_k) - beta|^2 of every bound, from the exact moments."""
    out = []
    for k, stage in enumerate(problem.stages):
        for bound in stage.bounds:
            C, beta = np.asarray(bound.C), np.asarray(bound.beta)
            mean, cov = np.asarray(mom.mean[k + 1]), np.asarray(mom.cov[k + 1])
            out.append(np.trace(C @ cov @ C.T) + np.sum((C @ mean - beta) ** 2))
    return np.array(out)


@pytest.fixture(scope="module")
def bounded(robot):
    problem = _bounded(robot)
    plan = sp.solve(problem, formulation=PRE)
    return problem, plan, sp.moments(plan)


def test_precommitted_plan_meets_the_kkt_conditions(bounded):
    """Both bounds active; complementary slackness, the moments' second moments equal the
    search's (Danskin), and the policy's expected cost is the dual value."""
    problem, plan, mom = bounded
    report = plan.bounds
    assert plan.result == sp.RESULTS.successful and report.result == sp.RESULTS.successful
    assert report.labels == ("stages[0].bounds[0]", "stages[1].bounds[0]")
    assert report.methods == ("markov", "cantelli")
    assert int(report.iterations) <= 8
    b = np.array([_promised(1.0, 0.8, "markov"), _promised(0.5, 0.9, "cantelli")])
    np.testing.assert_allclose(np.asarray(report.bounds, float), b, rtol=1e-14)
    w = np.array([float(x) for x in report.multipliers])
    assert np.all(w > 1.0) and all(bool(a) for a in report.active)
    exact = _second_moments(problem, mom)
    np.testing.assert_allclose(exact, b, rtol=1e-9)  # active: met with equality
    np.testing.assert_allclose(np.abs(w * (exact - b)), 0.0, atol=1e-8)  # slackness
    # what `moments` reports of each bound: its second moment and slack
    np.testing.assert_allclose(np.asarray(mom.bound_moments, float), exact, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(mom.bound_slacks, float), b - exact, atol=1e-12)
    # the search's second moments (derivatives of the value) are the moments'
    np.testing.assert_allclose(np.asarray(report.second_moments, float), exact, rtol=1e-9)
    assert abs(float(report.gap)) < 1e-8
    assert float(report.dual_value) == float(plan.value)
    # the exact-moment identity: the policy's expected cost is the value plus the gap
    assert float(mom.expected_cost) == pytest.approx(float(plan.value + report.gap), rel=1e-9)
    # more than the unbounded optimum: the bounds cost
    assert float(plan.value) > float(sp.solve(problem_without_bounds(problem), formulation=PRE).value)


def problem_without_bounds(problem):
    return sp.Problem(
        problem.x0, problem.t0, tuple(eqx.tree_at(lambda s: s.bounds, s, ()) for s in problem.stages)
    )


def test_value_gradient_in_each_bound_is_minus_its_multiplier(bounded):
    """The envelope theorem, by central differences of the whole bounded solve in each
    radius: d value / d r_k = -w_k db_k/dr_k."""
    problem, plan, _ = bounded
    h = 1e-4
    for k, (r, p, method) in enumerate([(1.0, 0.8, "markov"), (0.5, 0.9, "cantelli")]):
        def value(radius, k=k):
            # an array like the one it replaces (a weakly typed scalar): no new program
            moved = eqx.tree_at(lambda q: q.stages[k].bounds[0].radius, problem, jnp.asarray(radius))
            return float(sp.solve(moved, formulation=PRE).value)

        fd = (value(r + h) - value(r - h)) / (2 * h)
        db = (_promised(r + h, p, method) - _promised(r - h, p, method)) / (2 * h)
        w = float(plan.bounds.multipliers[k])
        assert fd == pytest.approx(-w * db, rel=1e-5), (k, fd, -w * db)


def test_inactive_bounds_leave_the_plan_alone(bounded, robot):
    """Bounds the unbounded optimum already meets: zero multipliers, today's value."""
    problem, _, _ = bounded
    wide = jnp.asarray(10.0)
    loose = eqx.tree_at(
        lambda q: (q.stages[0].bounds[0].radius, q.stages[1].bounds[0].radius), problem, (wide, wide)
    )
    plan = sp.solve(loose, formulation=PRE)
    assert [float(w) for w in plan.bounds.multipliers] == [0.0, 0.0]
    assert not any(bool(a) for a in plan.bounds.active)
    assert int(plan.bounds.iterations) <= 2  # the unbounded plan meets them
    today = sp.solve(robot, formulation=PRE)
    assert float(plan.value) == pytest.approx(float(today.value), rel=1e-12)


def test_the_search_ends_with_one_chord_step_at_the_solves_tolerances(bounded):
    """The bounded robot's multiplier search (the program `solve` ran): Newton steps at
    loosened tolerances, each sweep differentiated twice, then one step at the solve's
    own tolerances that takes the gradient alone (the last Hessian held), whose
    predicted last step meets both bounds to rounding and gives the plan's multipliers."""
    from stochplan_jax import _dual
    from stochplan_jax._ode_options import ODEOptions

    problem, plan, _ = bounded
    where = _dual.slots(problem)
    options = _dual.search_options(
        dict(
            solver=ODEOptions.solver,
            stepsize_controller=ODEOptions.stepsize_controller,
            dt0=ODEOptions.dt0,
            max_steps=ODEOptions.max_steps,
        )
    )
    checks = (False, _dual.failure_messages(problem, where))
    out = _dual.search(problem, options, PRE, where, checks, True)
    assert int(out.status) == 1
    newton, chord = int(out.newton), int(out.iterations) - int(out.newton)
    assert newton <= 4 and chord == 1, (newton, chord)
    np.testing.assert_allclose(np.asarray(out.second_moments), np.asarray(out.bounds), rtol=1e-12)
    assert [float(w) for w in out.weights] == [float(w) for w in plan.bounds.multipliers]


def test_far_newton_steps_run_at_looser_tolerances():
    """A Newton step from a point whose second moments are a factor e or more from their
    bounds sweeps at 1e-4; nearer (or at a NaN residual) at the loosened tolerances;
    never tighter than the solve's."""
    import diffrax as dfx

    from stochplan_jax import _dual

    loose, _ = _dual._loosened(dfx.PIDController(rtol=1e-12, atol=1e-12))
    for residual, tol in ((jnp.inf, 1e-4), (2.0, 1e-4), (1.0, 1e-4), (0.5, 1e-7), (jnp.nan, 1e-7)):
        controller, far = _dual._graded(loose, jnp.asarray(residual))
        assert float(controller.rtol) == float(controller.atol) == pytest.approx(tol), residual
        assert float(far) == (tol if tol > 1e-7 else 0.0)
    loose, _ = _dual._loosened(dfx.PIDController(rtol=1e-3, atol=1e-3))
    controller, far = _dual._graded(loose, jnp.asarray(5.0))
    assert (float(controller.rtol), float(far)) == (1e-3, 0.0)


@pytest.mark.extended
def test_stagewise_plan_meets_the_bounds(robot):
    problem = _bounded(robot)
    plan = sp.solve(problem)
    assert plan.formulation == "stagewise" and plan.result == sp.RESULTS.successful
    mom = sp.moments(plan)
    b = np.asarray(plan.bounds.bounds, float)
    exact = _second_moments(problem, mom)
    assert np.all(exact <= b * (1 + 1e-9))
    w = np.array([float(x) for x in plan.bounds.multipliers])
    np.testing.assert_allclose(np.abs(w * (exact - b)), 0.0, atol=1e-8)
    for k in range(len(problem.stages)):  # the constraints hold as before
        np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-8)
    assert float(mom.expected_cost) == pytest.approx(float(plan.value + plan.bounds.gap), rel=1e-9)


@pytest.mark.extended
def test_monte_carlo_meets_the_promised_probabilities(bounded):
    """The empirical probability of each chance constraint's event is at least the
    promised one (within its standard error), and the second moments at the waypoints
    match the exact ones within 4 standard errors."""
    problem, plan, mom = bounded
    dt = 1e-3

    def at_t1(f):  # the value at t_1 = 3 (the grid steps onto it)
        return sp.RunningMaximum(lambda t, x: jnp.where(jnp.abs(t - 3.0) < dt / 4, f(x), -1.0))

    centre1, centre2 = jnp.array([-1.0, 1.0]), -1.0
    fs = {
        "ball_exit": at_t1(lambda x: (jnp.sum((x[jnp.array([0, 2])] - centre1) ** 2) >= 1.0) * 1.0),
        "second_moment_1": at_t1(lambda x: jnp.sum((x[jnp.array([0, 2])] - centre1) ** 2)),
        "tail": sp.Terminal(lambda x: (x[0] <= centre2 - 0.5) * 1.0),
        "second_moment_2": sp.Terminal(lambda x: (x[0] - centre2) ** 2),
    }
    mc = sp.monte_carlo(plan, jax.random.key(7), n_paths=20_000, dt=dt, functionals=fs)
    exact = _second_moments(problem, mom)
    for name, promised in (("ball_exit", 1 - 0.8), ("tail", 1 - 0.9)):
        p, se = (float(v) for v in mc.functionals[name])
        assert p <= promised + se, (name, p, se)
    # the run's own estimates of the promised events, on the same paths: the complements
    for place, name in (("stages[0].bounds[0]", "ball_exit"), ("stages[1].bounds[0]", "tail")):
        good, bad = float(mc.functionals[place][0]), float(mc.functionals[name][0])
        assert good == pytest.approx(1 - bad, abs=1e-12), place
    for k, name in enumerate(("second_moment_1", "second_moment_2")):
        mean, se = (float(v) for v in mc.functionals[name])
        assert abs(mean - exact[k]) <= 4 * se, (name, mean, exact[k], se)


@pytest.mark.extended
def test_a_matrix_penalty_weight_is_the_quadratic_form(robot):
    """`Penalty(W, C, beta)` with W = L L^T is `Penalty(1, L^T C, L^T beta)`: the same
    value, and the moments' penalty cost is E (C X - beta)^T W (C X - beta)."""
    L = np.array([[2.0, 0.0], [0.5, 1.0]])
    W = L @ L.T
    beta = np.array([-1.0, 1.0])

    def with_penalty(penalty):
        return sp.Problem(robot.x0, robot.t0, (eqx.tree_at(lambda s: s.penalty, robot.stages[0], penalty), robot.stages[1]))

    matrix = sp.solve(with_penalty(sp.Penalty(W, POSITION, beta)))
    plain = sp.solve(with_penalty(sp.Penalty(1.0, L.T @ POSITION, L.T @ beta)))
    assert float(matrix.value) == pytest.approx(float(plain.value), rel=1e-12)
    mom = sp.moments(matrix)
    assert float(mom.expected_cost) == pytest.approx(float(matrix.value), rel=1e-9)
    mean, cov = np.asarray(mom.mean[1]), np.asarray(mom.cov[1])
    r = POSITION @ mean - beta
    form = np.trace(W @ POSITION @ cov @ POSITION.T) + r @ W @ r
    assert float(mom.penalty_cost[0]) == pytest.approx(form, rel=1e-10)


@pytest.mark.strict
def test_bad_bounds_are_refused_with_the_argument_named():
    C, beta = [[1.0, 0.0]], [0.0]
    with pytest.raises(ValueError, match=r"`bound` must be > 0 \(a second moment"):
        sp.SecondMomentBound(C, beta, -1.0)
    with pytest.raises(ValueError, match=r"`bound` must be finite; got nan"):
        sp.SecondMomentBound(C, beta, float("nan"))
    with pytest.raises(ValueError, match=r"`bound` must be a symmetric positive definite"):
        sp.SecondMomentBound(np.eye(2), [0.0, 0.0], [[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ValueError, match=r"`bound` must be a scalar .* or a \(p, p\) = \(1, 1\)"):
        sp.SecondMomentBound(C, beta, [1.0, 2.0])
    with pytest.raises(ValueError, match=r"`probability` must be in \(0, 1\); got 1.5"):
        sp.ChanceConstraint(C, beta, 1.0, 1.5)
    with pytest.raises(ValueError, match=r"`probability` must be in \(0, 1\); got 0.0"):
        sp.ChanceConstraint(C, beta, 1.0, 0.0)
    with pytest.raises(ValueError, match=r"`radius` must be > 0; got -1.0"):
        sp.ChanceConstraint(C, beta, -1.0, 0.5)
    with pytest.raises(ValueError, match=r"`bound` must be one of 'markov', 'cantelli', 'gaussian'"):
        sp.ChanceConstraint(C, beta, 1.0, 0.5, bound="chebyshev")
    with pytest.raises(ValueError, match=r"`bound='cantelli'` bounds one output"):
        sp.ChanceConstraint(np.eye(2), [0.0, 0.0], 1.0, 0.5, bound="cantelli")
    with pytest.raises(ValueError, match=r"`Penalty` |`weight` must be a symmetric positive semidefinite"):
        sp.Penalty([[1.0, 2.0], [2.0, 1.0]], np.eye(2))
    with pytest.raises(ValueError, match=r"`weight` must have shape \(2, 2\) to match `C`"):
        sp.Penalty(np.eye(3), np.eye(2))


@pytest.mark.strict
def test_a_cantelli_bound_needs_its_mean_fixed(robot):
    A, B, G = robot.stages[0].A, robot.stages[0].B, robot.stages[0].G
    tail = sp.ChanceConstraint([[1.0, 0, 0, 0]], [-1.0], 0.5, 0.9, bound="cantelli")
    with pytest.raises(ValueError, match=r"`bounds\[0\]` is a ChanceConstraint with bound='cantelli'.*has no constraint"):
        sp.Stage(3.0, A, B, G=G, bounds=tail)
    # the constraint fixes x + y, not x: the mean of x is free
    stage = sp.Stage(3.0, A, B, G=G, constraint=robot.stages[0].constraint, bounds=tail)
    with pytest.raises(ValueError, match=r"`stages\[0\].bounds\[0\]` is a ChanceConstraint .*constraint does not"):
        sp.Problem(robot.x0, 0.0, (stage,))
    # fixed at -1 by a constraint on x, but the bound's centre is elsewhere
    pinned = sp.Constraint([[1.0, 0, 0, 0]], [-1.0])
    off = sp.ChanceConstraint([[2.0, 0, 0, 0]], [-1.0], 0.5, 0.9, bound="cantelli")
    with pytest.raises(ValueError, match=r"`stages\[0\].bounds\[0\]`.*constraint does not"):
        sp.Problem(robot.x0, 0.0, (sp.Stage(3.0, A, B, G=G, constraint=pinned, bounds=off),))
    ok = sp.ChanceConstraint([[2.0, 0, 0, 0]], [-2.0], 0.5, 0.9, bound="cantelli")
    sp.Problem(robot.x0, 0.0, (sp.Stage(3.0, A, B, G=G, constraint=pinned, bounds=ok),))
    # the constraint removed after the stage was built: the guarantee would be lost
    unpinned = eqx.tree_at(
        lambda s: s.constraint,
        sp.Stage(3.0, A, B, G=G, constraint=pinned, bounds=ok),
        None,
        is_leaf=lambda x: x is None,
    )
    with pytest.raises(ValueError, match=r"`stages\[0\].bounds\[0\]` is a ChanceConstraint.*has no constraint"):
        sp.Problem(robot.x0, 0.0, (unpinned,))
    # float32: C equal to the constraint's row is pinned, whatever pinv's rounding
    f32 = lambda v: np.asarray(v, np.float32)  # noqa: E731
    row = [[1.0, 0.0, 1.0, 0.0]]
    stage32 = sp.Stage(
        3.0, f32(A), f32(B), G=f32(G), constraint=sp.Constraint(f32(row), f32([-1.0])),
        bounds=sp.ChanceConstraint(f32(row), f32([-1.0]), 0.5, 0.9, bound="cantelli"),
    )
    sp.Problem(f32(robot.x0), 0.0, (stage32,))


def test_a_waypoint_functional_reads_the_state_at_its_time_in_float32():
    """In float32 t0 + k h may land an ulp short of the stage's end: the functional
    still reads the state there (within half a step), once."""
    f = sp.AtTime(lambda x: x[0], 0.3)
    h = np.float32(0.3) / np.float32(24)
    t_end = np.float32(23) * h + h  # 0.29999998 < 0.3
    assert t_end < np.float32(0.3)
    state = f.init(jnp.float32(0.0), jnp.zeros(1, jnp.float32))
    for t, x in ((t_end - h, 1.0), (t_end, 2.0), (t_end + h, 3.0)):
        state = f.step(jnp.float32(t), jnp.full(1, x, jnp.float32), None, jnp.float32(h), state)
    assert float(f.value(state)) == 2.0


def test_a_matrix_bound_is_violated_by_its_eigenvalues_not_its_entries():
    from stochplan_jax import _dual

    where = (_dual.Slot(0, 0, 2, True, 0, 3),)
    vec = lambda M: np.asarray(_dual.to_vector(jnp.asarray(M)))  # noqa: E731
    Sigma = [[1.0, 0.5], [0.5, 1.0]]
    below = [[0.5, 0.6], [0.6, 0.9]]  # Sigma - S = [[0.5, -0.1], [-0.1, 0.1]] is PSD
    above = [[0.9, 0.0], [0.0, 0.9]]  # every entry below Sigma's; Sigma - S indefinite
    assert not _dual.violated(vec(below), vec(Sigma), where)[0]
    assert _dual.violated(vec(above), vec(Sigma), where)[0]
    assert not bool(_dual.violated(jnp.asarray(vec(below)), jnp.asarray(vec(Sigma)), where, jnp)[0])


_LATER = {
    r"`stages\[1\].bounds\[0\].probability` must be in \(0, 1\)": (
        lambda q: q.stages[1].bounds[0].probability, 1.5
    ),
    r"`stages\[0\].bounds\[0\].radius` must be finite and > 0": (
        lambda q: q.stages[0].bounds[0].radius, -2.0
    ),
}


def test_values_set_later_are_checked_by_solve_naming_the_stage(bounded):
    """Values the constructors never saw (eqx.tree_at): `solve` names the stage and the
    bound, or reports them with throw=False."""
    problem, _, _ = bounded
    for message, (where, value) in _LATER.items():
        bad = eqx.tree_at(where, problem, jnp.asarray(value))
        with pytest.raises(ValueError, match=message):
            sp.solve(bad, formulation=PRE)


@pytest.mark.extended
def test_values_set_under_jit_are_checked_when_the_program_runs(bounded):
    problem, _, _ = bounded
    # compiled once: every bad variant has the same shapes
    checks = jax.jit(lambda q: violations(q, jnp)[0])
    solve = jax.jit(lambda q: sp.solve(q, formulation=PRE, dense=False).value)
    for message, (where, value) in _LATER.items():
        bad = eqx.tree_at(where, problem, jnp.asarray(value))
        failed = checks(bad)
        messages = violations(bad, np)[1]
        index = [i for i, m in enumerate(messages) if re.match(message, m)]
        assert index and bool(failed[index[0]]), message
        with pytest.raises(Exception, match=message):
            solve(bad)
        plan = sp.solve(bad, formulation=PRE, throw=False)
        assert plan.result == sp.RESULTS.invalid_problem


def _portfolio(bound, z=1.2):
    """The Zhou-Li market of math notes 9 with E x(2) = z and Var x(2) <= bound."""
    r, b = 0.03, np.array([0.08, 0.12])
    sigma = np.array([[0.2, 0.0], [0.1, 0.3]])
    stage = sp.Stage(
        2.0, [[r]], (b - r)[None, :], H=sigma.reshape(2, 1, 2), R=np.zeros((2, 2)),
        constraint=sp.Constraint([[1.0]], [z]), penalty=sp.Penalty(1.0),
        bounds=sp.SecondMomentBound([[1.0]], [z], bound),
    )
    return sp.Problem([1.0], 0.0, (stage,))


def test_an_infeasible_bound_names_the_stage_and_the_smallest_second_moment(bounded):
    """The ball's centre moved off the line x + y = 0, on which the constraint keeps the
    mean position at t_1: E|(x, y) - beta|^2 is at least the squared distance from beta to
    the line, 18 for beta = (3, 3), whatever the policy. A bound below it cannot be met,
    and the error names the stage and the bound and reports that number."""
    problem, _, _ = bounded
    moved = eqx.tree_at(
        lambda q: (q.stages[0].bounds[0].beta, q.stages[0].bounds[0].radius),
        problem,
        (jnp.array([3.0, 3.0]), jnp.asarray(7.0)),  # E|.|^2 <= 0.2 * 49 = 9.8
    )
    with pytest.raises(ValueError, match=r"A bound cannot be met: stages\[0\].bounds\[0\] \(P\(\|C X - beta\| < radius\) >= probability \(Markov\), i.e. E\|C X - beta\|\^2 <= 9.8\): the smallest E\|C X\(t\) - beta\|\^2 any policy reaches under the mean constraints is 18, above the bound 9.8") as info:
        sp.solve(moved, formulation=PRE)
    assert "stages[1]" not in str(info.value)  # the other bound is not the one at fault


@pytest.mark.extended
def test_an_infeasible_bound_on_the_portfolio_reports_zhou_and_lis_variance():
    """The least variance of the portfolio's wealth for E x(2) = 1.2 is Zhou and Li's
    0.0780126208255 (math notes 9): a bound below it cannot be met, and the error says
    so with that number; above it the bound is inactive."""
    least = 0.0780126208255
    plan = sp.solve(_portfolio(0.1), formulation=PRE, dense=False)
    assert float(plan.bounds.multipliers[0]) == 0.0
    assert float(plan.value) == pytest.approx(least, rel=1e-9)
    with pytest.raises(ValueError, match=r"stages\[0\].bounds\[0\] \(E\|C X - beta\|\^2 <= 0.05\): the smallest E\|C X\(t\) - beta\|\^2 any policy reaches under the mean constraints is 0.0780126, above the bound 0.05"):
        sp.solve(_portfolio(0.05), formulation=PRE, dense=False)
    plan = sp.solve(_portfolio(0.05), formulation=PRE, dense=False, throw=False)
    assert plan.result == sp.RESULTS.bounds_infeasible
    assert float(plan.bounds.second_moments[0]) == pytest.approx(least, rel=1e-8)
    # the plan of a failed search is the unbounded one
    assert float(plan.value) == pytest.approx(least, rel=1e-9)


@pytest.mark.extended
def test_a_bound_only_unbounded_gains_meet_is_not_called_infeasible():
    """dx = u dt + dW with E x(1) = 0: any variance above zero is reached with a large
    enough gain (the floor is 0, approached, never attained), so a bound of 1e-14 is not
    refused as infeasible; it is a search that could not meet it, with the numbers."""
    stage = sp.Stage(
        1.0, [[0.0]], [[1.0]], G0=[[1.0]], constraint=sp.Constraint([[1.0]], [0.0]),
        bounds=sp.SecondMomentBound([[1.0]], [0.0], 1e-14),
    )
    problem = sp.Problem([0.0], 0.0, (stage,))
    with pytest.raises(sp.SolveError, match=r"still falling: it may be met only with gains"):
        sp.solve(problem, formulation=PRE, dense=False)
    plan = sp.solve(problem, formulation=PRE, dense=False, throw=False)
    assert plan.result == sp.RESULTS.bounds_not_converged
    # a bound above what moderate gains reach is met
    easy = eqx.tree_at(lambda q: q.stages[0].bounds[0].bound, problem, jnp.asarray(0.05))
    plan = sp.solve(easy, formulation=PRE, dense=False)
    assert float(plan.bounds.second_moments[0]) == pytest.approx(0.05, rel=1e-8)


def test_problem_files_take_bounds_and_matrix_weights(tmp_path):
    import json

    data = {
        "x0": [0.0, 0.0],
        "dynamics": {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "G": [[[0.0], [0.0]], [[0.0], [0.1]]]},
        "stages": [
            {
                "t": 1.0,
                "constraint": {"C": [[1.0, 0.0]], "alpha": [1.0]},
                "penalty": {"weight": [[2.0]]},
                "bounds": [
                    {"C": [[1.0, 0.0]], "beta": [1.0], "bound": 0.01},
                    {"C": [[1.0, 0.0]], "beta": [1.0], "radius": 0.2, "probability": 0.9, "bound": "cantelli"},
                    {"C": [[1.0, 0.0], [0.0, 1.0]], "beta": [1.0, 0.0], "bound": [[0.1, 0.0], [0.0, 0.2]]},
                ],
            }
        ],
    }
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    stage = sp.load_problem(path).stages[0]
    assert stage.penalty.weight.shape == (1, 1)
    kinds = [type(b).__name__ for b in stage.bounds]
    assert kinds == ["SecondMomentBound", "ChanceConstraint", "SecondMomentBound"]
    assert stage.bounds[1].bound == "cantelli" and stage.bounds[2].bound.shape == (2, 2)
    # the same problem in TOML: the same bounds
    toml = tmp_path / "p.toml"
    toml.write_text(
        "x0 = [0.0, 0.0]\n"
        "[dynamics]\nA = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0], [1.0]]\n"
        "G = [[[0.0], [0.0]], [[0.0], [0.1]]]\n"
        "[[stages]]\nt = 1.0\n"
        "constraint = { C = [[1.0, 0.0]], alpha = [1.0] }\n"
        "penalty = { weight = [[2.0]] }\n"
        "[[stages.bounds]]\nC = [[1.0, 0.0]]\nbeta = [1.0]\nbound = 0.01\n"
        "[[stages.bounds]]\nC = [[1.0, 0.0]]\nbeta = [1.0]\nradius = 0.2\n"
        "probability = 0.9\nbound = \"cantelli\"\n"
        "[[stages.bounds]]\nC = [[1.0, 0.0], [0.0, 1.0]]\nbeta = [1.0, 0.0]\n"
        "bound = [[0.1, 0.0], [0.0, 0.2]]\n"
    )
    from_toml = sp.load_problem(toml).stages[0]
    for a, b in zip(from_toml.bounds, stage.bounds, strict=True):
        assert type(a) is type(b)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)
    data["stages"][0]["bounds"][1]["probability"] = 2.0
    data["stages"][0]["bounds"][0]["colour"] = 1
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"(?s)2 errors:.*Unknown key `stages\[0\].bounds\[0\].colour`.*stages\[0\].bounds\[1\]: `probability` must be in \(0, 1\); got 2.0"):
        sp.load_problem(path)


# ---------------------------------------------------------------------------------------
# extended: the independent convex transcription, transforms, a matrix bound


@pytest.mark.extended
def test_matches_the_convex_transcription_on_the_robot(bounded, robot):
    from sdp_reference import richardson

    problem, plan, _ = bounded
    unbounded = richardson(robot, 40)
    today = float(sp.solve(robot, formulation=PRE).value)
    assert unbounded["value"] == pytest.approx(today, rel=1e-6)  # today's precommitted value
    ref = richardson(problem, 40)
    assert float(plan.value) == pytest.approx(ref["value"], rel=1e-6)
    np.testing.assert_allclose(ref["second_moments"], plan.bounds.bounds, rtol=1e-5)


def _random_bounded(seed, tight, matrix=False):
    """A random 3-stage precommitted problem with G, H and G0, a bound on each of two
    stages: `tight` scales each bound's value against the unbounded second moment."""
    problem = random_problem(
        seed, 3, 2, 2, 3, constraint_ranks=[1, 0, 2], penalty_rows=[2, 1, 2],
        penalty_follows=[False, False, True], control_noise=True, additive_noise=True,
    )
    rng = np.random.default_rng(100 + seed)
    C0 = rng.standard_normal((2, 3))
    beta0 = rng.standard_normal(2)
    C2 = problem.stages[2].constraint.C[:1]
    beta2 = problem.stages[2].constraint.alpha[:1]
    mom = sp.moments(sp.solve(problem, formulation=PRE))

    def second(k, C, beta):
        mean, cov = np.asarray(mom.mean[k + 1]), np.asarray(mom.cov[k + 1])
        r = C @ mean - beta
        return C @ cov @ C.T + np.outer(r, r)

    S0, S2 = second(0, C0, beta0), second(2, np.asarray(C2), np.asarray(beta2))
    first = sp.SecondMomentBound(C0, beta0, tight[0] * (S0 if matrix else np.trace(S0)))
    last = sp.SecondMomentBound(C2, beta2, tight[1] * float(np.trace(S2)))
    stages = list(problem.stages)
    stages[0] = eqx.tree_at(lambda s: s.bounds, stages[0], (first,))
    stages[2] = eqx.tree_at(lambda s: s.bounds, stages[2], (last,))
    return sp.Problem(problem.x0, problem.t0, tuple(stages))


@pytest.mark.parametrize(
    "seed, tight",
    [
        # the first compiles its transcription's largest programs (two active bounds):
        # slow, outside CI's time; the second (one active, one inactive) runs there
        pytest.param(0, (0.5, 0.7), marks=pytest.mark.slow),
        pytest.param(1, (2.0, 0.6), marks=pytest.mark.extended),
    ],
)
def test_matches_the_convex_transcription_on_random_problems(seed, tight):
    """Random problems with G, H and G0, active and inactive bounds on two of three
    stages: the library's value with the bounds is the optimum of the transcription."""
    from sdp_reference import richardson

    problem = _random_bounded(seed, tight)
    plan = sp.solve(problem, formulation=PRE)
    ref = richardson(problem, 40)
    assert float(plan.value) == pytest.approx(ref["value"], rel=1e-5), ref
    active = [t < 1 for t in tight]
    for a, w in zip(active, plan.bounds.multipliers, strict=True):
        assert (float(w) > 0) == a
    without = richardson(problem_without_bounds(problem), 40)
    assert float(sp.solve(problem_without_bounds(problem), formulation=PRE).value) == pytest.approx(without["value"], rel=1e-5)


@pytest.mark.extended
def test_a_matrix_bound_meets_its_kkt_conditions_and_the_transcription():
    from sdp_reference import richardson

    problem = _random_bounded(3, (0.7, 2.0), matrix=True)
    plan = sp.solve(problem, formulation=PRE)
    report = plan.bounds
    W, S = np.asarray(report.multipliers[0]), np.asarray(report.second_moments[0])
    Sigma = np.asarray(report.bounds[0])
    assert np.linalg.eigvalsh(W)[0] >= -1e-12 and np.linalg.eigvalsh(Sigma - S)[0] >= -1e-9
    assert abs(np.trace(W @ (S - Sigma))) < 1e-8
    mom = sp.moments(plan)
    bound = problem.stages[0].bounds[0]
    C, beta = np.asarray(bound.C), np.asarray(bound.beta)
    r = C @ np.asarray(mom.mean[1]) - beta
    np.testing.assert_allclose(C @ np.asarray(mom.cov[1]) @ C.T + np.outer(r, r), S, atol=1e-9)
    ref = richardson(problem, 40)
    assert float(plan.value) == pytest.approx(ref["value"], rel=1e-5)


@pytest.mark.extended
def test_the_gradient_under_jax_grad(bounded):
    """jax.grad of the value in a bound is minus its multiplier (the envelope theorem,
    through the plan's sweep at fixed multipliers)."""
    problem, plan, _ = bounded

    def value(radius):
        moved = eqx.tree_at(lambda q: q.stages[0].bounds[0].radius, problem, radius)
        return sp.solve(moved, formulation=PRE, dense=False).value

    g = jax.grad(value)(jnp.asarray(1.0))
    w = float(plan.bounds.multipliers[0])
    assert float(g) == pytest.approx(-w * 2 * 1.0 * (1 - 0.8), rel=1e-8)


@pytest.mark.extended
def test_gradients_in_the_targets_times_and_weights_are_those_of_the_resolved_value(bounded):
    """jax.grad of the bounded value in a waypoint's target, its time and the penalty's
    weight equals central differences of the value re-solved (new multipliers each
    time) at theta +- h: the multipliers' own change does not enter (Danskin)."""
    problem, _, _ = bounded
    picks = {
        "alpha": lambda q: q.stages[0].constraint.alpha,
        "t1": lambda q: q.stages[0].t1,
        "weight": lambda q: q.stages[0].penalty.weight,
    }

    def value(q):
        return sp.solve(q, formulation=PRE, dense=False).value

    g = eqx.filter_grad(value)(problem)
    for name, pick in picks.items():
        base = np.asarray(pick(problem), float)
        flat = np.ravel(base)
        for i in range(flat.size):
            h = 1e-4 * max(1.0, abs(flat[i]))

            def moved(d, i=i, pick=pick, base=base, h=h):
                v = np.ravel(base.copy())
                v[i] += d * h
                return float(value(eqx.tree_at(pick, problem, jnp.asarray(v.reshape(base.shape)))))

            fd = (moved(1) - moved(-1)) / (2 * h)
            assert float(np.ravel(pick(g))[i]) == pytest.approx(fd, rel=1e-5, abs=1e-8), name


@pytest.mark.extended
def test_study_and_tune_take_bounded_problems(bounded):
    """`study` of the bounded value over the ball's radius equals a loop of solves, and
    `tune` lowers it over the ball's radius (a wider ball costs less)."""
    problem, _, _ = bounded
    where = lambda q: q.stages[0].bounds[0].radius  # noqa: E731
    radii = jnp.array([0.9, 1.0, 1.1])

    def value(q):
        return sp.solve(q, formulation=PRE, dense=False).value

    batched = np.asarray(sp.study(value, problem, where=where, values=radii))
    looped = [float(value(eqx.tree_at(where, problem, r))) for r in radii]
    np.testing.assert_allclose(batched, looped, rtol=1e-9)
    assert looped[0] > looped[1] > looped[2]
    tuned = sp.tune(problem, value, where=where, parametrisation=sp.Interval(0.5, 1.5), steps=3)
    assert float(tuned.problem.stages[0].bounds[0].radius) > 1.0
    assert float(value(tuned.problem)) < looped[1]


@pytest.mark.extended
def test_the_gaussian_approximation_is_looser_and_named(robot):
    """The Gaussian quantile asks less of the second moment than Markov for the same
    promise; the report names it."""
    gauss = sp.ChanceConstraint(POSITION[:1], [-1.0], 0.5, 0.9, bound="gaussian")
    markov = sp.ChanceConstraint(POSITION[:1], [-1.0], 0.5, 0.9)
    assert float(gauss.second_moment_bound()) > float(markov.second_moment_bound())
    stages = (eqx.tree_at(lambda s: s.bounds, robot.stages[0], (gauss,)), robot.stages[1])
    plan = sp.solve(sp.Problem(robot.x0, robot.t0, stages), formulation=PRE, dense=False)
    assert plan.bounds.methods == ("gaussian",)
    assert float(plan.bounds.bounds[0]) == pytest.approx(_promised(0.5, 0.9, "gaussian"))


@pytest.mark.extended
def test_precommitted_with_bounds_is_below_stagewise(bounded):
    problem, plan, _ = bounded
    assert float(plan.value) <= float(sp.solve(problem, dense=False).value)
    assert math.isfinite(float(plan.value))


@pytest.mark.extended
def test_the_cli_reports_the_bounds_and_calls_the_gaussian_an_approximation(tmp_path, capsys):
    import json

    from stochplan_jax import cli

    data = {
        "x0": [0.0, 0.0],
        "dynamics": {
            "A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]],
            "G": [[[0.0], [0.0]], [[0.0], [0.3]]], "G0": [[0.0], [0.1]],
        },
        "stages": [
            {
                "t": 1.0,
                "constraint": {"C": [[1.0, 0.0]], "alpha": [1.0]},
                "penalty": {"weight": [[0.5]]},
                "bounds": [
                    {"C": [[1.0, 0.0]], "beta": [1.0], "radius": 0.1, "probability": 0.9, "bound": "gaussian"}
                ],
            }
        ],
    }
    path, out = tmp_path / "p.json", tmp_path / "r.json"
    path.write_text(json.dumps(data))
    assert cli.main(["solve", str(path), "--formulation", PRE, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "(gaussian: an approximation (the Gaussian quantile), not a guarantee)" in printed
    entry = json.loads(out.read_text())["bounds"]["entries"][0]
    assert entry["where"] == "stages[0].bounds[0]" and entry["method"] == "gaussian"
    assert entry["second_moment"] <= entry["bound"] * (1 + 1e-9)
    assert entry["bound"] == pytest.approx(_promised(0.1, 0.9, "gaussian"), rel=1e-12)
    assert entry["probability"] == 0.9 and entry["radius"] == 0.1
    # with --paths, the estimated probability of the promised event beside the promise
    args = ["solve", str(path), "--formulation", PRE, "--out", str(out)]
    assert cli.main([*args, "--paths", "4000", "--dt", "0.01"]) == 0
    printed = capsys.readouterr().out
    chance = json.loads(out.read_text())["monte_carlo"]["chance"]
    assert [c["where"] for c in chance] == ["stages[0].bounds[0]"]
    p, se = chance[0]["probability"], chance[0]["stderr"]
    assert 0 < se < 0.02 and abs(p - 0.9) < 0.1  # near the Gaussian approximation's promise
    assert f"P(|C X - beta| < radius) {p:.4f} +- {se:.2g} (promised >= 0.9, gaussian)" in printed
