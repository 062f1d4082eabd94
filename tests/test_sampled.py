"""Coefficients sampled on a time grid: `Sampled`, against scipy and numpy."""

import jax
import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

import stochplan_jax as sp


def _grid(seed=0, k=7):
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.uniform(0.0, 3.0, k))
    return ts, rng.normal(size=(k, 2, 2))


def test_linear_and_cubic_interpolation_match_numpy_and_scipy():
    """Linear: numpy's interp per entry. Cubic: scipy's Hermite spline with the
    derivative at each knot the slope of the interval before it (the first: after it)."""
    ts, ys = _grid()
    tt = np.linspace(ts[0], ts[-1], 41)
    at = jax.jit(jax.vmap(lambda s, t: s(t), in_axes=(None, 0)))
    linear = np.asarray(at(sp.Sampled(ts, ys), tt))
    expect = np.stack([np.interp(tt, ts, ys[:, i, j]) for i in range(2) for j in range(2)], -1)
    np.testing.assert_allclose(linear, expect.reshape(-1, 2, 2), rtol=0, atol=1e-14)
    slopes = np.diff(ys, axis=0) / np.diff(ts)[:, None, None]
    spline = CubicHermiteSpline(ts, ys, np.concatenate([slopes[:1], slopes]), axis=0)
    np.testing.assert_allclose(np.asarray(at(sp.Sampled(ts, ys, "cubic"), tt)), spline(tt), atol=1e-13)


def test_the_knots_inside_an_interval_and_the_cover():
    ts, ys = _grid(k=5)
    s = sp.Sampled(ts, ys)
    inside = np.asarray(s.knots(ts[1], ts[3] + 1e-9))
    assert inside.tolist() == [ts[3] + 1e-9, ts[3] + 1e-9, ts[2], ts[3], ts[3] + 1e-9]
    assert bool(s.covers(ts[0], ts[-1])) and not bool(s.covers(ts[0] - 1e-9, ts[-1]))


def test_bad_grids_are_refused_naming_the_argument():
    ts, ys = _grid(k=4)
    with pytest.raises(ValueError, match=r"`interpolation` must be one of \('linear', 'cubic'\); got 'spline'"):
        sp.Sampled(ts, ys, "spline")
    with pytest.raises(ValueError, match=r"`ts` must be finite and strictly increasing; got \[0.0, 1.0, 1.0\]"):
        sp.Sampled([0.0, 1.0, 1.0], ys[:3])
    with pytest.raises(ValueError, match=r"`values` must have one entry per knot, shape \(4, \.\.\.\) for 4 knots; got shape \(3, 2, 2\)"):
        sp.Sampled(ts, ys[:3])
    with pytest.raises(ValueError, match=r"`ts` must be a 1-d array of at least 2 knots; got shape \(1,\)"):
        sp.Sampled(ts[:1], ys[:1])
    with pytest.raises(ValueError, match=r"`values` must be finite"):
        sp.Sampled(ts, np.where(ys > 1, np.nan, ys))


def _sampled_robot(robot):
    """The robot with a damping that varies in time, A(t) = A - a(t) on the velocities,
    sampled (linear, with kinks at the knots) and written by hand with `jnp.interp`."""
    import equinox as eqx
    import jax.numpy as jnp

    ts = np.linspace(0.0, 6.0, 13)
    a = 0.4 + 0.3 * np.sin(3.0 * ts)
    damp = np.zeros((13, 4, 4))
    damp[:, 1, 1] = damp[:, 3, 3] = -a
    A = np.asarray(robot.stages[0].A) + damp
    sampled = sp.Sampled(ts, A)
    columns = jnp.asarray(A).reshape(13, 16)

    def as_function(t):
        at = jax.vmap(lambda col: jnp.interp(t, jnp.asarray(ts), col), in_axes=1)
        return at(columns).reshape(4, 4)

    pick = lambda q: [s.A for s in q.stages]  # noqa: E731
    return eqx.tree_at(pick, robot, [sampled, sampled]), eqx.tree_at(pick, robot, [as_function] * 2), ts


def test_a_sampled_coefficient_solves_as_its_interpolant_and_steps_onto_its_knots(robot):
    """Against the same interpolant written with `jnp.interp` (no knots for the
    controller), at tight tolerances; the sampled stage's steps land on every knot."""
    import diffrax as dfx

    tight = dict(stepsize_controller=dfx.PIDController(rtol=1e-11, atol=1e-11))
    sampled, by_hand, ts = _sampled_robot(robot)
    plan, ref = sp.solve(sampled, **tight), sp.solve(by_hand, **tight)
    assert float(plan.value) == pytest.approx(float(ref.value), rel=1e-8)
    np.testing.assert_allclose(sp.moments(plan, **tight).cov, sp.moments(ref, **tight).cov, rtol=1e-7, atol=1e-9)
    for k, (sol, t0) in enumerate(zip(plan.stages, plan.problem.times[:-1], strict=True)):
        L = float(sol.t1 - sol.t0)
        steps = np.asarray(sol.riccati.interpolation.ts)
        steps = np.abs(steps[np.isfinite(steps)])  # a backward solve keeps -s
        inside = [(t - float(t0)) / L for t in ts if float(t0) < t < float(sol.t1)]
        assert inside and all(np.min(np.abs(steps - s)) < 1e-12 for s in inside), k


def test_a_sampled_coefficient_must_cover_its_stages(robot):
    import equinox as eqx

    short = sp.Sampled([0.0, 5.0], np.stack([np.asarray(robot.stages[0].A)] * 2))
    with pytest.raises(ValueError, match=r"`stages\[1\].A` is sampled on \[0.0, 5.0\], which does not cover the stage \[3.0, 6.0\]"):
        sp.Problem(robot.x0, robot.t0, [robot.stages[0], eqx.tree_at(lambda s: s.A, robot.stages[1], short)])


def test_one_function_of_time_leaves_the_constant_coefficients_formed_once(robot):
    """A time-varying `G` re-forms neither the inverse of a constant `R` nor the
    blocks of the other coefficients (the program of one evaluation has no LU); a
    time-varying `R` is inverted at each time."""
    import re

    import equinox as eqx

    from stochplan_jax._augmented import coefficient_source, coefficients

    stage = robot.stages[0]
    G, R = stage.G, stage.R
    lu = re.compile(r"\blu\b")
    noisy = eqx.tree_at(lambda s: s.G, stage, lambda t: G * (1.0 + t))
    program = str(jax.make_jaxpr(coefficient_source(noisy))(0.5))
    assert not lu.search(program) and "pad" not in program
    weighted = eqx.tree_at(lambda s: s.R, stage, lambda t: R * (1.0 + t))
    assert lu.search(str(jax.make_jaxpr(coefficient_source(weighted))(0.5)))
    # and the values are those of a whole evaluation
    for varying in (noisy, weighted):
        got, want = coefficient_source(varying)(0.7), coefficients(varying, 0.7)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)
