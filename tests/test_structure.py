"""Structural properties: stage splitting, sub-problems, time-varying data, jit and grad."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import identical_stages, random_problem

import stochplan_jax as sp


def test_splitting_a_stage_leaves_the_value_unchanged():
    problem = random_problem(3, 3, 2, 2, 2, constraint_ranks=[2, 1])
    s0, s1 = problem.stages
    t_mid = 0.5 * (float(problem.t0) + float(s0.t1))
    fields = {k: getattr(s0, k) for k in ("A", "B", "G", "Q", "S", "R", "q", "r", "rho")}
    first = sp.Stage(t_mid, **fields)  # no constraint, no penalty in between
    split = sp.Problem(problem.x0, problem.t0, (first, s0, s1))
    v, v_split = sp.solve(problem).value, sp.solve(split).value
    assert float(v_split) == pytest.approx(float(v), rel=1e-9)
    mom = sp.moments(sp.solve(split))
    assert float(mom.expected_cost) == pytest.approx(float(v), rel=1e-7)


@pytest.mark.strict
def test_cost_to_go_equals_the_value_of_the_tail_problem(robot):
    plan = sp.solve(robot)
    assert float(plan.cost_to_go(0, robot.x0)) == pytest.approx(float(plan.value), rel=1e-14)
    x1 = jnp.array([-1.2, 0.4, 1.1, 0.9])
    tail = sp.Problem(x1, robot.stages[0].t1, robot.stages[1:])
    assert float(plan.cost_to_go(1, x1)) == pytest.approx(float(sp.solve(tail).value), rel=1e-9)


def test_constant_functions_of_time_match_arrays(robot):
    def const(a):
        return lambda t: jnp.asarray(a) + 0.0 * t

    stages = tuple(
        sp.Stage(
            s.t1, const(s.A), const(s.B), G=const(s.G),
            R=const(s.R), constraint=s.constraint, penalty=s.penalty,
        )
        for s in robot.stages
    )
    timed = sp.Problem(robot.x0, robot.t0, stages)
    assert float(sp.solve(timed).value) == pytest.approx(float(sp.solve(robot).value), rel=1e-12)


class Oscillating(eqx.Module):
    """A differentiable time-varying coefficient: base + amp * sin(omega t) * E."""

    base: jax.Array
    amp: jax.Array
    direction: jax.Array

    def __call__(self, t):
        return self.base + self.amp * jnp.sin(3.0 * t) * self.direction


def _time_varying_problem(amp=0.7):
    rng = np.random.default_rng(11)
    n = 2
    A = Oscillating(jnp.array(rng.standard_normal((n, n))), jnp.array(amp), jnp.eye(n))
    B = lambda t: jnp.array([[0.0], [1.0 + 0.5 * jnp.cos(t)]])  # noqa: E731
    Q = lambda t: (1.0 + t) * jnp.eye(n)  # noqa: E731
    G = 0.3 * rng.standard_normal((n, n, 1))
    s0 = sp.Stage(1.0, A, B, G=G, Q=Q, constraint=sp.Constraint([[1.0, 0.0]], [0.5]))
    s1 = sp.Stage(2.0, A, B, G=G, constraint=sp.Constraint(np.eye(2), [0.0, 0.0]),
                  penalty=sp.Penalty(0.5))
    return sp.Problem(jnp.array([1.0, -0.5]), 0.0, (s0, s1))


@pytest.mark.strict
def test_time_varying_problem_value_equals_expected_cost_and_meets_its_waypoint():
    problem = _time_varying_problem()
    plan = sp.solve(problem)
    mom = sp.moments(plan)
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-7)
    np.testing.assert_allclose(mom.residuals[1], 0.0, atol=1e-8)


@pytest.mark.strict
def test_jit_and_grad_through_the_value(robot):
    def value(problem):
        return sp.solve(problem).value

    grads = jax.jit(jax.grad(value))(robot)
    w = robot.stages[0].penalty.weight
    g_w = grads.stages[0].penalty.weight
    h = 1e-4
    bump = lambda d: eqx.tree_at(lambda p: p.stages[0].penalty.weight, robot, w + d)  # noqa: E731
    fd = (value(bump(h)) - value(bump(-h))) / (2 * h)
    assert float(g_w) == pytest.approx(float(fd), rel=1e-6)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(grads))


def test_grad_reaches_a_time_function_module():
    problem = _time_varying_problem()

    def value(amp):
        p = eqx.tree_at(lambda p: [s.A.amp for s in p.stages], problem, [amp, amp])
        return sp.solve(p).value

    g = eqx.filter_jit(eqx.filter_grad(value))(jnp.array(0.7))
    h = 1e-4
    fd = (value(jnp.array(0.7 + h)) - value(jnp.array(0.7 - h))) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)


@pytest.mark.strict
def test_identical_stages_share_one_scan_and_match_the_reference():
    from reference import reference_solve

    from stochplan_jax._runs import runs
    from stochplan_jax._sweep import _stacked_runs

    problem = identical_stages(9)
    assert runs(problem.stages) == [list(range(8, -1, -1))]
    # an eager solve stacks a run longer than 8 stages before its program (one array
    # per leaf): the last stage first, the times still weakly typed as in a traced sweep
    (stacked,) = _stacked_runs(problem)
    stage, starts, index = stacked
    assert stage.A.shape == (9, 3, 3) and stage.t1.weak_type and starts.weak_type
    np.testing.assert_array_equal(stage.t1, 0.5 * np.arange(9, 0, -1))
    np.testing.assert_array_equal(starts, 0.5 * np.arange(8, -1, -1))
    np.testing.assert_array_equal(index, np.arange(9))
    plan = sp.solve(problem)
    ref = reference_solve(problem, rtol=1e-13, atol=1e-13)
    assert float(plan.value) == pytest.approx(ref["value"], rel=1e-9)
    for k in range(9):
        np.testing.assert_allclose(plan.stages[k].W0, ref["W0"][k], rtol=1e-8)
    mom = sp.moments(plan, np.linspace(0.0, 4.5, 19))
    assert float(mom.expected_cost) == pytest.approx(float(plan.value), rel=1e-7)
    for k in range(9):
        np.testing.assert_allclose(mom.residuals[k], 0.0, atol=1e-8)
        assert mom.ts_mean[2 * (k + 1)] == pytest.approx(np.asarray(mom.mean[k + 1]), rel=1e-9, abs=1e-12)


def test_float32_problems_stay_float32_and_mixed_ones_promote():
    """One dtype per problem: a float32 problem (defaults included) is swept in float32
    through the stacked run of 9 identical stages; a float64 array widens it."""
    import diffrax as dfx
    from reference import reference_solve

    rng = np.random.default_rng(4)
    A, B = rng.standard_normal((3, 3)) * 0.5, rng.standard_normal((3, 2))
    G = 0.2 * rng.standard_normal((3, 3, 2))
    C, alpha = rng.standard_normal((1, 3)), rng.standard_normal(1)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731

    def problem(cast, Q=None):
        stages = tuple(
            sp.Stage(0.5 * (k + 1), cast(A), cast(B), G=cast(G), Q=Q if k == 4 else None,
                     constraint=sp.Constraint(cast(C), cast(alpha)), penalty=sp.Penalty(0.3))
            for k in range(9)
        )
        return sp.Problem(cast(np.ones(3)), 0.0, stages)

    p32 = problem(f32)
    dtypes = {x.dtype for x in jax.tree_util.tree_leaves(p32)}
    assert dtypes == {np.dtype(np.float32)}  # Q, R, ..., the times and the weight too
    mixed = problem(f32, Q=np.eye(3))  # one float64 array
    assert {x.dtype for x in jax.tree_util.tree_leaves(mixed)} == {np.dtype(np.float64)}

    loose = dfx.PIDController(rtol=1e-5, atol=1e-5)
    plan = sp.solve(p32, stepsize_controller=loose)
    ref = reference_solve(problem(np.asarray), rtol=1e-10, atol=1e-10)
    assert plan.value.dtype == np.float32
    assert float(plan.value) == pytest.approx(ref["value"], rel=5e-5)
    mom = sp.moments(plan, stepsize_controller=loose)
    assert mom.expected_cost.dtype == np.float32
    assert float(mom.expected_cost) == pytest.approx(ref["value"], rel=5e-5)
    with pytest.raises(ValueError, match=r"`stepsize_controller` asks for rtol = 1e-12, below what float32"):
        sp.moments(plan)
    # integer arguments promote with the float32 plan, as before they were checked
    x = [0] * p32.n
    assert plan.cost_to_go(0, x).dtype == np.float32
    assert plan.gains(0, 0)[0].dtype == plan.stages[0].P(0).dtype == np.float32
    assert sp.gaussian_tail(mom, 1, [1] + [0] * (p32.n - 1), 0).dtype == np.float32

    edited = eqx.tree_at(lambda p: p.stages[3].constraint.alpha, p32, np.ones(1))
    with pytest.raises(ValueError, match=r"`problem.stages\[3\].constraint.alpha` has dtype float64, but the problem's other arrays are float32"):
        sp.solve(edited, stepsize_controller=loose)
    # functions of time alone give the dtype too: the defaults (R = I, ...) follow them
    functions = sp.Stage(0.5, lambda t: f32(A) * jnp.cos(t).astype(jnp.float32), lambda t: f32(B))
    only = sp.Problem(f32(np.ones(3)), 0.0, (functions,))
    assert {x.dtype for x in jax.tree_util.tree_leaves(only) if hasattr(x, "dtype")} == {np.dtype(np.float32)}
    # a function's float64 output widens the problem; a narrower one cannot be promoted
    timed = sp.Stage(0.5, lambda t: f32(A) * jnp.cos(t), f32(B))
    assert sp.Problem(f32(np.ones(3)), 0.0, (timed,)).x0.dtype == np.float64
    timed = sp.Stage(0.5, lambda t: jnp.eye(3, dtype=jnp.float16), f32(B))
    with pytest.raises(ValueError, match=r"`stages\[0\].A` is a function of time that returns float16, but the problem's arrays are float32"):
        sp.Problem(f32(np.ones(3)), 0.0, (timed,))


def test_grad_through_a_scanned_run_matches_finite_differences():
    """The investment's three identical stages are swept by one scan."""
    base = sp.examples.investment(P0=1.0, weight=0.5)

    def value(w):
        p = eqx.tree_at(lambda p: p.stages[1].penalty.weight, base, w)
        return sp.solve(p).value

    w = jnp.array(0.5)
    g = jax.grad(value)(w)  # eager, as a user's first try (the other tests jit theirs)
    h = 1e-5
    fd = (value(w + h) - value(w - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.extended
def test_diffrax_options_pass_through(robot):
    import diffrax as dfx

    ref = float(sp.solve(robot).value)
    tsit = sp.solve(robot, solver=dfx.Tsit5(), stepsize_controller=dfx.PIDController(rtol=1e-11, atol=1e-12))
    assert float(tsit.value) == pytest.approx(ref, rel=1e-9)
    assert sum(int(s.num_steps) for s in tsit.stages) > sum(int(s.num_steps) for s in sp.solve(robot).stages)
    fixed = sp.solve(robot, stepsize_controller=dfx.ConstantStepSize(), dt0=0.05, dense=False)
    assert [int(s.num_steps) for s in fixed.stages] == [60, 60]
    assert float(fixed.value) == pytest.approx(ref, rel=1e-8)
    with pytest.raises(eqx.EquinoxRuntimeError, match="maximum number of solver steps"):
        sp.solve(robot, max_steps=5)

    # another adjoint passes through (gradients through both: tests/test_gradients.py)
    direct = sp.solve(robot, adjoint=dfx.DirectAdjoint(), dense=False)
    assert float(direct.value) == pytest.approx(ref, rel=1e-12)


@pytest.mark.extended
def test_moments_jit_and_vmap(robot):
    ts = jnp.linspace(0.0, 6.0, 7)
    cost = jax.jit(lambda p, ts: sp.moments(sp.solve(p), ts).expected_cost)(robot, ts)
    assert float(cost) == pytest.approx(float(sp.solve(robot).value), rel=1e-8)

    # the gradient through `moments` is checked against finite differences in
    # test_tuning (the spread objective) and test_gradients (the objectives' chain)
    ws = jnp.array([1.0, 7.0, 20.0])
    batched = jax.vmap(
        lambda w: sp.solve(eqx.tree_at(lambda p: p.stages[0].penalty.weight, robot, w), dense=False).value
    )(ws)
    looped = [float(sp.solve(eqx.tree_at(lambda p: p.stages[0].penalty.weight, robot, w)).value) for w in ws]
    np.testing.assert_allclose(batched, looped, rtol=1e-10)


@pytest.mark.strict
def test_the_librarys_jit_takes_its_compiler_options_at_the_top_level_only():
    # JAX refuses compiler options on a nested jit: inside any transform, or inside a
    # jit whose arguments are all concrete (a closed-over constant), the plain one runs
    from stochplan_jax._jit import filter_jit

    f = filter_jit(lambda x: jnp.sin(x) * x)
    x = jnp.array([0.3, 1.1])
    expected = np.sin(np.asarray(x)) * np.asarray(x)
    np.testing.assert_allclose(f(x), expected, rtol=1e-15)
    np.testing.assert_allclose(jax.jit(lambda: f(x))(), expected, rtol=1e-15)
    np.testing.assert_allclose(jax.jit(f)(x), expected, rtol=1e-15)
    np.testing.assert_allclose(jax.vmap(f)(x[:, None])[:, 0], expected, rtol=1e-15)
    derivative = np.cos(np.asarray(x)) * np.asarray(x) + np.sin(np.asarray(x))
    np.testing.assert_allclose(jax.grad(lambda y: f(y).sum())(x), derivative, rtol=1e-14)
    np.testing.assert_allclose(jax.jacfwd(f)(x).diagonal(), derivative, rtol=1e-14)
    # concrete arguments under grad of something else: the top-level one, and right
    g = jax.grad(lambda s: s * f(x).sum())(2.0)
    np.testing.assert_allclose(g, expected.sum(), rtol=1e-15)


def _fresh_buffer_sizes(monkeypatch, first: int, growth: int):
    """Start every dense sweep at a buffer of `first` steps, forgetting what was learnt."""
    import collections

    from stochplan_jax import _dense_buffer

    monkeypatch.setattr(_dense_buffer, "FIRST_LENGTH", first)
    monkeypatch.setattr(_dense_buffer, "GROWTH", growth)
    monkeypatch.setattr(_dense_buffer, "_hints", collections.OrderedDict())
    return _dense_buffer._hints


def _buffer_length(plan) -> set:
    return {s.riccati.interpolation.ts.shape[-1] - 1 for s in plan.stages}


@pytest.mark.strict
def test_a_dense_plan_holds_the_steps_taken_and_a_full_buffer_is_retried(
    robot, robot_plan, monkeypatch
):
    robot_plan = robot_plan[0]
    from stochplan_jax._dense_buffer import FIRST_LENGTH

    # the robot's stages take a few dozen adaptive steps each (the count moves with the
    # solver's version, so no exact number): the default first buffer (64) holds both,
    # whatever `max_steps` (4096) would allow
    steps = [int(s.num_steps) for s in robot_plan.stages]
    assert FIRST_LENGTH == 64 and all(8 <= k <= FIRST_LENGTH for k in steps), steps
    assert _buffer_length(robot_plan) == {64}
    # a buffer of 1 step is filled at once; with throw=True nothing is raised, and the
    # retry with 64 gives the same plan, value for value
    hints = _fresh_buffer_sizes(monkeypatch, first=1, growth=64)
    plan = sp.solve(robot)
    assert _buffer_length(plan) == {64} and list(hints.values()) == [64]
    assert float(plan.value) == float(robot_plan.value)
    for k, (a, b) in enumerate(zip(plan.stages, robot_plan.stages, strict=True)):
        ts = np.linspace(float(a.t0), float(a.t1), 7)
        for t in ts:
            np.testing.assert_array_equal(a.Phat(t), b.Phat(t), err_msg=f"stage {k}, t = {t}")
            np.testing.assert_array_equal(a.Nhat(t), b.Nhat(t), err_msg=f"stage {k}, t = {t}")


def test_a_failure_behind_a_full_buffer_raises_its_own_cause(monkeypatch):
    # stage 2 of a scanned run has an unreachable waypoint; its first sweep fills a
    # 1-step buffer (every stage does), which must not be mistaken for the failure
    B_on, B_off = np.array([[1.0], [1.0]]), np.array([[1.0], [0.0]])
    stages = tuple(
        sp.Stage(k + 1.0, np.zeros((2, 2)), B_off if k == 2 else B_on,
                 constraint=sp.Constraint([[0.0, 1.0]] if k == 2 else [[1.0, 0.5]], [0.3]))
        for k in range(4)
    )
    problem = sp.Problem([0.0, 0.0], 0.0, stages)
    _fresh_buffer_sizes(monkeypatch, first=1, growth=64)
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"stages\[2\]: the Gramian"):
        sp.solve(problem)
    # with throw=False the plan reports the cause, not a full buffer
    plan = sp.solve(problem, throw=False)
    assert plan.result == sp.RESULTS.singular_gramian
    assert _buffer_length(plan) == {64}


def test_small_products_equal_numpy():
    # the sweep's and the moments' products, written out below the size limit and dots
    # above it, against numpy; under vmap too (the batched studies)
    from stochplan_jax._small_products import UNROLL, congruence_sum, matmul

    rng = np.random.default_rng(5)
    shapes = [((5, 5), (5, 5)), ((5, 2), (2, 5)), ((2, 5), (5,)), ((1, 1), (1, 3))]
    shapes += [((9, 9), (9, 9))]
    assert 9**3 > UNROLL >= 5**3  # both branches are taken
    for sa, sb in shapes:
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        np.testing.assert_allclose(matmul(jnp.asarray(a), jnp.asarray(b)), a @ b, rtol=1e-13)
    a, b = rng.normal(size=(3, 4, 6)), rng.normal(size=(3, 6, 2))
    batched = jax.vmap(matmul)(jnp.asarray(a), jnp.asarray(b))
    np.testing.assert_allclose(batched, np.einsum("bik,bkj->bij", a, b), rtol=1e-13)
    # the derivative rule (multiply-sums), in reverse and forward mode, one side held
    # fixed, for a matrix and a vector right operand, and under vmap
    a, b, w = rng.normal(size=(5, 4)), rng.normal(size=(4, 3)), rng.normal(size=(5, 3))
    ga, gb = jax.grad(lambda x, y: jnp.sum(matmul(x, y) * w), argnums=(0, 1))(a, b)
    np.testing.assert_allclose(ga, w @ b.T, rtol=1e-13)
    np.testing.assert_allclose(gb, a.T @ w, rtol=1e-13)
    da = jnp.asarray(rng.normal(size=a.shape))
    _, tangent = jax.jvp(lambda x: matmul(x, jnp.asarray(b)), (jnp.asarray(a),), (da,))
    np.testing.assert_allclose(tangent, da @ b, rtol=1e-13)
    v, u = rng.normal(size=4), rng.normal(size=5)
    ga, gv = jax.grad(lambda x, y: matmul(x, y) @ u, argnums=(0, 1))(a, v)
    np.testing.assert_allclose(ga, np.outer(u, v), rtol=1e-13)
    np.testing.assert_allclose(gv, a.T @ u, rtol=1e-13)
    dv = jnp.asarray(rng.normal(size=4))
    primal, tangent = jax.jvp(matmul, (jnp.asarray(a), jnp.asarray(v)), (da, dv))
    np.testing.assert_allclose(primal, a @ v, rtol=1e-13)
    np.testing.assert_allclose(tangent, da @ v + a @ dv, rtol=1e-13)
    ws = rng.normal(size=(3, 5, 3))
    grads = jax.vmap(jax.grad(lambda x, y: jnp.sum(matmul(x, b) * y)), in_axes=(None, 0))(a, ws)
    np.testing.assert_allclose(grads, ws @ b.T, rtol=1e-13)
    for k, n, d in [(4, 4, 2), (4, 7, 1), (3, 3, 5), (12, 12, 2)]:
        G, P = rng.normal(size=(k, n, d)), rng.normal(size=(n, n))
        want = np.einsum("kac,ab,lbc->kl", G, P, G)
        np.testing.assert_allclose(congruence_sum(jnp.asarray(G), jnp.asarray(P)), want, rtol=1e-12)


def test_the_remembered_buffer_length_is_keyed_on_the_options_values(robot):
    from stochplan_jax import _dense_buffer
    from stochplan_jax._ode_options import ODEOptions

    base = ODEOptions()
    options = dict(
        solver=base.solver,
        stepsize_controller=base.stepsize_controller,
        adjoint=base.adjoint,
        dt0=None,
        max_steps=4096,
        dense=True,
        throw=True,
    )
    key = _dense_buffer._key(robot, options, "stagewise")
    assert key == _dense_buffer._key(robot, dict(options), "stagewise")
    # as plain dict entries, max_steps and throw reached the key as their types only
    for change in (dict(max_steps=100), dict(throw=False)):
        assert _dense_buffer._key(robot, options | change, "stagewise") != key
    assert _dense_buffer._key(robot, options, "precommitted") != key


def test_the_lazy_table_and_the_type_checking_imports_name_the_same_things():
    """`__init__.py` lists its public names twice: the imports under `TYPE_CHECKING`, which
    type checkers and the API docs read, and the table `_MODULES`, which `__getattr__`
    reads at run time. They must agree, name for name and module for module."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(sp))
    block = next(node for node in tree.body if isinstance(node, ast.If))
    imported = {
        alias.asname: node.module or alias.name
        for node in block.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    assert all(
        isinstance(node, ast.ImportFrom) and all(a.asname == a.name for a in node.names)
        for node in block.body
    )  # `from ._x import y as y` only: the explicit re-export type checkers recognise
    assert imported.pop("examples") == "examples"  # `from . import examples`: a module
    assert imported == sp._EXPORTS
    assert sorted(sp.__all__) == sorted([*imported, "examples"])


def test_dir_lists_the_librarys_names_only():
    """`dir(sp)` is what a user may use: the exported names and the public modules, not
    the package's own imports (`ast`, `importlib`, `TYPE_CHECKING`)."""
    names = set(dir(sp))
    assert not names & {"ast", "importlib", "TYPE_CHECKING", "annotations"}
    assert names >= set(sp.__all__) | {"plot", "examples", "solve", "__version__"}
    assert all(not n.startswith("_") or n == "__version__" for n in names)
    for name in names:
        getattr(sp, name)
