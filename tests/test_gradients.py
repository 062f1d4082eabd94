"""Gradients through the value, the moments and Monte Carlo, against finite differences."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_problem

import stochplan_jax as sp


def _value(problem, adjoint=dfx.RecursiveCheckpointAdjoint()):
    # throw=False: finite differences step just outside the valid set (Q = 0 perturbed
    # below condition (2.3), a weight of 0 minus h), which solve reports in `result`
    return sp.solve(problem, adjoint=adjoint, dense=False, throw=False).value


def _leaf_directions(problem, seed, skip=()):
    """One random direction per array leaf, scaled to the leaf: (paths, directions)."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(problem)
    paths, directions = [], []
    for i, (path, leaf) in enumerate(leaves):
        name = jax.tree_util.keystr(path)
        if not eqx.is_inexact_array(leaf) or any(name.endswith(k) for k in skip):
            continue
        v = [jnp.zeros_like(x) for _, x in leaves]
        scale = max(1.0, float(jnp.max(jnp.abs(leaf)))) if leaf.size else 1.0
        v[i] = jnp.asarray(scale * rng.standard_normal(leaf.shape) / np.sqrt(max(leaf.size, 1)))
        paths.append(jax.tree_util.keystr(path))
        directions.append(jax.tree_util.tree_unflatten(treedef, v))
    return paths, directions


def _check_every_leaf(problem, grads, value, seed=0, h=1e-4, rtol=1e-5, skip=()):
    """Directional derivative g.v against central differences, one direction per leaf.

    All 2L perturbed problems are solved by one vmapped call. The error is measured
    relative to |g_leaf| |v| (the largest a directional derivative in that leaf can be),
    with a floor for leaves whose gradient vanishes (FD noise: solver error / h).
    """
    paths, directions = _leaf_directions(problem, seed, skip)
    arrays = lambda t: eqx.filter(t, eqx.is_inexact_array)  # noqa: E731
    shifted = [
        jax.tree_util.tree_map(lambda x, v: x + s * h * v, arrays(problem), arrays(d))  # noqa: B023
        for d in directions
        for s in (1.0, -1.0)
    ]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *shifted)
    static = eqx.filter(problem, eqx.is_inexact_array, inverse=True)
    values = eqx.filter_vmap(lambda b: value(eqx.combine(b, static)))(batch)
    fd = (values[0::2] - values[1::2]) / (2 * h)
    floor = 1e-9 * max(1.0, float(jnp.max(jnp.abs(values)))) / h
    g_arrays, checked = arrays(grads), 0
    for path, d, f in zip(paths, directions, np.asarray(fd), strict=True):
        prods = jax.tree_util.tree_map(lambda g, v: jnp.sum(g * v), g_arrays, arrays(d))
        gv = float(sum(jax.tree_util.tree_leaves(prods)))
        norms = jax.tree_util.tree_map(
            lambda g, v: jnp.linalg.norm(g) * jnp.linalg.norm(v), g_arrays, arrays(d)
        )
        scale = float(sum(jax.tree_util.tree_leaves(norms)))
        assert abs(gv - f) <= rtol * max(scale, abs(f)) + floor, (path, gv, f, scale)
        checked += 1
    return checked


def test_value_gradient_every_leaf_of_the_robot(robot):
    """Every leaf (x0, t0, each t_k, A, B, G, Q, S, R, q, r, rho, C, alpha, w, beta;
    stage 2's penalty follows its constraint, so it has no C and beta of its own)."""
    grads = jax.jit(jax.grad(_value))(robot)
    n_leaves = _check_every_leaf(robot, grads, _value)
    # x0, t0, and per stage t1, 9 coefficients, C, alpha, w (and stage 1's own C, beta)
    assert n_leaves == 2 + 15 + 13
    assert float(grads.stages[0].t1) != 0.0 and float(grads.t0) != 0.0


@pytest.mark.extended
def test_value_gradient_every_leaf_of_a_random_problem():
    """Three stages with 2, 0 and 1 constrained outputs, cross terms, per-stage dynamics;
    the constrained stages' penalties follow their constraints (no C, beta of their own)."""
    problem = random_problem(3, n=3, m=2, d=2, n_stages=3, constraint_ranks=[2, 0, 1])
    assert [s.penalty.follows_constraint for s in problem.stages] == [True, False, True]
    grads = jax.jit(jax.grad(_value))(problem)
    assert _check_every_leaf(problem, grads, _value, seed=3) == 2 + 3 * 13 + 2 * 2 - 2 * 2


@pytest.mark.extended
def test_two_adjoints_and_forward_mode_agree(robot):
    """Reverse through the steps, the continuous adjoint, and forward mode: one gradient."""
    recursive = jax.jit(jax.grad(_value))(robot)
    backsolve = jax.jit(jax.grad(lambda p: _value(p, dfx.BacksolveAdjoint())))(robot)
    for a, b in zip(
        jax.tree_util.tree_leaves(recursive), jax.tree_util.tree_leaves(backsolve), strict=True
    ):
        np.testing.assert_allclose(
            b, a, rtol=1e-7, atol=1e-9 * max(1.0, float(jnp.max(jnp.abs(a))))
        )

    with pytest.raises(
        ValueError, match=r"`adjoint=BacksolveAdjoint\(\)` cannot differentiate a dense"
    ):
        sp.solve(robot, adjoint=dfx.BacksolveAdjoint())

    def of_times(t):  # forward mode needs ForwardMode: a while loop has no transpose
        p = eqx.tree_at(lambda p: (p.stages[0].t1, p.stages[1].t1), robot, (t[0], t[1]))
        return _value(p, dfx.ForwardMode())

    jac = jax.jacfwd(of_times)(jnp.array([3.0, 6.0]))
    np.testing.assert_allclose(jac, [recursive.stages[0].t1, recursive.stages[1].t1], rtol=1e-9)


def test_scanned_run_gradient_every_leaf():
    """The investment (rescaled to P0 = 1) sweeps its three identical stages with one scan.

    Its Q = 0, S = 0 lie on the boundary of convexity: a step -h v leaves the problem
    class (the Riccati solution escapes), so those two are checked on the other problems.
    """
    problem = sp.examples.investment(P0=1.0, weight=0.5)
    grads = jax.jit(jax.grad(_value))(problem)
    n = _check_every_leaf(problem, grads, _value, seed=1, skip=(".Q", ".S"))
    assert n == 2 + 3 * 11  # its penalties follow the constraints: no C, beta of their own
    assert all(float(s.t1) != 0.0 for s in grads.stages)


@pytest.mark.extended
def test_vmap_of_grad_equals_grad_of_vmap(robot):
    ws = jnp.array([0.5, 7.0, 30.0])
    where = lambda p: p.stages[0].penalty.weight  # noqa: E731
    value = lambda w: _value(eqx.tree_at(where, robot, w))  # noqa: E731
    per_problem = jax.jit(jax.vmap(jax.grad(value)))(ws)
    of_sum = jax.jit(jax.grad(lambda ws: jnp.sum(jax.vmap(value)(ws))))(ws)
    np.testing.assert_allclose(per_problem, of_sum, rtol=1e-12)
    fd = [(value(w + 1e-4) - value(w - 1e-4)) / 2e-4 for w in ws]
    np.testing.assert_allclose(per_problem, fd, rtol=1e-6)


@pytest.mark.extended
def test_gradients_at_the_boundaries(robot):
    """A weight of exactly 0 and a stage without a constraint: finite, and = FD."""
    zero = eqx.tree_at(lambda p: p.stages[0].penalty.weight, robot, jnp.array(0.0))
    free = sp.Problem(
        robot.x0,
        robot.t0,
        (eqx.tree_at(lambda s: s.constraint, robot.stages[0], None), robot.stages[1]),
    )

    def of_weight(problem, w):
        return _value(eqx.tree_at(lambda p: p.stages[0].penalty.weight, problem, w))

    for problem in (zero, free):
        w = problem.stages[0].penalty.weight
        g = jax.jit(jax.grad(of_weight, argnums=1))(problem, w)
        fd = (of_weight(problem, w + 1e-4) - of_weight(problem, w - 1e-4)) / 2e-4
        assert np.isfinite(float(g))
        assert float(g) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.strict
def test_moment_objectives_gradients_against_finite_differences(robot):
    """Each objective's gradient with respect to the moments it reads, against FD.

    The chain through `moments` into the problem's leaves is checked by the tuning tests
    (the spread's gradient in w_2) and by `test_structure` (a variance in w_1).
    """
    mom = sp.moments(sp.solve(robot))
    position = jnp.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    c = jnp.array([1.0, 0.3, 0, 0])
    objectives = [
        lambda m: sp.position_spread(m, 2, position),
        lambda m: sp.expected_energy(m),
        lambda m: sp.gaussian_tail(m, 1, c, -0.5),
        lambda m: sp.cantelli_tail(m, 1, c, -0.5),
        lambda m: sp.cantelli_tail(m, 1, c, -5.0),  # level below the mean: the bound is 1
        lambda m: sp.ball_exit_bound(m, 1, position, jnp.array([-1.0, 1.0]), 1.5),
    ]
    rng = np.random.default_rng(0)
    where = lambda m: (m.mean, m.cov, m.energy)  # noqa: E731
    h = 1e-6
    for f in objectives:
        g = where(eqx.filter_grad(f)(mom))
        v = [jnp.asarray(rng.standard_normal(x.shape)) for x in where(mom)]
        v[1] = v[1] + jnp.swapaxes(v[1], -1, -2)  # covariances stay symmetric
        moved = [
            eqx.tree_at(where, mom, tuple(x + s * h * d for x, d in zip(where(mom), v, strict=True)))
            for s in (1.0, -1.0)
        ]
        fd = (f(moved[0]) - f(moved[1])) / (2 * h)
        gv = sum(float(jnp.sum(a * d)) for a, d in zip(g, v, strict=True))
        assert gv == pytest.approx(float(fd), rel=1e-6, abs=1e-9)


def test_tail_surrogates_against_monte_carlo_and_scipy(robot):
    """Cantelli bounds the MC probability; the Gaussian surrogate is scipy's normal tail."""
    from scipy.stats import norm

    plan = sp.solve(robot)
    mom = sp.moments(plan)
    c, level = jnp.array([1.0, 0, 0, 0]), -0.3
    mu, var = sp.output_mean_and_variance(mom, 1, c)
    assert float(sp.gaussian_tail(mom, 1, c, level)) == pytest.approx(
        norm.sf(level, float(mu), np.sqrt(float(var))), rel=1e-12
    )
    mc = sp.monte_carlo(
        plan,
        jax.random.key(3),
        n_paths=4096,
        dt=0.01,
        functionals={
            "above": sp.Event(lambda t, x: jnp.where(jnp.abs(t - 3.0) < 0.005, x[0] - level, -1.0))
        },
    )
    p, se = (float(v) for v in mc.functionals["above"])
    assert p <= float(sp.cantelli_tail(mom, 1, c, level)) + 4 * se
    assert float(sp.cantelli_tail(mom, 1, c, -50.0)) == 1.0


@pytest.mark.extended
def test_monte_carlo_gradient_through_the_solve(robot):
    """d/dw of an MC estimate, policy re-solved: common random numbers make it = FD."""
    key = jax.random.key(5)

    def mc_var(w):
        p = eqx.tree_at(lambda p: p.stages[1].penalty.weight, robot, w)
        mc = sp.monte_carlo(sp.solve(p), key, n_paths=512, dt=0.1)
        return mc.cov[2][0, 0] + mc.cost_mean

    w, h = jnp.array(1.0), 1e-5
    g = jax.grad(mc_var)(w)
    fd = (mc_var(w + h) - mc_var(w - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)


def test_default_adjoint_checkpoints_every_step_where_it_fits():
    """One checkpoint per step (no online schedule in the backward pass) for the default
    adjoint while max_steps checkpoints fit in the budget; everything else as given."""
    from stochplan_jax._ode_options import STEP_CHECKPOINT_BYTES, ODEOptions, step_checkpointed

    def decided(options, state_size, solves):
        return step_checkpointed(options.adjoint, options.max_steps, state_size, solves, 8)

    default = ODEOptions()
    small = decided(default, 97, 2)  # the robot's sweep, at most
    assert type(small) is dfx.RecursiveCheckpointAdjoint
    assert small.checkpoints == default.max_steps == 4096
    # n = 50 with two stages: 4096 steps of a 51 x 51 state would take about 700 MB
    assert decided(default, 51 * 51 + 2 * 51 + 6, 2) is default.adjoint
    # at the budget's edge: (4 * size * 8 + 128) bytes per step and solve
    edge = (STEP_CHECKPOINT_BYTES // 4096 - 128) // 32
    assert decided(default, edge, 1).checkpoints == 4096
    assert decided(default, edge + 1, 1) is default.adjoint
    assert decided(ODEOptions(max_steps=256), 97, 2).checkpoints == 256
    for given in (
        ODEOptions(adjoint=dfx.RecursiveCheckpointAdjoint(checkpoints=7)),
        ODEOptions(adjoint=dfx.BacksolveAdjoint()),
        ODEOptions(adjoint=dfx.DirectAdjoint()),
        ODEOptions(max_steps=None),
    ):
        assert decided(given, 97, 2) is given.adjoint
