"""The sweep's failures: a singular Gramian, a value beyond what float64 carries and a stiff
stage are named with their stage and their cause (raised, eagerly as the library's
`SolveError`, or returned as a result code with `throw=False`); what is no failure
(badly scaled constraint rows, the same problem in other units) solves."""

import equinox as eqx
import jax
import numpy as np
import pytest
from helpers import _uncontrollable_problem, _with_values

import stochplan_jax as sp

# -- a singular Gramian


def test_singular_gramian_raises_inside_jit_naming_the_stage():
    with pytest.raises(
        eqx.EquinoxRuntimeError,
        match=r"stages\[1\]: the Gramian W\(t_k\) of this stage's constraint is singular",
    ):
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


@pytest.mark.strict
def test_singular_gramian_result_code_with_throw_false():
    plan = sp.solve(_uncontrollable_problem(), throw=False)
    assert plan.result == sp.RESULTS.singular_gramian
    assert plan.stages[1].result == sp.RESULTS.singular_gramian
    assert plan.stages[0].result != sp.RESULTS.successful  # inherits non-finite values
    good = sp.solve(sp.examples.robot(), throw=False)
    assert good.result == sp.RESULTS.successful


def test_singular_gramian_inside_a_scanned_run_names_its_stage():
    # four identical stages (one lax.scan); only stage 2's constraint is unreachable,
    # because the second state is driven only on the other stages
    B_on, B_off = np.array([[1.0], [1.0]]), np.array([[1.0], [0.0]])
    A = np.array([[0.0, 0.0], [0.0, 0.0]])
    stages = tuple(
        sp.Stage(
            k + 1.0,
            A,
            B_off if k == 2 else B_on,
            constraint=sp.Constraint([[0.0, 1.0]] if k == 2 else [[1.0, 0.5]], [0.3]),
        )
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


# -- values beyond what float64 carries


def test_an_overflow_is_never_a_success(robot, robot_plan):
    """A value, multiplier or gain that overflows has its own code and message: raised
    with throw=True (eagerly the library's SolveError), returned with throw=False, also
    under jit; `moments` refuses such a plan with that cause."""
    import jax.numpy as jnp

    far = _with_values(robot, lambda q: q.stages[0].constraint.alpha, jnp.array([1e200]))
    with pytest.raises(
        sp.SolveError,
        match=r"stages\[0\]: the sweep produced an infinite or NaN value.*beyond what float64 can carry",
    ):
        sp.solve(far)
    plan = sp.solve(far, throw=False)
    assert plan.result == sp.RESULTS.non_finite and not np.isfinite(float(plan.value))
    with pytest.raises(
        ValueError,
        match=r"`plan` did not solve, so its policy has no moments: A value, gain, multiplier or moment came out infinite",
    ):
        sp.moments(plan)
    big = _with_values(robot, lambda q: q.x0, jnp.array([1e160, 0.0, 1.0, 0.0]))
    with pytest.raises(
        sp.SolveError, match=r"the value J_0\(x0\).*`x0` is beyond what float64 can carry"
    ):
        sp.solve(big)
    value = jax.jit(lambda q: sp.solve(q, dense=False, throw=False))
    for bad in (far, big):
        assert value(bad).result == sp.RESULTS.non_finite
    assert value(robot).result == sp.RESULTS.successful


def test_an_overflow_or_a_stiff_stage_inside_the_ode_has_its_own_cause(robot, robot_plan):
    """Past an overflow inside a solve every step is rejected and diffrax ends in
    max_steps: the sweep and the moments report the overflow (`non_finite`) or, for a
    stage that stalls, a stiff equation (`stiff`), not "increase max_steps"."""
    import jax.numpy as jnp

    far = _with_values(robot, lambda q: q.stages[1].constraint.alpha, jnp.full(4, 1e200))
    assert sp.solve(far, throw=False).result == sp.RESULTS.non_finite
    with pytest.raises(
        sp.SolveError, match=r"stages\[1\]: the sweep produced an infinite or NaN value"
    ):
        sp.solve(far)
    # the control nearly free: the Riccati equation's rate is ~1e150, a stage stalls
    cheap = _with_values(
        robot, lambda q: [s.R for s in q.stages], [s.R * 1e-150 for s in robot.stages]
    )
    assert sp.solve(cheap, throw=False).result == sp.RESULTS.stiff
    with pytest.raises(sp.SolveError, match=r"too stiff for the solver.*control nearly free"):
        sp.solve(cheap)
    # a finite plan (value ~6e300) whose moments overflow inside their ODE
    weak = _with_values(
        robot, lambda q: [s.B for s in q.stages], [np.asarray(s.B) * 1e-150 for s in robot.stages]
    )
    plan = sp.solve(weak)
    assert plan.result == sp.RESULTS.successful and np.isfinite(float(plan.value))
    assert sp.moments(plan, throw=False).result == sp.RESULTS.non_finite
    with pytest.raises(sp.SolveError, match=r"came out infinite or NaN"):
        sp.moments(plan)
    # and its Monte Carlo, whose cost variance overflows, names that estimate
    with pytest.raises(
        sp.SolveError,
        match=r"monte_carlo: the cost's variance and standard error came out infinite or NaN.*beyond what float64",
    ):
        sp.monte_carlo(plan, jax.random.key(1), n_paths=8192, dt=0.01)


def _rescaled(problem, field: str, s: float):
    """The same problem in other units: the control u = v / s (B -> s B, R -> s^2 R,
    S -> s S, r -> s r), or the constraint rows scaled by s (with a penalty that
    follows the constraint weighted by 1 / s^2)."""
    import equinox as eqx

    out = problem
    for k, st in enumerate(problem.stages):
        if field == "B":
            pick = lambda q, k=k: (q.stages[k].B, q.stages[k].R, q.stages[k].S, q.stages[k].r)  # noqa: E731
            # in numpy: XLA flushes a subnormal product (R * 1e-320) to zero
            values = tuple(
                np.asarray(x) * c for x, c in ((st.B, s), (st.R, s**2), (st.S, s), (st.r, s))
            )
            out = eqx.tree_at(pick, out, values)
        elif st.constraint is not None:
            pick = lambda q, k=k: (q.stages[k].constraint.C, q.stages[k].constraint.alpha)  # noqa: E731
            out = eqx.tree_at(pick, out, (st.constraint.C * s, st.constraint.alpha * s))
            if st.penalty is not None and st.penalty.follows_constraint:
                out = eqx.tree_at(
                    lambda q, k=k: q.stages[k].penalty.weight, out, st.penalty.weight / s**2
                )
    return out


def test_the_scale_of_the_control_or_of_a_constraint_changes_nothing(robot, robot_plan):
    """The same problem in other units has the same value and moments, in both
    directions (constraint rows are scaled inside the sweep; the sweep's state does not
    depend on the control's units); a scale beyond float64 is refused, naming `R`."""
    plan, exact = robot_plan
    import jax.numpy as jnp

    from stochplan_jax._sweep import row_scale

    # the scale is a power of two from each row's largest entry: its 2-norm would under-
    # or overflow past 1e+-154
    for s in (1e-300, 1e-200, 1e-150, 1.0, 1e150, 1e200, 1e300):
        C = jnp.array([[s, 0.5 * s], [0.0, -3 * s]])
        D = row_scale(C)
        assert np.all(np.log2(np.asarray(D)) == np.round(np.log2(np.asarray(D))))
        largest = np.max(np.abs(np.asarray(C) * np.asarray(D)[:, None]), axis=1)
        assert np.all((1 <= largest) & (largest < 2)), (s, largest)
    for field in ("B", "C"):
        for s in (1e-150, 1e100):
            scaled = sp.solve(_rescaled(robot, field, s))
            where = f"{field} scaled by {s:g}"
            assert scaled.result == sp.RESULTS.successful, where
            assert float(scaled.value) == pytest.approx(float(plan.value), rel=1e-12), where
            m = sp.moments(scaled)
            assert float(m.expected_cost) == pytest.approx(float(exact.expected_cost), rel=1e-10), (
                where
            )
            np.testing.assert_allclose(m.mean, exact.mean, rtol=1e-10, atol=1e-9, err_msg=where)
            np.testing.assert_allclose(m.cov, exact.cov, rtol=1e-10, atol=1e-9, err_msg=where)
    with pytest.raises(
        ValueError,
        match=r"`stages\[0\].R` has a scale \(its largest entry\) that float64 cannot carry.*B -> s B, R -> s\^2 R",
    ):
        sp.solve(_rescaled(robot, "B", 1e-160))
    with pytest.raises(
        ValueError,
        match=r"`R` has the scale 1e-320 \(its largest entry\), which float64 cannot carry",
    ):
        sp.Stage(1.0, np.zeros((1, 1)), [[1e-160]], R=[[1e-320]])
