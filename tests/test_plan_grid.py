"""The plan saved on a grid of times (`solve(problem, ts=...)`, `Plan.on_grid`): the same
values and gains as the dense plan, no dense buffer under `jit`, and a solve inside
`jax.lax.while_loop` whose loop carries arrays."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp

jax.config.update("jax_enable_x64", True)

ROBOT = sp.examples.robot()
# 41 times on [0, 6]: the waypoint t = 3 is one of them (stage 1 holds it)
TS = jnp.linspace(0.0, 6.0, 41)


@pytest.mark.parametrize(
    "formulation", ["stagewise", pytest.param("precommitted", marks=pytest.mark.extended)]
)
def test_the_grid_holds_the_dense_plans_values_and_gains(formulation):
    dense = sp.solve(ROBOT, formulation=formulation)
    plan = sp.solve(ROBOT, dense=False, ts=TS, formulation=formulation)
    assert plan.stages[0].riccati is None  # nothing dense was kept
    grid = plan.on_grid()
    np.testing.assert_array_equal(grid.stage, (np.asarray(TS) >= 3.0).astype(int))
    assert grid.K.shape == (41, 2, 5) and grid.L.shape[:2] == (41, 2)
    # the values at each stage's start are the sweep's own end values (no interpolation)
    for i, k in ((0, 0), (20, 1)):
        np.testing.assert_allclose(grid.Phat[i], plan.stages[k].Phat0, rtol=1e-13, atol=1e-12)
    x = jnp.array([-4.0, 0.5, 1.5, -0.2])
    lam0 = dense.multiplier(0, ROBOT.x0)
    for i in (0, 7, 19, 20, 33, 40):
        t, k = TS[i], int(grid.stage[i])
        K, L = dense.gains(k, t)
        np.testing.assert_allclose(grid.K[i], K, rtol=1e-10, atol=1e-10)
        p = L.shape[1]
        assert int(grid.width[i]) == p
        np.testing.assert_allclose(grid.L[i][:, :p], L, rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(grid.L[i][:, p:], 0.0)  # zero-padded columns
        np.testing.assert_allclose(grid.Phat[i], dense.stages[k].Phat(t), rtol=1e-10, atol=1e-9)
        if k == 0 or formulation == "precommitted":
            lam = lam0[:p]
        else:
            lam = dense.multiplier(1, x)
        np.testing.assert_allclose(
            grid.control(i, x, lam), dense.control(k, t, x, lam), rtol=1e-10, atol=1e-10
        )
    with pytest.raises(ValueError, match=r"`lam` must be the multiplier held at ts\[0\]"):
        grid.control(0, x, jnp.zeros(3))


def test_a_grid_under_jit_holds_no_dense_buffer():
    plan = sp.solve(ROBOT, dense=False, ts=TS)
    compiled = jax.jit(lambda p: sp.solve(p, dense=False, ts=TS)).lower(ROBOT).compile()
    # one stage's dense buffer of `max_steps` steps would hold at least one state of
    # (n + 1)^2 = 25 entries per step; the whole jitted plan is far below it
    one_buffer = 4096 * 25 * 8
    assert compiled.memory_analysis().output_size_in_bytes < one_buffer / 10
    traced = compiled(ROBOT).on_grid()
    np.testing.assert_allclose(traced.K, plan.on_grid().K, rtol=1e-13, atol=1e-13)


@pytest.mark.extended
def test_a_solve_inside_a_while_loop_carries_arrays():
    # bisection on the first waypoint's weight for the value to reach a level: the loop
    # carries arrays; each step builds the problem from them and solves it
    level = 0.5 * (sp.solve(ROBOT, dense=False).value + sp.solve(_weighted(30.0), dense=False).value)

    def body(carry):
        i, lo, hi = carry
        mid = 0.5 * (lo + hi)
        value = sp.solve(_weighted(mid), dense=False, ts=TS).value
        below = value < level
        return i + 1, jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    i, lo, hi = jax.lax.while_loop(
        lambda c: (c[0] < 40) & (c[2] - c[1] > 1e-9), body, (0, jnp.array(7.0), jnp.array(30.0))
    )
    assert int(i) < 40
    found = sp.solve(_weighted(float(0.5 * (lo + hi))), dense=False).value
    np.testing.assert_allclose(found, level, rtol=1e-8)


def test_a_grid_outside_the_problems_times_is_refused():
    with pytest.raises(ValueError, match=r"`ts` must be non-decreasing times within \[t0, t_N\]"):
        sp.solve(ROBOT, dense=False, ts=jnp.array([0.0, 7.0]))
    with pytest.raises(ValueError, match="`ts` must be a 1-D array"):
        sp.solve(ROBOT, dense=False, ts=jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="solved without a grid"):
        sp.solve(ROBOT, dense=False).on_grid()


def _weighted(w1):
    """The robot with the first waypoint's penalty weight `w1` (an array or a float)."""
    return eqx.tree_at(lambda p: p.stages[0].penalty.weight, ROBOT, jnp.asarray(w1, float))
