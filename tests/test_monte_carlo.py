"""The Monte Carlo engine against the exact moments, and its bookkeeping."""

import math
import warnings

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import identical_stages, random_problem
from test_contracts import PathByPath

import stochplan_jax as sp


def _within(mc_value, exact, stderr, n_se=4.0, floor=1e-12):
    mc_value, exact, stderr = (np.asarray(a, float) for a in (mc_value, exact, stderr))
    z = np.abs(mc_value - exact) / np.maximum(stderr, floor)
    assert np.all((z <= n_se) | (np.abs(mc_value - exact) <= floor)), z


def _agrees_with_moments(mc, plan, mom, n_se=4.0):
    _within(mc.cost_mean, plan.value, mc.cost_stderr, n_se)
    _within(mc.mean, mom.mean, mc.mean_stderr, n_se)
    var = np.diagonal(np.asarray(mc.cov), axis1=1, axis2=2)
    _within(var, np.diagonal(np.asarray(mom.cov), axis1=1, axis2=2), mc.var_stderr, n_se)
    for stage, (om, ov) in enumerate(zip(mc.output_mean, mc.output_cov, strict=True)):
        if om is None:
            assert mom.residuals[stage] is None
            continue
        C = plan.problem.stages[stage].constraint.C
        _within(om, C @ mom.mean[stage + 1], mc.output_mean_stderr[stage], n_se)
        _within(np.diag(ov), np.diag(mom.output_variance[stage]), mc.output_var_stderr[stage], n_se)


def test_robot_agrees_with_exact_moments(robot_plan):
    plan, mom = robot_plan
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=20000, dt=1e-3)
    _agrees_with_moments(mc, plan, mom)
    assert mc.steps == (3000, 3000)
    np.testing.assert_allclose(mc.step_sizes, [1e-3, 1e-3], rtol=1e-12)
    # the constrained means hold: C E{X(t_k)} = alpha within the MC error
    for res, se in zip(mc.residuals, mc.output_mean_stderr, strict=True):
        _within(res, 0.0, se)


@pytest.mark.extended
def test_investment_agrees_with_exact_moments():
    # at the printed volatility (1.0) the wealth is so heavy-tailed over 30 years that
    # no feasible sample estimates its variance (exact 9e15, typical sample 5e13);
    # a calmer market keeps the fourth moments, hence the standard errors, meaningful
    plan = sp.solve(sp.examples.investment(volatility=0.2))
    mom = sp.moments(plan)
    mc = sp.monte_carlo(plan, jax.random.key(1), n_paths=8192, dt=0.01)
    _agrees_with_moments(mc, plan, mom)


def test_investment_means_at_the_printed_volatility(investment):
    plan = sp.solve(investment)
    mom = sp.moments(plan)
    mc = sp.monte_carlo(plan, jax.random.key(1), n_paths=8192, dt=0.01)
    _within(mc.mean, mom.mean, mc.mean_stderr)


@pytest.mark.parametrize("seed", [pytest.param(3, marks=pytest.mark.extended), 11])
def test_random_problems_agree_with_exact_moments(seed):
    problem = random_problem(seed, 3, 2, 2, 3, constraint_ranks=[1, 0, 2])
    plan = sp.solve(problem)
    mom = sp.moments(plan)
    mc = sp.monte_carlo(plan, jax.random.key(seed), n_paths=4096, dt=4e-3)
    _agrees_with_moments(mc, plan, mom)


@pytest.mark.parametrize("drawn", [jnp.float32, jnp.float64])
def test_the_increments_normals_are_standard_normal(drawn):
    """2^20 draws per step (512 blocks of 1024 paths): the first four moments within 4
    standard errors of N(0, 1)'s, a Kolmogorov-Smirnov test against scipy's normal CDF,
    and no correlation between components, consecutive steps or blocks."""
    from scipy import stats

    from stochplan_jax._monte_carlo._chunks import block_keys
    from stochplan_jax._monte_carlo._engine.euler import normals

    keys = block_keys(jax.random.key(5), jnp.arange(512))
    z0, z1 = (np.asarray(normals(keys, j, 2, 1024, False, jnp.float64, drawn)) for j in (7, 8))
    assert z0.dtype == np.float64 and z0.shape == (2, 512 * 1024)
    z = z0[0]
    N = z.size
    c = z - z.mean()
    var = np.mean(c**2)
    moments = (z.mean(), var - 1, np.mean(c**3) / var**1.5, np.mean(c**4) / var**2 - 3)
    for value, sd in zip(moments, (1.0, np.sqrt(2), np.sqrt(6), np.sqrt(24)), strict=True):
        assert abs(value) <= 4 * sd / np.sqrt(N), moments
    assert stats.kstest(z, "norm").pvalue > 1e-4
    half = N // 2
    for a, b in ((z0[0], z0[1]), (z0[0], z1[0]), (z0[0, :half], z0[0, half:])):
        assert abs(np.corrcoef(a, b)[0, 1]) <= 4 / np.sqrt(a.size)


def _euler_scheme_moments(plan, steps):
    """The exact mean, covariance and expected cost of the Euler-Maruyama scheme itself.

    On the engine's tables the scheme is linear in $y = (x, \\lambda, 1)$: $y' = A_j y +
    \\sqrt h \\sum_c N_c y Z_c$, so $E\\{y y^T\\}$ follows $S' = A S A^T + h \\sum_c N_c S
    N_c^T$ exactly, the running cost by the same trapezoidal sums. No sampling and no
    time-step bias: Monte Carlo with correct normals agrees within its errors at any
    path count. numpy, sharing only the tables with the engine.
    """
    from stochplan_jax._monte_carlo._tables import stage_tables

    tables = [jax.tree.map(np.asarray, t) for t in stage_tables(plan, steps)]
    x0 = np.asarray(plan.problem.x0)
    n = x0.size
    y = np.append(x0, 1.0)
    S = np.outer(y, y)  # E{y y^T} over y = (x, lambda, 1)
    cost, means, covs = 0.0, [], []
    for tb in tables:
        p_old = S.shape[0] - n - 1
        nz = tb.F.shape[-1]
        if tb.segment_start:  # lambda = Lam (x, 1)
            T = np.zeros((nz, n + p_old + 1))
            T[:n, :n] = np.eye(n)
            T[-1, -1] = 1.0
            if tb.multiplier_map is not None:
                T[n:-1, :n] = tb.multiplier_map[:, :n]
                T[n:-1, -1] = tb.multiplier_map[:, n]
        else:  # the first p_k multipliers held
            T = np.eye(n + p_old + 1)[list(range(n + nz - n - 1)) + [n + p_old]]
        S = T @ S @ T.T
        h = float(tb.h)
        d = tb.G.shape[-1]
        S_start = S
        for j in range(tb.ts.shape[0]):
            G = tb.G if tb.constant_noise else tb.G[j]
            H = None if tb.H is None else (tb.H if tb.constant_noise else tb.H[j])
            G0 = None if tb.G0 is None else (tb.G0 if tb.constant_noise else tb.G0[j])
            cost += h * np.sum(tb.cost[j] * S)
            A = np.eye(nz)
            A[:n] += h * tb.F[j]
            S_new = A @ S @ A.T
            for c in range(d):
                N = np.zeros((nz, nz))
                N[:n, :n] = G[:, :, c].T  # sum_i x_i G_i[:, c]
                if H is not None:
                    N[:n] += H[:, :, c].T @ tb.Uu[j]
                if G0 is not None:
                    N[:n, -1] += G0[:, c]
                S_new += h * N @ S @ N.T
            S = S_new
        if tb.cost_end is not None:
            cost += 0.5 * h * (np.sum(tb.cost_end * S) - np.sum(tb.cost[0] * S_start))
        m, Sxx = S[:n, -1], S[:n, :n]
        if tb.penalty is not None:
            C, beta = tb.penalty.C, tb.penalty.beta
            cost += float(tb.penalty.weight) * (
                np.sum((C.T @ C) * Sxx) - 2 * beta @ C @ m + beta @ beta
            )
        means.append(m)
        covs.append(Sxx - np.outer(m, m))
    return np.array(means), np.array(covs), cost


@pytest.mark.extended
@pytest.mark.parametrize("case", ["robot", "random"])
def test_float32_normals_agree_with_exact_moments_at_a_million_paths(case, robot_plan):
    """The default generator (float32 normals) at 10^6 paths: the means, variances and
    cost within 4 standard errors of the scheme's exact moments (`_euler_scheme_moments`,
    no time-step bias), and of the exact continuous moments up to that bias."""
    if case == "robot":
        plan, mom = robot_plan
    else:
        plan = sp.solve(random_problem(11, 3, 2, 2, 3, constraint_ranks=[1, 0, 2]))
        mom = sp.moments(plan)
    mc = sp.monte_carlo(plan, jax.random.key(2), n_paths=10**6, dt=1e-2)
    assert mc.engine == "EulerMaruyama(normals='float32')"
    means, covs, cost = _euler_scheme_moments(plan, list(mc.steps))
    var = np.diagonal(covs, axis1=1, axis2=2)
    mc_var = np.diagonal(np.asarray(mc.cov), axis1=1, axis2=2)[1:]
    _within(mc.mean[1:], means, mc.mean_stderr[1:])
    _within(mc_var, var, np.asarray(mc.var_stderr)[1:])
    _within(mc.cost_mean, cost, mc.cost_stderr)
    # the scheme's bias at dt = 1e-2, against the exact moments, is O(dt)
    exact_var = np.diagonal(np.asarray(mom.cov), axis1=1, axis2=2)[1:]
    scale = max(1.0, float(np.max(np.abs(exact_var))))
    np.testing.assert_allclose(var, exact_var, atol=0.05 * scale)
    np.testing.assert_allclose(means, np.asarray(mom.mean)[1:], atol=0.05 * scale)
    assert abs(cost - float(plan.value)) <= 0.05 * abs(float(plan.value))


def test_normals_option_is_checked_and_recorded(robot_plan):
    plan, _ = robot_plan
    with pytest.raises(ValueError, match=r"`EulerMaruyama\(normals=...\)` must be one of"):
        sp.EulerMaruyama(normals="float16")
    kw = dict(n_paths=2048, dt=0.05)
    old = sp.monte_carlo(plan, jax.random.key(3), engine=sp.EulerMaruyama(normals="float64"), **kw)
    new = sp.monte_carlo(plan, jax.random.key(3), **kw)
    assert old.engine == "EulerMaruyama(normals='float64')"
    assert new.engine == "EulerMaruyama(normals='float32')"
    # two streams: different paths, estimates of the same quantity
    assert float(old.cost_mean) != float(new.cost_mean)
    se = np.hypot(float(old.cost_stderr), float(new.cost_stderr))
    assert abs(float(old.cost_mean - new.cost_mean)) <= 4 * se


def _scalar_problem():
    stage = sp.Stage(
        1.0,
        [[0.5]],
        [[1.0]],
        G=[[[0.8]]],
        Q=[[1.0]],
        R=[[1.0]],
        constraint=sp.Constraint([[1.0]], [2.0]),
        penalty=sp.Penalty(1.0),
    )
    return sp.Problem(jnp.array([1.0]), 0.0, (stage,))


def test_weak_error_is_first_order():
    """Halving dt halves the bias of the cost and of the variance (Euler-Maruyama)."""
    plan = sp.solve(_scalar_problem())
    mom = sp.moments(plan)
    dts = [0.1, 0.05, 0.025]
    cost_err, var_err = [], []
    # the float64 normals' stream: this three-point fit of the cost's order sits at 0.84
    # +- 0.1 on either generator (the h^2 term is not yet negligible at dt = 0.1), so it
    # passes on some streams only; on 6 x 2^19 paths at dt = 0.025 the two generators'
    # biases agree to 0.3 (cost) and 0.6 (variance) standard errors
    engine = sp.EulerMaruyama(normals="float64")
    for dt in dts:
        mc = sp.monte_carlo(
            plan, jax.random.key(0), n_paths=2**18, dt=dt, chunk=2**17, engine=engine
        )
        cost_err.append(float(mc.cost_mean - plan.value))
        var_err.append(float(mc.cov[1, 0, 0] - mom.cov[1, 0, 0]))
        # the bias dominates the MC error, so the order is measurable (the cost's bias
        # comes from the states: the running cost itself is summed by the trapezoidal rule)
        assert abs(cost_err[-1]) > 5 * float(mc.cost_stderr)
    for err in (cost_err, var_err):
        order = np.polyfit(np.log(dts), np.log(np.abs(err)), 1)[0]
        assert 0.8 < order < 1.2, (err, order)


@pytest.mark.strict
def test_chunking_does_not_change_the_result(robot_plan):
    plan, _ = robot_plan
    kw = dict(n_paths=5000, dt=0.05)  # 5 blocks, the last one partial
    a = sp.monte_carlo(plan, jax.random.key(7), **kw)
    b = sp.monte_carlo(plan, jax.random.key(7), chunk=2048, **kw)
    assert (a.chunks, b.chunks) == (1, 3)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14)


def test_step_sizes_nearest_whole_number(robot_plan):
    plan, _ = robot_plan
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=16, dt=0.7)
    assert mc.steps == (4, 4)  # 3 / 0.7 = 4.29
    np.testing.assert_allclose(mc.step_sizes, [0.75, 0.75])
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=16, dt=3.0)
    assert mc.steps == (1, 1)


@pytest.mark.strict
def test_functionals_and_saved_paths_agree(robot_plan):
    """With every path saved, each functional equals its value computed from the paths."""
    plan, mom = robot_plan
    K = 64

    def corridor(t, x):
        return jnp.abs(x[2] - 3.0) - 2.5  # outside the band 0.5 <= y <= 5.5

    fs = {
        "max_speed": sp.RunningMaximum(lambda t, x: x[1] ** 2 + x[3] ** 2),
        "left_corridor": sp.Event(corridor),
        "energy": sp.Integral(lambda t, x, u: u @ u),
        "miss": sp.Terminal(lambda x: x[jnp.array([0, 2])]),
    }
    mc = sp.monte_carlo(plan, jax.random.key(2), n_paths=K, dt=0.01, functionals=fs, save_paths=K)
    x, u, t = np.asarray(mc.paths.x), np.asarray(mc.paths.u), np.asarray(mc.paths.t)
    assert x.shape == (K, 601, 4) and u.shape == (K, 600, 2)
    np.testing.assert_allclose(t[[0, 300, 600]], [0.0, 3.0, 6.0], atol=1e-12)
    np.testing.assert_allclose(x[:, [0, 300, 600]].mean(0), mc.mean, rtol=1e-10, atol=1e-12)
    speed = (x[:, :, 1] ** 2 + x[:, :, 3] ** 2).max(1)
    left = (np.abs(x[:, :, 2] - 3.0) - 2.5 > 0).any(1)
    energy = 0.01 * (u**2).sum((1, 2))
    checks = {
        "max_speed": speed,
        "left_corridor": left.astype(float),
        "energy": energy,
        "miss": x[:, -1][:, [0, 2]],
    }
    for name, per_path in checks.items():
        mean, se = mc.functionals[name]
        np.testing.assert_allclose(mean, per_path.mean(0), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(
            se, per_path.std(0, ddof=1) / math.sqrt(K), rtol=1e-8, atol=1e-12
        )


def test_energy_functional_agrees_with_exact(robot_plan):
    plan, mom = robot_plan
    fs = {"energy": sp.Integral(lambda t, x, u: u @ u)}
    mc = sp.monte_carlo(plan, jax.random.key(4), n_paths=8192, dt=1e-3, functionals=fs)
    mean, se = mc.functionals["energy"]
    _within(mean, float(jnp.sum(mom.energy)), se)


def test_antithetic_reduces_the_error_of_the_means(robot_plan):
    plan, mom = robot_plan
    kw = dict(n_paths=4096, dt=1e-3)  # a fine step: the smaller errors would show its bias
    plain = sp.monte_carlo(plan, jax.random.key(5), **kw)
    anti = sp.monte_carlo(plan, jax.random.key(5), antithetic=True, **kw)
    assert anti.antithetic and not plain.antithetic
    _agrees_with_moments(anti, plan, mom)
    # same number of paths: at t_1 the antithetic standard errors of the means are about
    # halved; at t_2 the feedback has cancelled the part of X linear in the noise, and
    # what is left (products x_i dZ) is even in the noise, so pairs do not help there
    ratio = np.asarray(anti.mean_stderr[1]) / np.asarray(plain.mean_stderr[1])
    assert np.all(ratio < 0.8), ratio


@pytest.mark.extended
def test_diffrax_engine_agrees(robot_plan):
    plan, mom = robot_plan
    kw = dict(n_paths=1024, dt=0.01, devices=jax.devices()[:1])
    for engine in (sp.DiffraxEngine(), sp.DiffraxEngine(solver=dfx.Heun())):
        mc = sp.monte_carlo(plan, jax.random.key(6), engine=engine, **kw)
        assert mc.engine == "DiffraxEngine"
        # Heun is a Stratonovich solver: without the drift correction its velocity
        # means would be off by many standard errors
        _agrees_with_moments(mc, plan, mom)


@pytest.mark.parametrize("formulation", ["stagewise", "precommitted"])
def test_diffrax_euler_matches_the_fast_engine_noise_free(formulation):
    """No noise: both engines take the same Euler steps; only the cost rule differs.

    Two constrained waypoints, so the multiplier is re-solved at t_1 (stagewise) or held
    from t_0 and sliced to the stage's rows (precommitted).
    """
    A, B = [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]]
    stages = (
        sp.Stage(1.0, A, B, constraint=sp.Constraint([[1.0, 0.0]], [1.0]), penalty=sp.Penalty(0.5)),
        sp.Stage(2.0, A, B, constraint=sp.Constraint([[1.0, 0.0]], [0.0])),
    )
    plan = sp.solve(sp.Problem(jnp.array([0.0, 0.0]), 0.0, stages), formulation=formulation)
    kw = dict(n_paths=8, dt=0.01, devices=jax.devices()[:1])
    a = sp.monte_carlo(plan, jax.random.key(0), **kw)
    b = sp.monte_carlo(plan, jax.random.key(0), engine=sp.DiffraxEngine(), **kw)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12, atol=1e-13)
    # diffrax's Euler step integrates the running cost u^2 by the left-point rule; the fast
    # engine adds the trapezoidal end correction (h/2)(u(t_{k+1}-)^2 - u(t_k)^2) per stage
    lam = plan.multiplier(0, plan.problem.x0)
    correction = 0.0
    for k in range(2):
        if formulation == "stagewise":
            lam = plan.multiplier(k, a.mean[k])
        held = lam[: plan.stages[k].Nhat0.shape[-1]]
        u0 = plan.control(k, float(k), a.mean[k], held)
        u1 = plan.control(k, float(k + 1), a.mean[k + 1], held)
        correction += 0.5 * 0.01 * float(u1[0] ** 2 - u0[0] ** 2)
    assert abs(correction) > 1e-3
    np.testing.assert_allclose(a.cost_mean, b.cost_mean + correction, rtol=1e-12)


def test_a_third_engine_from_the_base_class_alone():
    # noise free: the same Euler steps and the same (left-point) cost rule as diffrax's Euler
    A, B = [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]]
    stages = (
        sp.Stage(0.4, A, B, constraint=sp.Constraint([[1.0, 0.0]], [1.0]), penalty=sp.Penalty(0.5)),
        sp.Stage(0.8, A, B, constraint=sp.Constraint([[1.0, 0.0]], [0.0])),
    )
    plan = sp.solve(sp.Problem(jnp.array([0.0, 0.0]), 0.0, stages))
    kw = dict(n_paths=8, dt=0.1, devices=jax.devices()[:1])
    mine = sp.monte_carlo(plan, jax.random.key(0), engine=PathByPath(), **kw)
    ref = sp.monte_carlo(plan, jax.random.key(0), engine=sp.DiffraxEngine(), **kw)
    np.testing.assert_allclose(mine.mean, ref.mean, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(mine.cost_mean, ref.cost_mean, rtol=1e-12)
    # with noise (its own normals): the distribution of the fast engine's paths
    robot = sp.solve(sp.examples.robot())
    kw = dict(n_paths=2048, dt=0.2, devices=jax.devices()[:1])
    mine = sp.monte_carlo(robot, jax.random.key(1), engine=PathByPath(), **kw)
    fast = sp.monte_carlo(robot, jax.random.key(2), **kw)
    assert mine.engine == "PathByPath" and mine.chunks == 1
    se = np.hypot(mine.mean_stderr, fast.mean_stderr)
    assert np.all(np.abs(mine.mean - fast.mean) <= 4 * se + 1e-12)
    # the traits are enforced: this engine cannot run the re-planning policy
    with pytest.raises(ValueError, match="runs on the `EulerMaruyama` engine, or another engine that supports it.*got PathByPath"):
        sp.monte_carlo(robot, jax.random.key(0), engine=PathByPath(), policy=sp.Replanning(), **kw)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_paths=0), r"`n_paths` must be an integer from 1 to 2\*\*62"),
        (dict(n_paths=-5), r"`n_paths` must be an integer from 1 to 2\*\*62"),
        (dict(n_paths=2.5), r"`n_paths` must be an integer from 1 to 2\*\*62"),
        (dict(n_paths=float("nan")), r"`n_paths` must be an integer from 1 to 2\*\*62"),
        (dict(dt=0.0), "`dt` must be a positive"),
        (dict(dt=-1e-3), "`dt` must be a positive"),
        (dict(dt=float("inf")), "`dt` must be a positive"),
        (dict(dt=float("nan")), "`dt` must be a positive"),
        (dict(dt=3.5), "`dt` must not exceed any stage's length; got dt=3.5 but stage 0"),
        (dict(chunk=0), "`chunk` must be a positive integer"),
        (dict(n_paths=10**12, chunk=10**12), "`chunk`: a chunk of .* GiB"),
        (dict(antithetic=True, n_paths=101), "`n_paths` must be even"),
        (dict(save_paths=2000), "`save_paths` must be an integer from 0 to 100; got 2000"),
        (dict(save_paths=2.7), "`save_paths` must be an integer from 0 to 100; got 2.7"),
        (dict(save_paths=True), "`save_paths` must be an integer .*got True"),
        (dict(n_paths=1e20), r"`n_paths` must be an integer from 1 to 2\*\*62; got 1e\+20"),
        (dict(antithetic="no"), "`antithetic` must be True or False; got 'no'"),
        (dict(restart=3), "`restart` must be True or False; got 3"),
        (dict(progress="no"), "`progress` must be True or False; got 'no'"),
        (dict(devices="cpu"), r"`devices` must be a list of JAX devices .*got 'cpu'"),
        (dict(devices=[None]), r"`devices` must be a list of JAX devices .*got None \(NoneType\) in it"),
        (dict(checkpoint=5), r"`checkpoint` must be a file path \(a str or pathlib.Path\); got 5"),
        (
            dict(functionals={"f": lambda t, x: x}),
            "`functionals\\['f'\\]` must be a path functional",
        ),
        (dict(engine="euler"), "`engine` must be"),
    ],
)
def test_bad_input_is_refused_before_work(robot_plan, kwargs, match):
    plan, _ = robot_plan
    args = dict(n_paths=100, dt=0.01) | kwargs
    with pytest.raises(ValueError, match=match):
        sp.monte_carlo(plan, jax.random.key(0), **args)


def test_save_paths_takes_any_integer_index():
    from stochplan_jax._monte_carlo._checks import check_save_paths

    # a 0-d numpy or JAX integer was accepted (by int()) before the check, and still is
    assert check_save_paths(np.array(3), 10) == check_save_paths(jnp.array(3), 10) == 3
    assert check_save_paths(np.int64(0), 10) == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        # a negative tolerance made the Brownian tree bisect for ever; NaN or 5.0 ran
        # and gave other statistics
        (dict(tol_fraction=-1.0), r"`DiffraxEngine\(tol_fraction=...\)` must be a number in \(0, 0.5\]"),
        (dict(tol_fraction=float("nan")), r"tol_fraction=.*got nan"),
        (dict(tol_fraction=5.0), r"tol_fraction=.*got 5.0"),
        (dict(max_steps_factor=2.5), r"`DiffraxEngine\(max_steps_factor=...\)` must be a positive integer; got 2.5"),
        (dict(solver="euler"), r"`DiffraxEngine\(solver=...\)` must be a diffrax solver.*got 'euler'"),
        (dict(stepsize_controller="c"), r"`DiffraxEngine\(stepsize_controller=...\)` must be"),
        (dict(levy_area="x"), r"`DiffraxEngine\(levy_area=...\)` must be a diffrax Brownian"),
    ],
)
def test_diffrax_engine_fields_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sp.DiffraxEngine(**kwargs)


def test_a_vmapped_key_runs_each_key_as_alone(robot_plan):
    # the key alone traced (vmap or jit over keys) used to reach the host's numpy sums
    plan, _ = robot_plan
    keys = jax.random.split(jax.random.key(3), 2)
    kw = dict(n_paths=64, dt=0.5, devices=jax.devices()[:1])
    batched = jax.vmap(lambda k: sp.monte_carlo(plan, k, **kw).cost_mean)(keys)
    alone = [sp.monte_carlo(plan, k, **kw).cost_mean for k in keys]
    # the same normals, up to XLA's rounding of the float32 ones in the batched program
    # (measured: 2e-8 relative; two keys' runs differ by far more)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(alone), rtol=1e-6)
    assert abs(float(alone[0] - alone[1])) > 1e-3 * abs(float(alone[0]))


def test_bad_key_and_plan(robot):
    plan = sp.solve(robot)
    with pytest.raises(ValueError, match="`key` must be a PRNG key"):
        sp.monte_carlo(plan, 3, n_paths=10, dt=0.1)
    with pytest.raises(ValueError, match="no dense solution"):
        sp.monte_carlo(sp.solve(robot, dense=False), jax.random.key(0), n_paths=10, dt=0.1)


# -- devices: in this process, on the two CPU devices conftest asks JAX for


@pytest.mark.strict
def test_sharded_runs_equal_the_single_device_run(robot_plan):
    """One device, one device in five chunks, and both devices: the same statistics up to
    rounding (the multi-process `jax.distributed` run is checked below, in processes)."""
    plan, _ = robot_plan
    devices = jax.devices("cpu")
    assert len(devices) == 2
    vmax = {"vmax": sp.RunningMaximum(lambda t, x: x[1])}  # one functional: one compile
    kw = dict(n_paths=20000, dt=0.05, functionals=vmax)
    one = sp.monte_carlo(plan, jax.random.key(3), devices=devices[:1], **kw)
    chunked = sp.monte_carlo(plan, jax.random.key(3), devices=devices[:1], chunk=4096, **kw)
    two = sp.monte_carlo(plan, jax.random.key(3), devices=devices, **kw)
    assert (one.chunks, chunked.chunks, two.chunks) == (1, 5, 1)
    for run in (chunked, two):
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(run), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)
    if jax.default_backend() == "cpu":  # the default, devices=jax.devices(), is both
        default = sp.monte_carlo(plan, jax.random.key(3), **kw)
        for a, b in zip(jax.tree.leaves(two), jax.tree.leaves(default), strict=True):
            np.testing.assert_array_equal(a, b)


# -- hosts: subprocesses, since the device count is fixed at JAX's start

_SCRIPT = __import__("pathlib").Path(__file__).parent / "scripts" / "mc_run.py"


def _run_script(tmp_path, name, args, host_devices, process=None):
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={host_devices}")
    env["JAX_PLATFORMS"] = "cpu"
    out = tmp_path / f"{name}.json"
    cmd = [sys.executable, str(_SCRIPT), str(out), *args]
    return out, subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _finish(out, proc, timeout=300):
    import json

    log, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, log.decode()[-3000:]
    return json.loads(out.read_text()) if out.exists() else None


def _same(a, b):
    for key in ("mean", "cov", "mean_stderr", "var_stderr", "cost", "cost_stderr", "vmax"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-11, atol=1e-13, err_msg=key)


@pytest.mark.processes
def test_sharded_and_distributed_runs_equal_the_single_device_run(tmp_path):
    import socket

    with socket.socket() as s:  # a free port for the coordinator
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    runs = {
        "one": _run_script(tmp_path, "one", ["--devices", "1"], 4),
        "one_chunked": _run_script(
            tmp_path, "one_chunked", ["--devices", "1", "--chunk", "4096"], 4
        ),
        "four": _run_script(tmp_path, "four", ["--devices", "4"], 4),
    }
    results = {name: _finish(*r) for name, r in runs.items()}
    # two processes with two CPU devices each: a 4-device jax.distributed mesh
    p0 = _run_script(tmp_path, "dist", ["--process", "0", "--of", "2", "--port", port], 2)
    p1 = _run_script(tmp_path, "dist1", ["--process", "1", "--of", "2", "--port", port], 2)
    results["dist"] = _finish(*p0)
    _finish(*p1)
    assert results["four"]["devices"] == 4 and results["dist"]["processes"] == 2
    assert results["one_chunked"]["chunks"] == 5
    for name in ("one_chunked", "four", "dist"):
        _same(results["one"], results[name])


# `monte_carlo` as a user's script runs it, on the CLI's devices (one per core)
_LIBRARY_RUN = """
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
import numpy as np
import stochplan_jax as sp
path, n, dt, chunk, seed = sys.argv[1:]
plan = sp.solve(sp.load_problem(path))
mc = sp.monte_carlo(plan, jax.random.key(int(seed)), n_paths=int(n), dt=float(dt), chunk=int(chunk))
print(json.dumps({"cost_mean": float(mc.cost_mean), "cost_stderr": float(mc.cost_stderr),
                  "mean": np.asarray(mc.mean).tolist(), "cov": np.asarray(mc.cov).tolist()}))
"""


@pytest.mark.processes
def test_interrupted_run_resumes_from_its_checkpoint(tmp_path):
    """Kill a CLI run mid-way; the rerun resumes and equals an uninterrupted run."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).parent.parent
    problem_file = root / "examples" / "robot.json"
    ckpt, out = tmp_path / "run.npz", tmp_path / "result.json"
    n, dt, chunk, seed = 2**16, 0.01, 2048, 5
    cmd = [
        sys.executable,
        "-m",
        "stochplan_jax.cli",
        "solve",
        str(problem_file),
        "--paths",
        str(n),
        "--dt",
        str(dt),
        "--chunk",
        str(chunk),
        "--seed",
        str(seed),
        "--checkpoint",
        str(ckpt),
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    done = 0
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists():
            try:
                with np.load(ckpt) as data:
                    done = int(data["next_chunk"])
            except (OSError, ValueError, KeyError):  # pragma: no cover - never half-written
                pytest.fail("the checkpoint was read half-written")
            if done >= 2:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with np.load(ckpt) as data:
        killed_at = int(data["next_chunk"])
    assert 2 <= killed_at < n // chunk and not out.exists()

    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "resumed" in rerun.stdout
    result = json.loads(out.read_text())["monte_carlo"]
    assert result["resumed_chunks"] >= killed_at and result["chunks"] == n // chunk
    assert {"paths", "dt", "seed", "cost_mean", "cost_stderr", "stages"} <= set(result)
    assert (result["paths"], result["dt"], result["seed"]) == (n, dt, seed)

    # the library's run of the same problem, in a process of its own: compiled as the
    # CLI's is (this test process compiles at -O0, see conftest), so equal to rounding
    args = [str(problem_file), str(n), str(dt), str(chunk), str(seed)]
    reference = subprocess.run(
        [sys.executable, "-c", _LIBRARY_RUN, *args], capture_output=True, text=True, timeout=300
    )
    assert reference.returncode == 0, reference.stderr[-2000:]
    ref = json.loads(reference.stdout)
    assert result["cost_mean"] == pytest.approx(ref["cost_mean"], rel=1e-12)
    assert result["cost_stderr"] == pytest.approx(ref["cost_stderr"], rel=1e-10)
    for k, stage in enumerate(result["stages"]):
        np.testing.assert_allclose(stage["mean"], ref["mean"][k + 1], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(stage["var"], np.diag(ref["cov"][k + 1]), rtol=1e-10)
        assert stage["steps"] == 300 and stage["step_size"] == pytest.approx(0.01)


def test_checkpoint_of_another_run_is_refused(tmp_path, robot_plan):
    plan, _ = robot_plan
    ckpt = tmp_path / "c.npz"
    sp.monte_carlo(plan, jax.random.key(0), n_paths=64, dt=0.5, checkpoint=ckpt)
    again = sp.monte_carlo(plan, jax.random.key(0), n_paths=64, dt=0.5, checkpoint=ckpt)
    assert again.resumed_chunks == again.chunks == 1
    with pytest.raises(ValueError, match="belongs to another run .*n_paths"):
        sp.monte_carlo(plan, jax.random.key(0), n_paths=128, dt=0.5, checkpoint=ckpt)
    # the other generator is another run (its repr and its name differ)
    old = sp.EulerMaruyama(normals="float64")
    with pytest.raises(ValueError, match="belongs to another run .*engine, engine_name"):
        sp.monte_carlo(plan, jax.random.key(0), n_paths=64, dt=0.5, checkpoint=ckpt, engine=old)


def _exits(level):
    return sp.Event(lambda t, x: x[0] - level)


def test_a_functional_is_fingerprinted_by_what_it_computes(tmp_path, robot_plan):
    """Another function or threshold under the same name is another run, refused with
    the functional's name; the same function, rebuilt or in another process, is not."""
    import os
    import subprocess
    import sys

    from stochplan_jax._monte_carlo._checkpoint import functional_digest

    plan, _ = robot_plan
    ckpt = tmp_path / "c.npz"
    run = lambda f: sp.monte_carlo(  # noqa: E731
        plan, jax.random.key(0), n_paths=64, dt=0.5, checkpoint=ckpt, functionals={"f": f}
    )
    run(sp.Terminal(lambda x: x[0]))
    for other in (sp.Terminal(lambda x: 100 * x[1]), _exits(1.0)):
        with pytest.raises(ValueError, match=r"belongs to another run \(it differs in functional 'f'\)"):
            run(other)
    digest = functional_digest
    assert digest(_exits(1.0)) == digest(_exits(1.0)) != digest(_exits(2.0))
    assert digest(sp.Terminal(lambda x: x[0])) != digest(sp.Terminal(lambda x: x[1]))
    assert digest(sp.Integral(jnp.dot)) != digest(sp.RunningMaximum(jnp.dot))
    import functools

    keyed = lambda key: sp.Terminal(functools.partial(lambda x, k: x[0], k=key))  # noqa: E731
    assert digest(keyed(jax.random.key(0))) == digest(keyed(jax.random.key(0)))
    assert digest(keyed(jax.random.key(0))) != digest(keyed(jax.random.key(1)))
    # stable across processes: the digest of one module's functional, here and in another
    (tmp_path / "fmod.py").write_text(
        "import jax.numpy as jnp\nimport numpy as np\nimport stochplan_jax as sp\n"
        "SCALE = np.array([1.0, 2.0])\nF = sp.Terminal(lambda x: jnp.dot(SCALE, x[:2]))\n"
    )
    code = "import fmod; from stochplan_jax._monte_carlo._checkpoint import functional_digest as d; print(d(fmod.F))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), *sys.path]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    sys.path.insert(0, str(tmp_path))
    try:
        import fmod
    finally:
        sys.path.remove(str(tmp_path))
    assert out.stdout.strip() == digest(fmod.F)
    fmod.SCALE = np.array([1.0, 3.0])  # a global it reads changed: another functional
    assert out.stdout.strip() != digest(fmod.F)


def test_streaming_sums_match_numpy():
    """Sums -> estimates equal numpy's sample statistics, for paths and for pairs."""
    from stochplan_jax._monte_carlo._statistics import estimate, unit_sums

    rng = np.random.default_rng(0)
    x = 10.0 + rng.standard_normal((3, 2, 4000)) * np.array([1.0, 2.0, 0.5])[:, None, None]
    shift = jnp.array([10.1, 9.9, 10.0])
    mask = jnp.ones(4000).at[-7:].set(0.0)  # padding units do not count
    kept = x[:, :, :-7]
    # one path per unit: 8000 independent paths (both rows of axis 1 as separate units)
    flat = kept.reshape(3, 1, -1)
    e = estimate(
        unit_sums(jnp.asarray(flat) - shift[:, None, None], jnp.ones(flat.shape[2])), 1, shift
    )
    N = flat.shape[2]
    v = flat[:, 0]
    np.testing.assert_allclose(e.mean, v.mean(1), rtol=1e-13)
    np.testing.assert_allclose(e.cov, np.cov(v), rtol=1e-11)
    np.testing.assert_allclose(e.mean_stderr, v.std(1, ddof=1) / np.sqrt(N), rtol=1e-11)
    c = v - v.mean(1, keepdims=True)
    m2, m4 = (c**2).mean(1), (c**4).mean(1)
    np.testing.assert_allclose(e.var_stderr, np.sqrt((m4 - m2**2) / N), rtol=2e-3)
    # two paths per unit (pairs): the mean's standard error counts pairs
    e2 = estimate(unit_sums(jnp.asarray(x) - shift[:, None, None], mask), 2, shift)
    pair = kept.mean(1)
    np.testing.assert_allclose(e2.mean, kept.reshape(3, -1).mean(1), rtol=1e-13)
    np.testing.assert_allclose(
        e2.mean_stderr, pair.std(1, ddof=1) / np.sqrt(pair.shape[1]), rtol=1e-11
    )
    np.testing.assert_allclose(e2.cov, np.cov(kept.reshape(3, -1)), rtol=1e-11)


@pytest.mark.extended
def test_diffrax_engine_grid_that_rounds_past_the_stage_end():
    """The save times t_k + j h could round above t_{k+1} (here on [12, 24] at h = 0.01),
    and diffrax refused them ("saveat.ts must lie between t0 and t1")."""

    def stage(t1):
        return sp.Stage(t1, [[0.0]], [[1.0]], G=[[[0.5]]], constraint=sp.Constraint([[1.0]], [1.0]))

    plan = sp.solve(sp.Problem([1.0], 12.0, (stage(24.0),)))
    mc = sp.monte_carlo(
        plan, jax.random.key(0), n_paths=4, dt=0.01, save_paths=2, engine=sp.DiffraxEngine()
    )
    assert mc.paths.x.shape == (2, 1201, 1)
    assert bool(jnp.all(jnp.isfinite(mc.paths.x)))


def test_a_run_of_identical_stages_is_simulated_by_one_scan(monkeypatch):
    """Nine identical stages: tabulated by one scan and simulated by one scan, with
    the results of the stage-by-stage programs to the bit, and within 4 standard errors
    of the Euler scheme's exact moments."""
    import equinox as eqx

    from stochplan_jax._monte_carlo import _tables
    from stochplan_jax._monte_carlo._engine import euler
    from stochplan_jax._policies import Optimal

    plan = sp.solve(identical_stages(9))
    steps = _tables.stage_steps(plan, 0.1)
    tables = _tables.stage_tables(plan, steps)
    assert _tables.table_runs(tables) == [list(range(9))]
    keys = jax.vmap(lambda b: jax.random.fold_in(jax.random.key(5), b))(jnp.arange(2))

    def simulate(tb):  # a new program on every call: traced with the module as it is now
        return eqx.filter_jit(lambda tb: euler._simulate(plan.problem.x0, 0.0, tb, keys, 64, False, (), True))(tb)

    scanned = simulate(tables)
    scanned_arrays = _tables._plan_tables(plan, tuple(steps), Optimal())
    alone = lambda items: [[k] for k in range(len(items))]  # noqa: E731
    monkeypatch.setattr(_tables, "structure_runs", alone)
    monkeypatch.setattr(euler, "table_runs", alone)
    by_stage = eqx.filter_jit(_tables._plan_tables.__wrapped__)(plan, tuple(steps), Optimal())
    for a, b in zip(jax.tree.leaves(scanned_arrays), jax.tree.leaves(by_stage), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15)  # XLA's rounding may differ
    for a, b in zip(jax.tree.leaves(scanned), jax.tree.leaves(simulate(tables)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert scanned.x.shape == (1 + sum(steps), 3, 128) and len(scanned.waypoints) == 10
    monkeypatch.undo()

    run = sp.monte_carlo(plan, jax.random.key(5), n_paths=4096, dt=0.1)
    means, covs, cost = _euler_scheme_moments(plan, steps)
    _within(run.cost_mean, cost, run.cost_stderr)
    _within(run.mean[1:], means, run.mean_stderr[1:])
    var = np.diagonal(np.asarray(run.cov[1:]), axis1=1, axis2=2)
    _within(var, np.diagonal(covs, axis1=1, axis2=2), run.var_stderr[1:])


def test_a_run_of_tables_whose_stages_differ_in_their_functions_of_time():
    """Two stages whose tables share a structure (noise tabulated per step) but whose
    coefficients are different functions of time: one scan simulates both."""
    from stochplan_jax._monte_carlo import _tables

    A, B, G = np.array([[0.0, 1.0], [-1.0, -0.2]]), np.array([[0.0], [1.0]]), 0.2 * np.ones((2, 2, 1))
    C = sp.Constraint([[1.0, 0.0]], [0.5])
    stages = (
        sp.Stage(1.0, lambda t: A * (1.0 + 0.5 * t), B, G=G, constraint=C),
        sp.Stage(2.0, A, B, G=G, Q=lambda t: np.eye(2) * t, constraint=C),
    )
    plan = sp.solve(sp.Problem([1.0, 0.0], 0.0, stages))
    steps = _tables.stage_steps(plan, 0.05)
    assert _tables.table_runs(_tables.stage_tables(plan, steps)) == [[0, 1]]
    run = sp.monte_carlo(plan, jax.random.key(2), n_paths=4096, dt=0.05)
    means, covs, cost = _euler_scheme_moments(plan, steps)
    _within(run.cost_mean, cost, run.cost_stderr)
    _within(run.mean[1:], means, run.mean_stderr[1:])



def _round_down_125(x):
    """The largest 1, 2 or 5 x 10^e not above x (written here apart from the library's)."""
    return max(c * 10.0**e for e in range(-12, 3) for c in (1, 2, 5) if c * 10.0**e <= x * (1 + 1e-9))


def test_check_monte_carlo_names_the_step_bias_and_a_smaller_step(robot_plan):
    """At dt = 0.05 the robot's E{y(3)} is about 12 standard errors off at 2048 paths:
    the Euler step's bias. The check scores every estimate against the exact moments,
    warns, and suggests the step divided by the largest |z|, rounded down to 1-2-5."""
    import equinox as eqx

    from stochplan_jax._monte_carlo._check import StepBiasWarning, check_dict

    plan, mom = robot_plan
    mc = sp.monte_carlo(plan, jax.random.key(3), n_paths=2048, dt=0.05)  # as in the normals test
    with pytest.warns(StepBiasWarning, match=r"more than 4 standard errors .* O\(dt\) weak bias"):
        check = sp.check_monte_carlo(mc, mom)
    # the z-scores, computed here from the fields
    diff = np.asarray(mc.mean) - np.asarray(mom.mean)
    z_mean = np.full(diff.shape, np.nan)
    z_mean[1:] = diff[1:] / np.asarray(mc.mean_stderr)[1:]
    np.testing.assert_allclose(check.mean_z[1:], z_mean[1:], rtol=1e-12)
    assert np.all(np.isnan(check.mean_z[0]))  # X(t0) = x0: no spread
    var_mc = np.diagonal(np.asarray(mc.cov), axis1=1, axis2=2)
    var = np.diagonal(np.asarray(mom.cov), axis1=1, axis2=2)
    z_var = (var_mc - var)[1:] / np.asarray(mc.var_stderr)[1:]
    np.testing.assert_allclose(check.var_z[1:], z_var, rtol=1e-12)
    cost_z = (float(mc.cost_mean) - float(mom.expected_cost)) / float(mc.cost_stderr)
    assert check.cost_z == pytest.approx(cost_z, rel=1e-12)
    res = np.asarray(mc.residuals[0]) - np.asarray(mom.residuals[0])
    np.testing.assert_allclose(check.output_mean_z[0], res / np.asarray(mc.output_mean_stderr[0]))
    k, i = np.unravel_index(np.nanargmax(np.abs(z_mean)), z_mean.shape)
    assert check.flagged and check.max_abs_z == pytest.approx(abs(z_mean[k, i]), rel=1e-12)
    assert check.worst == f"mean of X_{i + 1}(t = {float(mom.times[k]):g})"
    assert check.worst in check.message and check.heavy_tailed == ()
    assert check.step == pytest.approx(0.05)
    assert check.suggested_dt == pytest.approx(_round_down_125(0.05 / check.max_abs_z))
    assert f"Try dt = {check.suggested_dt:g}" in check.message
    assert check_dict(check)["suggested_dt"] == check.suggested_dt
    # the same run judged at a looser threshold: nothing flagged, and no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calm = sp.check_monte_carlo(mc, mom, threshold=100.0)
    assert not calm.flagged and calm.suggested_dt is None and calm.exceeding == ()
    assert calm.message.startswith("Monte Carlo agrees with the exact moments")
    # variances 99% low are not a step bias (heavy tails): listed apart, and the step
    # is still suggested from the mean alone
    low = eqx.tree_at(lambda m: m.cov, mc, mc.cov * 0.01)
    mixed = sp.check_monte_carlo(low, mom, warn=False)
    assert mixed.suggested_dt == check.suggested_dt
    assert mixed.heavy_tailed and all(q.startswith("variance of X_") for q in mixed.heavy_tailed)
    assert "heavy tails" in mixed.message
    exact_means = eqx.tree_at(lambda m: m.mean, low, mom.mean)
    tails = sp.check_monte_carlo(exact_means, mom, warn=False)
    assert tails.flagged and tails.suggested_dt is None and "Try dt" not in tails.message
    assert "A smaller step will not help there" in tails.message


def test_check_monte_carlo_refuses_what_it_cannot_compare(robot_plan):
    import equinox as eqx

    plan, mom = robot_plan
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=16, dt=0.7)  # as in the step test
    with pytest.raises(ValueError, match=r"`mc` must be a `stochplan_jax.MonteCarlo` .*; got Moments"):
        sp.check_monte_carlo(mom, mom)
    with pytest.raises(ValueError, match=r"`mom` must be the `stochplan_jax.Moments` .*; got Plan"):
        sp.check_monte_carlo(mc, plan)
    other = eqx.tree_at(lambda m: m.times, mom, mom.times * 2)
    with pytest.raises(ValueError, match=r"`mom` must be the moments of the plan that `mc` simulated"):
        sp.check_monte_carlo(mc, other)
    for bad in (0, -1.0, float("nan"), True, "4"):
        with pytest.raises(ValueError, match=r"`threshold` must be a finite number > 0; got"):
            sp.check_monte_carlo(mc, mom, threshold=bad)
    with pytest.raises(ValueError, match="call it outside `jax.jit`"):
        jax.jit(lambda m: sp.check_monte_carlo(m, mom).cost_z)(mc)


@pytest.mark.extended
def test_the_suggested_step_clears_the_flag():
    """A run flagged for its step's bias, run again at the suggested step, passes."""
    plan = sp.solve(_scalar_problem())
    mom = sp.moments(plan)
    kw = dict(n_paths=4096, engine=sp.EulerMaruyama(normals="float64"))
    coarse = sp.check_monte_carlo(sp.monte_carlo(plan, jax.random.key(0), dt=0.1, **kw), mom, warn=False)
    assert coarse.flagged and coarse.suggested_dt is not None and not coarse.heavy_tailed
    fine = sp.monte_carlo(plan, jax.random.key(1), dt=coarse.suggested_dt, **kw)
    assert not sp.check_monte_carlo(fine, mom, warn=False).flagged


def _moved(problem, shift):
    """`problem` with its start and every stage's end moved by `shift`."""
    import equinox as eqx

    where = lambda p: (p.t0, *(s.t1 for s in p.stages))  # noqa: E731
    return eqx.tree_at(where, problem, tuple(t + shift for t in where(problem)))


def test_monte_carlo_does_not_depend_on_the_time_origin(robot):
    """Every time moved by 1e9 or 1e16: the same key gives the same estimates (the robot
    ends its first stage at 4 here, so that every move is exact). The tables used to
    read the plan at (t_k + j h - t_k) / L, which at 1e16 keeps a multiple of 2 / L
    (the robot's cost estimate at 256 paths, dt = 0.05, was 59% off)."""
    import equinox as eqx

    problem = eqx.tree_at(lambda p: p.stages[0].t1, robot, jnp.asarray(4.0))
    kw = dict(n_paths=16, dt=0.5, devices=jax.devices()[:1])
    runs = []
    for origin in (0.0, 1e9, 1e16):
        moved = _moved(problem, origin)
        runs.append(sp.monte_carlo(sp.solve(moved), jax.random.key(8), **kw))
        np.testing.assert_array_equal(runs[-1].times, moved.times)  # absolute, as given
    first = runs[0]
    for run in runs[1:]:
        assert run.steps == first.steps
        assert float(run.cost_mean) == pytest.approx(float(first.cost_mean), rel=1e-12)
        for name in ("mean", "cov", "step_sizes"):
            np.testing.assert_allclose(getattr(run, name), getattr(first, name), rtol=1e-12, atol=1e-12)
        for a, b in zip(run.output_mean, first.output_mean, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.extended  # the diffrax engine's own compilation
def test_diffrax_engine_does_not_depend_on_the_time_origin():
    """The problem of `test_diffrax_engine_grid_that_rounds_past_the_stage_end`, moved by
    1e9 and 1e16: the same key gives the same paths. The engine used to step in absolute
    time, where t + h = t at 1e16, and read its Brownian tree there."""

    def stage(t1):
        return sp.Stage(t1, [[0.0]], [[1.0]], G=[[[0.5]]], constraint=sp.Constraint([[1.0]], [1.0]))

    problem = sp.Problem([1.0], 12.0, (stage(24.0),))
    kw = dict(n_paths=4, dt=0.5, engine=sp.DiffraxEngine(), devices=jax.devices()[:1])
    first = sp.monte_carlo(sp.solve(problem), jax.random.key(0), **kw)
    for origin in (1e9, 1e16):
        run = sp.monte_carlo(sp.solve(_moved(problem, origin)), jax.random.key(0), **kw)
        assert float(run.cost_mean) == pytest.approx(float(first.cost_mean), rel=1e-12)
        np.testing.assert_allclose(run.mean, first.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(run.cov, first.cov, rtol=1e-12, atol=1e-12)


def test_saved_paths_are_made_before_the_run(robot_plan, monkeypatch):
    """A failure in making the saved paths comes before any chunk is simulated: it used
    to come after the whole run, which it lost."""
    from stochplan_jax._monte_carlo import _run

    plan, _ = robot_plan
    ran = []
    runner = _run.chunk_runner

    def counting(*args):
        run = runner(*args)
        return lambda *a: ran.append(1) or run(*a)

    def failing(*args):
        raise RuntimeError("saved paths failed")

    monkeypatch.setattr(_run, "chunk_runner", counting)
    monkeypatch.setattr(_run, "_saved_paths", failing)
    with pytest.raises(RuntimeError, match="saved paths failed"):
        sp.monte_carlo(plan, jax.random.key(0), n_paths=16, dt=0.5, save_paths=2)
    assert not ran
