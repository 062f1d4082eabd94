"""The strategy bases hold their callers to their contracts: a policy, a route method and
a Monte Carlo engine written from the base class alone (here) run in the entry points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax import examples

# -- policies --------------------------------------------------------------------------


class _Delegating(sp.AbstractPolicy):
    """A policy of the current state alone, written from `AbstractPolicy` only: the
    re-planning policy's closed loop and cutoff, under a name and traits of its own."""

    inner: sp.Replanning
    name = "delegating"
    holds_multiplier = False
    bounded_gain = False

    def loop(self, sol, c, offset):
        return self.inner.loop(sol, c, offset)

    def check(self, plan):
        self.inner.check(plan)

    def waypoint_cutoff(self):
        return self.inner.waypoint_cutoff()


def test_a_policy_from_the_base_class_alone(robot):
    """`moments` and `monte_carlo` read a policy through its traits, not its class: a
    stranger's policy with the re-planning policy's loop gives its numbers exactly (it
    failed before: both treated every policy but `Replanning` as holding a multiplier)."""
    plan = sp.solve(robot)
    mine = sp.moments(plan, policy=_Delegating(sp.Replanning(0.2)))
    ref = sp.moments(plan, policy=sp.Replanning(0.2))
    np.testing.assert_allclose(mine.expected_cost, ref.expected_cost, rtol=1e-13)
    np.testing.assert_allclose(mine.cov, ref.cov, rtol=1e-12, atol=1e-14)
    kw = dict(n_paths=64, dt=0.1, devices=jax.devices()[:1])
    a = sp.monte_carlo(plan, jax.random.key(0), policy=_Delegating(sp.Replanning()), **kw)
    b = sp.monte_carlo(plan, jax.random.key(0), policy=sp.Replanning(), **kw)
    assert float(a.cost_mean) == float(b.cost_mean)
    np.testing.assert_array_equal(a.mean, b.mean)
    # its trait is enforced: an unbounded gain needs an engine that supports it
    with pytest.raises(ValueError, match=r"`policy=_Delegating\(\)` runs on the `EulerMaruyama`.*DiffraxEngine"):
        sp.monte_carlo(plan, jax.random.key(0), policy=_Delegating(sp.Replanning()), engine=sp.DiffraxEngine(), **kw)


def test_the_cutoff_has_one_default():
    """`Replanning()`'s cutoff is `compare_policies`' default too (it was 1e-3 and 1e-2)."""
    import inspect

    default = inspect.signature(sp.compare_policies).parameters["replanning"].default
    assert default == sp.Replanning() and sp.Replanning().cutoff == 1e-2


# -- route methods ---------------------------------------------------------------------


class _Nearest(sp.AbstractRouteMethod):
    """Keep, after each node, the one tail of least cost-to-go at the node's reference
    state ($x_0$ moved onto the node): `Beam(1)` without its pruning first."""

    name = "nearest"

    def check(self, route):
        if len(route.stages) < 2:
            raise ValueError("`route` must have two stages for method 'nearest'.")

    def select(self, forms, C, alpha, x0hat):
        x0 = x0hat[:-1]
        xhat = np.append(x0 + np.linalg.pinv(C) @ (alpha - C @ x0), 1.0)
        return np.array([int(np.argmin(np.einsum("a,rab,b->r", xhat, forms, xhat)))])


def test_a_route_method_from_the_base_class_alone():
    """`search_route` runs a stranger's method through `check` and `select` (it failed
    before: the tails were selected by `isinstance`, and a new method fell into `Exact`'s
    pruning with its `pruning` and `rtol`, which it has not)."""
    route = examples.robot_route()
    mine = sp.search_route(route, method=_Nearest())
    beam = sp.search_route(route, method=sp.Beam(1))
    assert mine.route == beam.route and mine.method == _Nearest()
    assert float(mine.value) == pytest.approx(float(beam.value), rel=1e-12)
    assert mine.survivors == beam.survivors


# -- Monte Carlo engines ---------------------------------------------------------------


class PathByPath(sp.AbstractEngine):
    """An engine written from the base class and the table's documented fields only.

    Each stage is one scan over its steps, paths first, with its own normals
    (`normal(fold_in(key, step), (block, d))`, unlike `EulerMaruyama`'s) and the
    left-point rule for the running cost. It simulates every term of a table: the drift,
    the multiplier reset and hold, $\\sigma(x, u) = \\sum_i x_i G_i + \\sum_j u_j H_j +
    G_0$ with `G`, `H`, `G0` constant or per step, the penalties, and the saved state
    and control (padded with NaN to the widest stage's controls).
    """

    supports_replanning = False
    supports_branches = False
    blocks_per_device = 2

    def simulate(self, *, x0, t0, tables, keys, block, antithetic, functionals, save):
        if antithetic or functionals:
            raise ValueError("`PathByPath` simulates neither `antithetic` pairs nor `functionals`.")
        n_paths, n = keys.shape[0] * block, x0.shape[0]
        x = jnp.broadcast_to(x0, (n_paths, n))
        cost = jnp.zeros(n_paths, x0.dtype)
        waypoints, xs, us, lam, step = [x.T], [x.T[None]], [], None, 0
        ones = jnp.ones((n_paths, 1), x0.dtype)
        for tb in tables:
            if tb.segment_start:
                lam = None if tb.multiplier_map is None else jnp.concatenate([x, ones], 1) @ tb.multiplier_map.T
            elif lam is not None:
                lam = lam[:, : tb.F.shape[-1] - n - 1]
            steps = tb.ts.shape[0]

            def per_step(a, constant_ndim, steps=steps):  # a constant coefficient, per step
                return None if a is None else (a if a.ndim > constant_ndim else jnp.broadcast_to(a, (steps, *a.shape)))

            def one_step(carry, xs_, tb=tb, lam=lam):
                x, cost, step = carry
                F, Uu, cost_matrix, G, H, G0 = xs_
                z = jnp.concatenate([x] + ([] if lam is None or lam.shape[1] == 0 else [lam]) + [ones], 1)
                u = z @ Uu.T
                cost = cost + tb.h * jnp.einsum("pa,ab,pb->p", z, cost_matrix, z)
                b = jnp.einsum("pi,iac->pac", x, G)
                if H is not None:
                    b = b + jnp.einsum("pj,jac->pac", u, H)
                if G0 is not None:
                    b = b + G0
                d = G.shape[-1]
                dZ = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, step), (block, d)))(keys)
                x = x + tb.h * z @ F.T + jnp.sqrt(tb.h) * jnp.einsum("pac,pc->pa", b, dZ.reshape(n_paths, d))
                return (x, cost, step + 1), (x.T, u.T)

            inputs = (tb.F, tb.Uu, tb.cost, per_step(tb.G, 3), per_step(tb.H, 3), per_step(tb.G0, 2))
            (x, cost, step), (x_steps, u_steps) = jax.lax.scan(one_step, (x, cost, jnp.asarray(step)), inputs)
            if tb.penalty is not None:
                res = x @ tb.penalty.C.T - tb.penalty.beta
                cost = cost + tb.penalty.weight * jnp.sum(res * res, axis=1)
            waypoints.append(x.T)
            xs.append(x_steps)
            us.append(u_steps)
        if not save:
            return sp.SimulatedPaths(waypoints=tuple(waypoints), cost=cost, values=())
        m = max(u.shape[1] for u in us)
        us = [jnp.pad(u, ((0, 0), (0, m - u.shape[1]), (0, 0)), constant_values=jnp.nan) for u in us]
        return sp.SimulatedPaths(
            waypoints=tuple(waypoints), cost=cost, values=(), x=jnp.concatenate(xs), u=jnp.concatenate(us)
        )

    def bytes_per_path(self, *, n, nz, d, n_waypoints, steps):
        return 8 * (4 * nz + n * n_waypoints + d)


def every_term_problem():
    """n = 2, with every term of the problem class: a time-varying `G` (a function of
    time), control noise `H`, additive noise `G0`, cross terms `S`, `q`, `r`, `rho`; the
    first stage with m = 1 control and d = 1 noise, the second (a function-free one)
    with m = 2 and d = 2; a constraint on each."""
    rng = np.random.default_rng(21)

    def stage(t1, m, d, alpha):
        G_a, G_b = 0.3 * rng.standard_normal((2, 2, 2, d))
        Lf = 0.4 * rng.standard_normal((2 + m, 2 + m))
        big = Lf @ Lf.T
        return dict(
            t1=t1, A=0.4 * rng.standard_normal((2, 2)),
            B=rng.standard_normal((2, m)) + 0.3 * np.eye(2, m), G_a=G_a, G_b=G_b, H=0.3 * rng.standard_normal((m, 2, d)),
            G0=0.3 * rng.standard_normal((2, d)), Q=big[:2, :2], S=big[:2, 2:],
            R=big[2:, 2:] + np.eye(m), q=0.2 * rng.standard_normal(2),
            r=0.2 * rng.standard_normal(m), rho=0.1,
            constraint=sp.Constraint(rng.standard_normal((1, 2)), [alpha]),
        )

    first, second = stage(0.6, 1, 1, 0.5), stage(1.2, 2, 2, -0.3)
    G_a, G_b = first.pop("G_a"), first.pop("G_b")
    first["G"] = lambda t: jnp.asarray(G_a) + t * jnp.asarray(G_b)  # varies in time
    second["G"] = second.pop("G_a")
    del second["G_b"]
    stages = tuple(sp.Stage(**s) for s in (first, second))
    return sp.Problem([1.0, -0.5], 0.0, stages)


@pytest.mark.extended  # a class-wide study that compiles programs of its own
@pytest.mark.parametrize("engine", [sp.EulerMaruyama(), sp.DiffraxEngine(), PathByPath()], ids=lambda e: e.name)
def test_every_engine_holds_the_whole_problem_class(engine):
    """The engine contract (`AbstractEngine`: an engine simulates the whole of each
    table), for the shipped engines and the one above: against the exact moments on a
    problem with every term, whose stages differ in their noise dimension d and their
    number of controls m, with saved paths: within 4 standard errors
    (`check_monte_carlo`; at dt = 0.02 and 2048 paths the largest |z| is 1.6
    (Euler-Maruyama) and 2.6 (diffrax), at dt = 0.01 1.0 and 2.5: the step bias is
    below the standard errors). The diffrax engine crashed on the d that differs (its
    one Brownian motion had the first stage's d), and a saved run on the m that differs
    (the stages' controls were concatenated as they were); the test file's engine of
    before, which ignored `H`, `G0` and a `G` that varies, fails it."""
    plan = sp.solve(every_term_problem())
    mom = sp.moments(plan)
    mc = sp.monte_carlo(
        plan, jax.random.key(3), n_paths=2048, dt=0.02, engine=engine, save_paths=3,
        devices=jax.devices()[:1],
    )
    check = sp.check_monte_carlo(mc, mom, warn=False)
    assert not check.flagged, check.message
    assert mc.steps == (30, 30)
    # u: (K, T, widest m); the first stage has no second control (NaN), the second has both
    assert mc.paths.x.shape == (3, 61, 2) and mc.paths.u.shape == (3, 60, 2)
    u = np.asarray(mc.paths.u)
    assert np.isnan(u[:, :30, 1]).all() and np.isfinite(u[:, :30, 0]).all()
    assert np.isfinite(u[:, 30:]).all()
    assert np.isfinite(np.asarray(mc.paths.x)).all()
