"""Bad input to the problem: `Stage`, `Constraint`, `Penalty` and `Problem` refuse it when
they are built, naming the argument, the expectation and what came; `solve` refuses the
same of a problem edited since with `eqx.tree_at` (eagerly, and at run time under
`jax.jit`, `jax.vmap` and `jax.grad`), and a problem or plan of the wrong kind."""

import equinox as eqx
import numpy as np
import pytest
from helpers import A2, B2, _uncontrollable_problem, stage

import stochplan_jax as sp

# -- the constructors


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
        (
            dict(R=[[0.0]]),
            r"`R` must be positive definite \(every control must cost: u\^T R u > 0 for u != 0\)",
        ),
        (dict(R=[[-1.0]]), r"`R` must be positive definite"),
        (dict(Q=-np.eye(2)), r"`\[\[Q, S\], \[S\^T, R\]\]` must be positive semidefinite"),
        (
            dict(Q=np.eye(2), S=[[3.0], [0.0]]),
            r"must be positive semidefinite \(condition \(2.3\)\)",
        ),
        (dict(Q=[[1.0, 2.0], [0.0, 1.0]]), r"`Q` must be symmetric"),
        (dict(A="ab"), r"`A` must be an array of real numbers"),
        (
            dict(constraint=sp.Constraint(np.eye(3), np.zeros(3))),
            r"`constraint.C` must have shape \(p, n\) = \(3, 2\)",
        ),
        (dict(penalty=sp.Penalty(1.0)), r"`penalty` has no `C` and the stage has no constraint"),
        (
            dict(H=np.zeros((1, 2, 1))),
            r"`R` must be given with `H` \(control-dependent noise\).*np.zeros\(\(1, 1\)\)",
        ),
        (
            dict(penalty=sp.Penalty(1.0, np.eye(3))),
            r"`penalty.C` must have shape \(p, n\) = \(3, 2\)",
        ),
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
        (
            ([[1.0, 0.0]], [1.0, 2.0]),
            r"`alpha` must have shape \(1,\) to match `C` \(1, 2\); got \(2,\)",
        ),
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
        (
            dict(weight=[1.0, 2.0]),
            r"`weight` must be a scalar or a square \(p, p\) matrix; got shape \(2,\)",
        ),
        (
            dict(weight=[[1.0, 0.0], [0.0, -1.0]], C=np.eye(2)),
            r"`weight` must be a symmetric positive semidefinite matrix",
        ),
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
    with pytest.raises(
        ValueError,
        match=r"strictly increasing: `stages\[1\].t1` = 1.0 must be > `stages\[0\].t1` = 2.0",
    ):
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
    with pytest.raises(
        ValueError, match=r"`stages\[1\]` has state dimension 3; every stage must have n = 2"
    ):
        sp.Problem([0.0, 0.0], 0.0, (s1, s3))


def test_a_coefficient_of_the_state_is_refused_as_time_only():
    B = np.array([[1.0], [0.0]])
    with pytest.raises(
        ValueError, match=r"`A` must be an array or a function of time alone"
    ) as info:
        sp.Stage(1.0, lambda t, x: A2 * x[0], B)
    assert "nonlinear" in str(info.value) and "missing 1 required positional argument" in str(
        info.value
    )


@pytest.mark.strict
def test_convexity_is_checked_when_cost_depends_on_time():
    with pytest.raises(
        ValueError, match=r"`R` must be positive definite.*at t1 = 1.0; Q depends on time"
    ):
        stage(Q=lambda t: t * np.eye(2), R=[[0.0]])
    with pytest.raises(ValueError, match=r"`R` must be positive definite.*R depends on time"):
        stage(R=lambda t: -np.eye(1) * (1.0 + t))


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
    with pytest.raises(
        ValueError, match=r"The problem's arrays must be float32 or float64 .*got float16"
    ):
        sp.solve(problem16)


# -- a problem edited with `eqx.tree_at`: checked by the solve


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
    """Never a plausible number from values eager construction would refuse."""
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


def test_a_penalty_whose_constraint_was_removed_is_named(robot):
    """Stage 2's `Penalty(w)` follows its constraint: with the constraint removed by
    `eqx.tree_at`, the solve names both fields instead of failing on None."""
    q = eqx.tree_at(lambda p: p.stages[1].constraint, robot, None)
    with pytest.raises(
        ValueError,
        match=r"`problem.stages\[1\].penalty` follows the stage's constraint .* but `problem.stages\[1\].constraint` is None",
    ):
        sp.solve(q, dense=False)
