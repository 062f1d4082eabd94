"""Bad input gets a clear error naming the argument, the expectation and what came."""

import json

import equinox as eqx
import numpy as np
import pytest

import stochplan_jax as sp

A2, B2 = np.zeros((2, 2)), np.array([[0.0], [1.0]])


def stage(**kw):
    base = dict(t1=1.0, A=A2, B=B2)
    base.update(kw)
    return sp.Stage(**base)


@pytest.mark.strict
@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(B=np.ones((3, 1))), r"`B` must have shape \(n, m\) = \(2, m\).*got \(3, 1\)"),
        (dict(A=np.ones((2, 3))), r"`A` must be a square \(n, n\) matrix; got shape \(2, 3\)"),
        (dict(R=np.eye(2)), r"`R` must have shape \(1, 1\).*got \(2, 2\)"),
        (dict(Q=np.eye(3)), r"`Q` must have shape \(2, 2\).*got \(3, 3\)"),
        (dict(S=np.ones((2, 2))), r"`S` must have shape \(2, 1\).*got \(2, 2\)"),
        (dict(q=np.ones(3)), r"`q` must have shape \(2,\).*got \(3,\)"),
        (dict(r=np.ones(2)), r"`r` must have shape \(1,\).*got \(2,\)"),
        (dict(rho=np.ones(2)), r"`rho` must have shape \(\).*got \(2,\)"),
        (dict(G=np.ones((2, 2))), r"`G` must have shape \(n, n, d\) = \(2, 2, d\).*got \(2, 2\)"),
        (dict(t1=[1.0, 2.0]), r"`t1` must have shape \(\)"),
        (dict(t1=np.nan), r"`t1` must be finite"),
        (dict(A=[[np.nan, 0], [0, 0]]), r"`A` must be finite; got nan at index \(0, 0\)"),
        (dict(G=np.full((2, 2, 1), np.inf)), r"`G` must be finite"),
        (dict(R=[[0.0]]), r"`R` must be positive definite \(every control must cost: u\^T R u > 0 for u != 0\)"),
        (dict(R=[[-1.0]]), r"`R` must be positive definite"),
        (dict(Q=-np.eye(2)), r"`\[\[Q, S\], \[S\^T, R\]\]` must be positive semidefinite"),
        (dict(Q=np.eye(2), S=[[3.0], [0.0]]), r"must be positive semidefinite \(condition \(2.3\)\)"),
        (dict(Q=[[1.0, 2.0], [0.0, 1.0]]), r"`Q` must be symmetric"),
        (dict(A="ab"), r"`A` must be an array of real numbers"),
        (dict(constraint=sp.Constraint(np.eye(3), np.zeros(3))), r"`constraint.C` must have shape \(p, n\) = \(3, 2\)"),
        (dict(penalty=sp.Penalty(1.0)), r"`penalty` has no `C` and the stage has no constraint"),
        (dict(penalty=sp.Penalty(1.0, np.eye(3))), r"`penalty.C` must have shape \(p, n\) = \(3, 2\)"),
    ],
)
def test_stage_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        stage(**kw)


def test_stage_refuses_a_constraint_of_another_type():
    # not `strict`: there jaxtyping refuses the argument before the library's own check
    with pytest.raises(ValueError, match=r"`constraint` must be a Constraint or None; got str"):
        stage(constraint="x")


@pytest.mark.strict
def test_time_function_shape_is_checked():
    with pytest.raises(ValueError, match=r"`A` must be a square"):
        stage(A=lambda t: t * np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"`Q` must have shape \(2, 2\)"):
        stage(Q=lambda t: t * np.eye(3))


@pytest.mark.strict
@pytest.mark.parametrize(
    "args,match",
    [
        (([[1.0, 1.0], [1.0, 1.0]], [1.0, 2.0]), r"`C` must have full row rank.*got rank 1"),
        (([[1.0, 0.0]], [1.0, 2.0]), r"`alpha` must have shape \(1,\) to match `C` \(1, 2\); got \(2,\)"),
        (([1.0, 0.0], [1.0]), r"`C` must be a \(p, n\) matrix"),
        (([[np.inf, 0.0]], [1.0]), r"`C` must be finite"),
        (([[1.0, 0.0]], [np.nan]), r"`alpha` must be finite"),
    ],
)
def test_constraint_errors(args, match):
    with pytest.raises(ValueError, match=match):
        sp.Constraint(*args)


@pytest.mark.strict
@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(weight=-1.0), r"`weight` must be >= 0; got -1.0"),
        (dict(weight=np.nan), r"`weight` must be finite"),
        (dict(weight=[1.0, 2.0]), r"`weight` must be a scalar or a square \(p, p\) matrix; got shape \(2,\)"),
        (dict(weight=[[1.0, 0.0], [0.0, -1.0]], C=np.eye(2)), r"`weight` must be a symmetric positive semidefinite matrix"),
        (dict(weight=1.0, beta=[1.0]), r"`beta` was given without `C`"),
        (dict(weight=1.0, C=[[1.0, 0.0]], beta=[1.0, 2.0]), r"`beta` must have shape \(1,\)"),
    ],
)
def test_penalty_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        sp.Penalty(**kw)


@pytest.mark.strict
def test_problem_errors():
    s1, s2 = stage(t1=1.0), stage(t1=2.0)
    with pytest.raises(ValueError, match=r"strictly increasing: `stages\[1\].t1` = 1.0 must be > `stages\[0\].t1` = 2.0"):
        sp.Problem([0.0, 0.0], 0.0, (s2, s1))
    with pytest.raises(ValueError, match=r"`stages\[0\].t1` = 1.0 must be > `t0` = 1.0"):
        sp.Problem([0.0, 0.0], 1.0, (s1,))
    with pytest.raises(ValueError, match=r"`t0` must be finite"):
        sp.Problem([0.0, 0.0], np.inf, (s1,))
    with pytest.raises(ValueError, match=r"`x0` must have shape \(2,\) to match stages\[0\].A"):
        sp.Problem([0.0, 0.0, 0.0], 0.0, (s1,))
    with pytest.raises(ValueError, match=r"`x0` must be finite"):
        sp.Problem([0.0, np.nan], 0.0, (s1,))
    with pytest.raises(ValueError, match=r"`stages` must be a non-empty tuple"):
        sp.Problem([0.0, 0.0], 0.0, ())
    with pytest.raises(ValueError, match=r"`stages\[1\]` must be a Stage; got int"):
        sp.Problem([0.0, 0.0], 0.0, (s1, 3))
    s3 = sp.Stage(3.0, np.zeros((3, 3)), np.ones((3, 1)))
    with pytest.raises(ValueError, match=r"`stages\[1\]` has state dimension 3; every stage must have n = 2"):
        sp.Problem([0.0, 0.0], 0.0, (s1, s3))


def _uncontrollable_problem():
    # x2 is not driven by the control, yet the second stage constrains it
    B = np.array([[1.0], [0.0]])
    s1 = sp.Stage(1.0, A2, B, constraint=sp.Constraint([[1.0, 0.0]], [1.0]))
    s2 = sp.Stage(2.0, A2, B, constraint=sp.Constraint([[0.0, 1.0]], [1.0]))
    return sp.Problem([0.0, 0.0], 0.0, (s1, s2))


def test_singular_gramian_raises_inside_jit_naming_the_stage():
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"stages\[1\]: the Gramian W\(t_k\) of this stage's constraint is singular"):
        sp.solve(_uncontrollable_problem())


def test_an_eager_failure_raises_the_library_error_with_its_sentence_first():
    """Eagerly, the library's own `SolveError` with the library's sentence alone (no
    Equinox debugging tips); under `jax.jit` the run-time check is kept."""
    import jax

    with pytest.raises(sp.SolveError) as info:
        sp.solve(_uncontrollable_problem())
    message = str(info.value)
    assert message.startswith("stages[1]: the Gramian W(t_k) of this stage's constraint")
    assert "EQX_ON_ERROR" not in message and "JAX_DISABLE_JIT" not in message
    assert info.value.__cause__ is None and info.value.__suppress_context__
    runtime = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)
    with pytest.raises(runtime, match=r"stages\[1\]: the Gramian") as info:
        jax.jit(lambda p: sp.solve(p, dense=False).value)(_uncontrollable_problem())
    assert not isinstance(info.value, sp.SolveError)


def test_a_coefficient_of_the_state_is_refused_as_time_only():
    B = np.array([[1.0], [0.0]])
    with pytest.raises(ValueError, match=r"`A` must be an array or a function of time alone") as info:
        sp.Stage(1.0, lambda t, x: A2 * x[0], B)
    assert "nonlinear" in str(info.value) and "missing 1 required positional argument" in str(info.value)


@pytest.mark.strict
def test_singular_gramian_result_code_with_throw_false():
    plan = sp.solve(_uncontrollable_problem(), throw=False)
    assert plan.result == sp.RESULTS.singular_gramian
    assert plan.stages[1].result == sp.RESULTS.singular_gramian
    assert plan.stages[0].result != sp.RESULTS.successful  # inherits non-finite values
    good = sp.solve(sp.examples.robot(), throw=False)
    assert good.result == sp.RESULTS.successful


def test_moments_needs_dense_plan(robot):
    plan = sp.solve(robot, dense=False)
    with pytest.raises(ValueError, match=r"no dense solution: call `solve\(problem, dense=True\)`"):
        sp.moments(plan)


def test_moments_grid_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match=r"`ts` must be non-decreasing times within \[t0, t_N\] = \[0.0, 6.0\]"):
        sp.moments(plan, np.array([0.0, 7.0]))
    with pytest.raises(ValueError, match=r"`ts` must be a 1-D array"):
        sp.moments(plan, np.zeros((2, 2)))


def test_plan_method_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match=r"`k` must be a stage index in 0..1; got 2"):
        plan.cost_to_go(2, robot.x0)
    with pytest.raises(ValueError, match=r"stage 0 works towards a constraint: pass the held multiplier `lam`"):
        plan.control(0, 0.5, robot.x0)


# ---- problem files -------------------------------------------------------------------

GOOD = {
    "x0": [0.0, 0.0],
    "dynamics": {"A": [[0, 1], [0, 0]], "B": [[0], [1]]},
    "stages": [{"t": 1.0, "constraint": {"C": [[1, 0]], "alpha": [1.0]}}],
}


def _write(tmp_path, data, name="p.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _with(path_keys, value):
    data = json.loads(json.dumps(GOOD))
    target = data
    for key in path_keys[:-1]:
        target = target[key]
    target[path_keys[-1]] = value
    return data


@pytest.mark.strict
@pytest.mark.parametrize(
    "data,match",
    [
        (_with(["bogus"], 1), r"Unknown key `bogus`"),
        (_with(["stages", 0, "constraint", "gamma"], 1), r"Unknown key `stages\[0\].constraint.gamma`"),
        (_with(["dynamics", "C"], 1), r"Unknown key `dynamics.C`"),
        (_with(["stages", 0, "constraint", "alpha"], ["a"]), r"`stages\[0\].constraint.alpha` must be a number or a nested list of numbers"),
        (_with(["stages", 0, "constraint", "alpha"], [1.0, 2.0]), r"stages\[0\].constraint: `alpha` must have shape \(1,\)"),
        (_with(["dynamics", "A"], [[0, 1], [0]]), r"`dynamics.A` must be a rectangular nested list"),
        (_with(["stages", 0, "t"], True), r"`stages\[0\].t` must be a number"),
        (_with(["stages", 0, "penalty"], {"weight": -2.0}), r"stages\[0\].penalty: `weight` must be >= 0"),
        (_with(["stages", 0, "cost"], {"R": [[0.0]]}), r"^stages\[0\]\.cost\.R: `R` must be positive definite"),
        (_with(["stages"], []), r"`stages` must be a non-empty list"),
        (_with(["stages"], [{"constraint": {"C": [[1, 0]], "alpha": [1.0]}}]), r"Missing required key `stages\[0\].t`"),
        (_with(["stages", 0, "constraint"], {"C": [[1, 0]]}), r"Missing required key `stages\[0\].constraint.alpha`"),
        (_with(["x0"], [0.0, 0.0, 1.0]), r"problem: `x0` must have shape \(2,\)"),
        ({k: v for k, v in GOOD.items() if k != "dynamics"}, r"Missing `stages\[0\].dynamics.A`"),
        (_with(["stages", 0, "dynamics"], {"A": [[0, 1], [0, 0]], "B": [[0, 1], [1, 0]], "X": 1}), r"Unknown key `stages\[0\].dynamics.X`"),
        (_with(["name"], 3), r"`name` must be a string"),
    ],
)
def test_problem_file_errors(tmp_path, data, match):
    with pytest.raises(ValueError, match=match):
        sp.load_problem(_write(tmp_path, data))


@pytest.mark.strict
def test_problem_file_not_found_and_not_parsable(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"Problem file `.*nope.json` does not exist"):
        sp.load_problem(tmp_path / "nope.json")
    with pytest.raises(ValueError, match=r"is not valid JSON"):
        sp.load_problem(_write(tmp_path, "{x0: [1"))
    with pytest.raises(ValueError, match=r"is not valid TOML"):
        sp.load_problem(_write(tmp_path, "x0 = [1", name="p.toml"))


def test_singular_gramian_inside_a_scanned_run_names_its_stage():
    # four identical stages (one lax.scan); only stage 2's constraint is unreachable,
    # because the second state is driven only on the other stages
    B_on, B_off = np.array([[1.0], [1.0]]), np.array([[1.0], [0.0]])
    A = np.array([[0.0, 0.0], [0.0, 0.0]])
    stages = tuple(
        sp.Stage(k + 1.0, A, B_off if k == 2 else B_on,
                 constraint=sp.Constraint([[0.0, 1.0]] if k == 2 else [[1.0, 0.5]], [0.3]))
        for k in range(4)
    )
    problem = sp.Problem([0.0, 0.0], 0.0, stages)
    from stochplan_jax._runs import runs

    assert runs(problem.stages) == [[3, 2, 1, 0]]
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"stages\[2\]: the Gramian"):
        sp.solve(problem)


def _rotated_uncontrollable(p_rows):
    """A rotated system whose second mode is not driven; C asks for that mode."""
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, -s], [s, c]])
    A = T @ np.diag([0.3, -1.0]) @ T.T
    B = T @ np.array([[1.0], [0.0]])
    C = (np.array([[0.0, 1.0]]) @ T.T) if p_rows == 1 else np.eye(2)
    stage = sp.Stage(1.0, A, B, constraint=sp.Constraint(C, np.ones(p_rows)))
    return sp.Problem([0.2, -0.1], 0.0, (stage,))


@pytest.mark.parametrize("p_rows", [1, 2])
def test_singular_gramian_without_structural_zeros(p_rows):
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"stages\[0\]: the Gramian"):
        sp.solve(_rotated_uncontrollable(p_rows))
    plan = sp.solve(_rotated_uncontrollable(p_rows), throw=False)
    assert plan.result == sp.RESULTS.singular_gramian


def test_badly_scaled_constraint_rows_are_not_singular():
    """The check does not depend on how the rows of C are scaled."""
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])
    for scale in (1.0, 1e7):
        C = np.diag([scale, 1.0])
        stage = sp.Stage(1.0, A, B, constraint=sp.Constraint(C, C @ np.array([1.0, 0.0])))
        plan = sp.solve(sp.Problem([0.0, 0.0], 0.0, (stage,)))
        assert float(plan.value) == pytest.approx(12.0, rel=1e-9)  # x(1) = 1 at rest: 12


@pytest.mark.strict
def test_convexity_is_checked_when_cost_depends_on_time():
    with pytest.raises(ValueError, match=r"`R` must be positive definite.*at t1 = 1.0; Q depends on time"):
        stage(Q=lambda t: t * np.eye(2), R=[[0.0]])
    with pytest.raises(ValueError, match=r"`R` must be positive definite.*R depends on time"):
        stage(R=lambda t: -np.eye(1) * (1.0 + t))


@pytest.mark.strict
def test_plan_method_argument_errors(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match=r"`x` must be a state of shape \(4,\); got \(3,\)"):
        plan.cost_to_go(0, np.ones(3))
    with pytest.raises(ValueError, match=r"`x` must be a state of shape \(4,\); got \(5,\)"):
        plan.multiplier(0, np.ones(5))
    with pytest.raises(ValueError, match=r"`t` must lie in stage 0's interval \[0.0, 3.0\]; got 10.0"):
        plan.control(0, 10.0, robot.x0, np.zeros(1))
    with pytest.raises(ValueError, match=r"`lam` must be the multiplier on stage 0 of shape \(1,\); got \(2,\)"):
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
        (lambda: plan.gains(0, np.array([0.1, 0.2])), r"`t` must be a scalar time; got shape \(2,\)"),
        (lambda: plan.gains(0, 0.1 + 0j), r"`t` must be real"),
        (lambda: plan.stages[0].P(100.0), r"`t` must lie in the stage's interval \[0.0, 3.0\]; got 100.0"),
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
        jax.vmap(plan.stages[0].P)(ts), jnp.stack([plan.stages[0]._dense(t)[0][:-1, :-1] for t in ts])
    )


def test_float32_with_float64_tolerances_is_a_clear_error(robot):
    import jax

    problem32 = jax.tree_util.tree_map(lambda a: a.astype(np.float32), robot)
    with pytest.raises(ValueError, match=r"`stepsize_controller` asks for rtol = 1e-12, below what float32 resolves"):
        sp.solve(problem32)


def test_moments_of_a_failed_plan_is_a_clear_error():
    plan = sp.solve(_uncontrollable_problem(), throw=False)
    with pytest.raises(ValueError, match=r"`plan` did not solve, so its policy has no moments: The Gramian"):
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
    stages = tuple(sp.Stage(0.7 * (k + 1), A, B, constraint=sp.Constraint([[1.0]], [1.0])) for k in range(3))
    problem = sp.Problem([0.0], 0.0, stages)
    assert float(problem.stages[-1].t1) != 2.1
    mom = sp.moments(sp.solve(problem), np.linspace(0.0, 2.1, 8))
    assert float(mom.ts_mean[-1][0]) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.strict
def test_top_level_file_values_are_named_by_key_path(tmp_path):
    data = _with(["cost"], {"Q": [[1.0]]})
    # a top-level default is the error of its own key, reported once (not per stage)
    with pytest.raises(ValueError, match=r"^cost\.Q: `Q` must have shape \(2, 2\)"):
        sp.load_problem(_write(tmp_path, data))


def test_cli_reports_a_singular_gramian_without_jax_frames(tmp_path, capsys):
    from stochplan_jax import cli

    data = {"x0": [0.0, 0.0], "dynamics": {"A": [[0, 0], [0, 0]], "B": [[1], [0]]},
            "stages": [{"t": 1.0, "constraint": {"C": [[0, 1]], "alpha": [1.0]}}]}
    path = _write(tmp_path, data)
    assert cli.main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stochplan: error: stages[0]: the Gramian W(t_k)")
    assert "File " not in err and "JIT" not in err


def test_a_file_reports_every_error_at_once_first_first(tmp_path):
    data = {
        "x0": [0.0, "a"],
        "dynamics": {"A": [[0, 1], [0, 0]], "B": [[0], [1]]},
        "stages": [
            {"t": 1.0, "penalty": {"weight": -1.0}, "constraint": {"C": [[1, 0]], "alpha": [1.0]}},
            {"t": "two", "cost": {"R": [[0.0]]}, "constraint": {"C": [[1, 0]], "alpha": [2.0]}},
        ],
    }
    with pytest.raises(ValueError) as info:
        sp.load_problem(_write(tmp_path, data))
    lines = str(info.value).splitlines()
    assert lines[0] == "Problem file has 4 errors:"
    assert lines[1].startswith("  - `x0` must be a number or a nested list of numbers")
    assert lines[2].startswith("  - stages[0].penalty: `weight` must be >= 0")
    assert lines[3].startswith("  - `stages[1].t` must be a number")
    assert lines[4].startswith("  - stages[1].cost.R: `R` must be positive definite")
    assert "(2.3)" not in lines[4]  # condition (2.3) is about Q - S R^-1 S^T
    assert len(lines) == 5


def test_file_errors_use_the_file_key_names(tmp_path):
    two = [{"t": 2.0, "constraint": {"C": [[1, 0]], "alpha": [1.0]}}, {"t": 1.0}]
    with pytest.raises(ValueError, match=r"`stages\[1\]\.t` = 1\.0 must be > `stages\[0\]\.t` = 2\.0"):
        sp.load_problem(_write(tmp_path, _with(["stages"], two)))
    with pytest.raises(ValueError, match=r"^stages\[0\]\.t: `t` must have shape \(\)"):
        sp.load_problem(_write(tmp_path, _with(["stages", 0, "t"], [1.0, 2.0])))
    # a wrong top-level `dynamics.G` is that key's error, once, whatever the stage count
    data = _with(["dynamics", "G"], [[[0.0]], [[0.0]]])
    data["stages"].append({"t": 2.0})
    with pytest.raises(ValueError, match=r"^dynamics\.G: `G` must have shape \(n, n, d\) = \(2, 2, d\)") as info:
        sp.load_problem(_write(tmp_path, data))
    assert "stages[" not in str(info.value) and "\n" not in str(info.value)


def test_the_cli_suggests_what_a_file_user_can_do_about_a_singular_gramian(tmp_path, capsys):
    from stochplan_jax import cli

    data = {"x0": [0.0, 0.0], "dynamics": {"A": [[0, 0], [0, 0]], "B": [[1], [0]]},
            "stages": [{"t": 1.0, "constraint": {"C": [[0, 1]], "alpha": [1.0]}}]}
    assert cli.main(["solve", str(_write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert "throw=False" not in err
    assert "In the problem file:" in err and "`stages[k].penalty`" in err


def test_the_toml_example_is_the_json_one():
    from pathlib import Path

    import jax

    root = Path(__file__).resolve().parents[1] / "examples"
    name, from_toml = sp.read_problem_file(root / "robot.toml")
    from_json = sp.load_problem(root / "robot.json")
    assert name == "robot"
    for a, b in zip(jax.tree.leaves(from_toml), jax.tree.leaves(from_json), strict=True):
        np.testing.assert_array_equal(a, b)


def _bad_values(robot):
    """Values the constructors refuse, set with `eqx.tree_at` (no constructor runs)."""
    import jax.numpy as jnp

    at = eqx.tree_at
    return {
        r"Stage times must be strictly increasing: `stages\[0\].t1`": at(
            lambda q: q.stages[0].t1, robot, jnp.asarray(-1.0)
        ),
        r"`stages\[1\].penalty.weight` must be >= 0": at(
            lambda q: q.stages[1].penalty.weight, robot, jnp.asarray(-0.5)
        ),
        r"`stages\[0\].R` must be positive definite": at(
            lambda q: q.stages[0].R, robot, -jnp.eye(2)
        ),
        r"condition \(2.3\)": at(lambda q: q.stages[1].Q, robot, -jnp.eye(4)),
        r"`stages\[1\].A` must be finite": at(
            lambda q: q.stages[1].A, robot, robot.stages[1].A.at[0, 1].set(jnp.nan)
        ),
    }


@pytest.mark.extended
def test_value_checks_hold_eagerly_and_under_jit_vmap_and_grad(robot):
    """Never a plausible number from values eager construction would refuse (issue 18)."""
    import jax
    import jax.numpy as jnp

    value = jax.jit(lambda q: sp.solve(q, dense=False).value)  # one program for all
    for match, bad in _bad_values(robot).items():
        with pytest.raises(ValueError, match=match):  # eagerly: the same words
            sp.solve(bad, dense=False)
        with pytest.raises(Exception, match=match):  # traced: a runtime check
            jax.block_until_ready(value(bad))
    assert float(value(robot)) == pytest.approx(float(sp.solve(robot, dense=False).value))
    times = jnp.array([3.0, -1.0])
    with pytest.raises(Exception, match="strictly increasing"):
        jax.block_until_ready(
            jax.vmap(lambda t: value(eqx.tree_at(lambda q: q.stages[0].t1, robot, t)))(times)
        )
    with pytest.raises(Exception, match="must be >= 0"):
        negative = eqx.tree_at(lambda q: q.stages[1].penalty.weight, robot, jnp.asarray(-0.5))
        jax.block_until_ready(jax.grad(value)(negative))
    # throw=False: a result code, never a success
    plan = jax.jit(lambda q: sp.solve(q, dense=False, throw=False))(
        eqx.tree_at(lambda q: q.stages[0].R, robot, -jnp.eye(2))
    )
    assert plan.result == sp.RESULTS.invalid_problem


def test_remembered_value_checks_follow_the_leaves(robot):
    """An eager solve remembers that a problem of JAX arrays passed its checks, never
    for another leaf: a replaced leaf, or a numpy leaf changed in place, is checked."""
    import jax.numpy as jnp

    from stochplan_jax._value_checks import concrete_violations, violations

    def same(a, b):
        return np.array_equal(a[0], b[0]) and a[1] == b[1]

    assert float(sp.solve(robot, dense=False).value) > 0  # passes, and is remembered
    assert same(concrete_violations(robot), violations(robot, np))
    bad = eqx.tree_at(lambda q: q.stages[0].R, robot, -jnp.eye(2))
    assert same(concrete_violations(bad), violations(bad, np))
    with pytest.raises(ValueError, match=r"`stages\[0\].R` must be positive definite"):
        sp.solve(bad, dense=False)
    R = np.eye(2)  # a numpy leaf (put there by `tree_at`, not by a constructor)
    editable = eqx.tree_at(lambda q: q.stages[0].R, robot, R)
    sp.solve(editable, dense=False)
    R[1, 1] = -1.0
    with pytest.raises(ValueError, match=r"`stages\[0\].R` must be positive definite"):
        sp.solve(editable, dense=False)


def test_wrong_kinds_of_argument_say_what_was_expected(robot):
    import jax

    with pytest.raises(ValueError, match="`problem` must be a stochplan_jax.Problem.*got list"):
        sp.solve([robot, robot])
    with pytest.raises(ValueError, match="got dict"):
        sp.solve({})
    with pytest.raises(ValueError, match="`plan` must be a Plan.*Solve the problem first"):
        sp.monte_carlo(robot, jax.random.key(0), n_paths=10, dt=0.1)
    with pytest.raises(ValueError, match="`plan` must be a Plan"):
        sp.moments(robot)


def test_an_asymmetric_weight_set_with_tree_at_counts_as_its_symmetric_part(robot):
    # u^T R u sees only the symmetric part of R (and x^T Q x that of Q); a matrix
    # changed with eqx.tree_at is never rebuilt, so never checked for symmetry
    def value(R, Q):
        problem = eqx.tree_at(lambda p: (p.stages[0].R, p.stages[0].Q), robot, (R, Q))
        return float(sp.solve(problem, dense=False).value)

    Q = np.asarray(robot.stages[0].Q) + np.eye(4)
    lower = np.tril(np.ones_like(Q), -1)
    asymmetric = value(np.array([[1.0, 0.5], [0.0, 1.0]]), Q + 0.2 * lower)
    symmetric = value(np.array([[1.0, 0.25], [0.25, 1.0]]), Q + 0.1 * (lower + lower.T))
    assert asymmetric == pytest.approx(symmetric, rel=1e-13)


# (not in the strict step: there its type checker refuses these kinds first)
@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(max_steps=-3), r"`max_steps` must be a positive integer or None; got -3 \(int\)"),
        (dict(max_steps=0), r"`max_steps` must be a positive integer or None; got 0"),
        (dict(max_steps=4096.0), r"`max_steps` must be a positive integer or None; got 4096.0 \(float\)"),
        (dict(max_steps=True), r"`max_steps` must be a positive integer .*got True \(bool\)"),
        (dict(dt0="a"), r"`dt0` must be None or a nonzero finite real number .*got 'a' \(str\)"),
        (dict(dt0=0.0), r"`dt0` must be None or a nonzero finite real number"),
        (dict(dt0=np.nan), r"`dt0` must be .*got nan"),
        (dict(dt0=np.ones(2)), r"`dt0` must be .*\(ndarray\)"),
        (dict(dense="yes"), r"`dense` must be True or False; got 'yes' \(str\)"),
        (dict(throw=1), r"`throw` must be True or False; got 1 \(int\)"),
        (dict(solver="dopri8"), r"`solver` must be a diffrax Solver, e.g. `diffrax.Dopri8\(\)`; got 'dopri8'"),
        (dict(stepsize_controller=1e-12), r"`stepsize_controller` must be a diffrax StepSizeController"),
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


def test_objective_arguments_are_checked(robot_plan):
    import jax

    plan, mom = robot_plan
    c, C = np.eye(4)[0], np.eye(4)[:2]
    for call, match in [
        # an index past the last waypoint was clamped by JAX: the last waypoint's value
        (lambda: sp.output_mean_and_variance(mom, 99, c), r"`k` must be a waypoint index in 0..2; got 99"),
        (lambda: sp.output_mean_and_variance(mom, -1, c), r"`k` must be a waypoint index in 0..2; got -1"),
        (lambda: sp.output_mean_and_variance(mom, 1.0, c), r"`k` must be a waypoint index .*got 1.0"),
        (lambda: sp.output_mean_and_variance(mom, 1, np.ones(3)), r"`c` must have shape \(4,\); got \(3,\)"),
        (lambda: sp.position_spread(mom, 1, np.ones(4)), r"`C` must have shape \(p, 4\); got \(4,\)"),
        (lambda: sp.ball_exit_bound(mom, 1, C, np.ones(3), 1.0), r"`centre` must have shape \(2,\)"),
        (lambda: sp.ball_exit_bound(mom, 1, C, np.zeros(2), 0.0), r"`radius` must be a positive, finite number; got 0.0"),
        (lambda: sp.gaussian_tail(mom, 1, c, np.nan), r"`level` must be finite; got nan"),
        (lambda: sp.cantelli_tail(mom, 1, c, np.ones(3)), r"`level` must be a scalar; got shape \(3,\)"),
        (lambda: sp.expected_energy(plan), r"`mom` must be the Moments from `sp.moments\(plan\)`; got Plan"),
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
    with pytest.raises(ValueError, match=r"`ts` must be non-decreasing times within \[t0, t_N\] = \[0.0, 6.0\]; got \[nan\]"):
        sp.moments(plan, [np.nan])
    for bad in (None, "abc", True):
        with pytest.raises(ValueError, match=r"`cutoff` must be in \(0, 0.5\); got "):
            sp.Replanning(bad)
    # traced, an unsorted grid reached diffrax ("saveat.ts must be increasing"), and a
    # cutoff outside (0, 0.5) ran into max_steps
    with pytest.raises(Exception, match=r"`ts` must be non-decreasing times within \[t0, t_N\]"):
        jax.block_until_ready(jax.jit(lambda ts: sp.moments(plan, ts).ts_mean)(jnp.array([2.0, 1.0, 5.0])))
    # (the moments read the cutoff through `checked_cutoff`: checked here alone, which
    # compiles a tiny program instead of the re-planning moments)
    with pytest.raises(Exception, match=r"`cutoff` must be in \(0, 0.5\)"):
        jax.block_until_ready(jax.jit(lambda c: sp.Replanning(c).checked_cutoff())(5.0))
    assert float(jax.jit(lambda c: sp.Replanning(c).checked_cutoff())(0.25)) == 0.25


def test_file_paths_and_path_functionals_are_checked(robot_plan):
    import jax

    plan, _ = robot_plan
    for call, match in [
        # pathlib's own TypeError ("expected str, bytes or os.PathLike object") before
        (lambda: sp.load_problem(None), r"`path` must be the Problem file's path .*got None"),
        (lambda: sp.read_route_file(5), r"`path` must be the Route file's path .*got 5"),
        # accepted, then "'int' object is not callable" inside the run
        (lambda: sp.Terminal(5), r"`Terminal\(fn\)` needs a function .*got 5 \(int\)"),
        (
            lambda: sp.monte_carlo(
                plan, jax.random.key(0), n_paths=8, dt=0.5, functionals={1: sp.Terminal(lambda t, x: x[0])}
            ),
            r"`functionals` must be keyed by non-empty names \(str\); got the key 1",
        ),
    ]:
        with pytest.raises(ValueError, match=match):
            call()


def test_half_precision_is_refused_naming_the_argument_and_the_dtypes():
    """float16 (or bfloat16) is refused where it comes in, not by numpy's linear
    algebra later; a problem turned float16 since is refused by the solve."""
    import jax

    half = np.float16
    with pytest.raises(ValueError, match=r"`A` must be float32 or float64 .*got float16"):
        sp.Stage(1.0, np.zeros((2, 2), half), B2)
    with pytest.raises(ValueError, match=r"`x0` must be float32 or float64 .*got float16"):
        sp.Problem(np.zeros(2, half), 0.0, stage())
    with pytest.raises(ValueError, match=r"`C` must be float32 or float64 .*got bfloat16"):
        sp.Constraint(jax.numpy.ones((1, 2), jax.numpy.bfloat16), [1.0])
    problem16 = jax.tree_util.tree_map(lambda a: a.astype(half), _uncontrollable_problem())
    with pytest.raises(ValueError, match=r"The problem's arrays must be float32 or float64 .*got float16"):
        sp.solve(problem16)


def test_a_shape_changed_with_tree_at_is_named_by_the_solve():
    """Shapes are concrete under `jax.jit` too: the same error there, naming the field."""
    import jax
    import jax.numpy as jnp

    problem = _uncontrollable_problem()
    at = eqx.tree_at
    bad = {
        r"`problem.stages\[0\].A` must have shape \(2, 2\) to match `problem.x0` \(2,\); got \(3, 3\)": at(
            lambda q: q.stages[0].A, problem, jnp.zeros((3, 3))
        ),
        r"`problem.stages\[1\].R` must have shape \(1, 1\) to match `problem.stages\[1\].B` \(2, 1\); got \(2, 2\)": at(
            lambda q: q.stages[1].R, problem, jnp.eye(2)
        ),
        r"`problem.stages\[0\].constraint.alpha` must have shape \(1,\) to match `problem.stages\[0\].constraint.C` \(1, 2\); got \(2,\)": at(
            lambda q: q.stages[0].constraint.alpha, problem, jnp.ones(2)
        ),
        r"`problem.stages\[1\].G` has d = 1, `problem.stages\[1\].H` has d = 3": at(
            lambda q: q.stages[1].H, problem, jnp.zeros((1, 2, 3)), is_leaf=lambda x: x is None
        ),
    }
    for match, q in bad.items():
        with pytest.raises(ValueError, match=match):
            sp.solve(q)
        with pytest.raises(ValueError, match=match):
            jax.jit(lambda q: sp.solve(q, dense=False).value)(q)


def test_noise_dimensions_that_differ_name_both_fields(tmp_path):
    """Neither `G` nor `H` is blamed alone: both are named with their d."""
    both = r"noise dimension d .*: `G` has d = 2, `H` has d = 3\."
    with pytest.raises(ValueError, match=both):
        stage(G=np.zeros((2, 2, 2)), H=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match=r"`G` has d = 2, `G0` has d = 1\."):
        stage(G=np.zeros((2, 2, 2)), G0=np.zeros((2, 1)))
    data = _with(["dynamics", "G"], np.zeros((2, 2, 2)).tolist())
    data["stages"][0]["dynamics"] = {"H": np.zeros((1, 2, 3)).tolist()}
    with pytest.raises(ValueError, match=r"stages\[0\]: The noise fields .*`dynamics.G` has d = 2, `stages\[0\].dynamics.H` has d = 3"):
        sp.load_problem(_write(tmp_path, data))


def test_a_penalty_whose_constraint_was_removed_is_named(robot):
    """Stage 2's `Penalty(w)` follows its constraint: with the constraint removed by
    `eqx.tree_at`, the solve names both fields instead of failing on None."""
    q = eqx.tree_at(lambda p: p.stages[1].constraint, robot, None)
    with pytest.raises(ValueError, match=r"`problem.stages\[1\].penalty` follows the stage's constraint .* but `problem.stages\[1\].constraint` is None"):
        sp.solve(q, dense=False)

