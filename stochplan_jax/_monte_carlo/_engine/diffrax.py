"""The diffrax engine: each path is a `diffeqsolve` of the closed-loop SDE.

Slower than the Euler-Maruyama tables, but any diffrax SDE solver, step-size controller
and Brownian path can be used, and the solve is differentiable path by path. The paper's
SDE is Itô. A Stratonovich solver (Heun, Midpoint, SPaRK, ...) is given the Itô-to-
Stratonovich drift correction: for the diffusion $b(x) = \\sum_i x_i G_i$ it is linear,
$-\\frac12 \\sum_c D_c D_c x$ with $(D_c)_{ai} = (G_i)_{ac}$, so both kinds of solver
converge to the same (Itô) process.
"""

import diffrax as dfx
import jax
import jax.numpy as jnp

from ..._augmented import coefficient_source
from ..._closed_loop import closed_loop
from ..._solution import Plan
from .._tables import StageTable


def _drift(t, y, args):
    sol, source, lam, stratonovich = args
    x = y[:-1]
    c = source(t)
    loop = closed_loop(sol, c, t)
    z = jnp.concatenate([x] + ([] if lam is None else [lam]) + [jnp.ones((1,), x.dtype)])
    dx = loop.F @ z
    if stratonovich:
        D = jnp.transpose(c.G, (2, 1, 0))  # D[c] = (G_i)_{a c} as a matrix in (a, i)
        dx = dx - 0.5 * jnp.einsum("cab,cbi,i->a", D, D, x)
    return jnp.concatenate([dx, (z @ loop.cost @ z)[None]])


def _diffusion(t, y, args):
    _, source, _, _ = args
    x = y[:-1]
    b = jnp.einsum("i,iac->ac", x, source(t).G)
    return jnp.concatenate([b, jnp.zeros((1, b.shape[1]), b.dtype)])


def sde_paths(
    plan: Plan,
    tables: tuple[StageTable, ...],
    keys,
    *,
    paths: int,
    block: int,
    antithetic: bool,
    functionals: tuple,
    save: bool,
    engine,
):
    """Simulate `paths` closed-loop paths with `diffeqsolve`, one per path (vmapped).

    Arguments as [`simulate_paths`][], plus `engine`, the
    [`stochplan_jax.DiffraxEngine`][] whose diffrax options are used. Each path's
    Brownian motion is a `VirtualBrownianTree` over $[t_0, t_N]$ keyed by its block key
    and its index in the block; with `antithetic`, the second half of a block uses the
    first half's keys and negated increments. Functionals and saved states are
    evaluated on the fixed grid of the tables.
    """
    problem = plan.problem
    x0 = problem.x0
    if keys is None:  # the noise-free path
        path_keys, signs = None, jnp.ones((1,), x0.dtype)
    else:
        width = block // 2 if antithetic else block
        ks = jax.vmap(lambda k: jax.random.split(k, width))(keys)
        if antithetic:
            ks = jnp.concatenate([ks, ks], axis=1)
        path_keys = ks.reshape(-1)
        sign = jnp.concatenate([jnp.ones(width), -jnp.ones(width)]) if antithetic else None
        signs = (jnp.tile(sign, keys.shape[0]) if antithetic else jnp.ones(paths)).astype(x0.dtype)

    def one(key, sign):
        return _one_path(plan, tables, key, sign, functionals, save, engine)

    if path_keys is None:
        out = jax.vmap(lambda s: one(None, s))(signs)
    else:
        out = jax.vmap(one)(path_keys, signs)
    # paths first -> paths last, the layout of the Euler engine
    result = {
        "waypoints": [w.T for w in out["waypoints"]],
        "cost": out["cost"],
        "values": out["values"],
    }
    if save:
        result["x"] = jnp.moveaxis(out["x"], 0, -1)
        result["u"] = jnp.moveaxis(out["u"], 0, -1)
    return result


class _Signed(dfx.AbstractPath):
    """A Brownian path times a sign (the antithetic partner of a path)."""

    path: dfx.AbstractPath
    sign: jax.Array

    @property
    def t0(self):
        return self.path.t0

    @property
    def t1(self):
        return self.path.t1

    def evaluate(self, t0, t1=None, left=True, use_levy=False):
        out = self.path.evaluate(t0, t1, left, use_levy)
        return jax.tree.map(lambda a: self.sign * a, out)


def _one_path(plan, tables, key, sign, functionals, save, engine):
    problem = plan.problem
    x = problem.x0
    dtype = x.dtype
    d = problem.stages[0].d
    t0, tN = problem.t0, problem.stages[-1].t1
    stratonovich = isinstance(engine.solver, dfx.AbstractStratonovichSolver)
    tol = engine.tol_fraction * jnp.min(jnp.stack([t.h for t in tables]))
    bm = None
    if key is not None:
        bm = dfx.VirtualBrownianTree(
            t0, tN, tol=tol, shape=(d,), key=key, levy_area=engine.levy_area
        )
        bm = _Signed(bm, sign)
    cost = jnp.zeros((), dtype)
    fstate = tuple(f.init(t0, x) for f in functionals)
    waypoints, xs_saved, us_saved = [x], [x[None]], []
    lam = None
    for stage, sol, table in zip(problem.stages, plan.stages, tables, strict=True):
        source = coefficient_source(stage)
        if table.resets:
            Lam = table.multiplier_map
            lam = None if Lam is None else Lam @ jnp.concatenate([x, jnp.ones((1,), dtype)])
        elif lam is not None:  # held: the first p_k entries (precommitted: fewer ahead)
            p_k = 0 if sol.Nhat0 is None else sol.Nhat0.shape[1]
            lam = lam[:p_k] if p_k else None
        args = (sol, source, lam, stratonovich)
        ode = dfx.ODETerm(_drift)
        terms = ode if bm is None else dfx.MultiTerm(ode, dfx.ControlTerm(_diffusion, bm))
        # the right ends of the grid's steps; t0 + k h can round past t1 on the last one
        grid = jnp.minimum(table.ts + table.h, sol.t1)
        on_grid = bool(functionals) or save  # else save the end only: memory per path
        sol_sde = dfx.diffeqsolve(
            terms,
            engine.solver if bm is not None else dfx.Euler(),
            t0=sol.t0,
            t1=sol.t1,
            dt0=table.h,
            y0=jnp.concatenate([x, cost[None]]),
            args=args,
            saveat=dfx.SaveAt(ts=grid) if on_grid else dfx.SaveAt(t1=True),
            stepsize_controller=engine.stepsize_controller
            if bm is not None
            else dfx.ConstantStepSize(),
            max_steps=engine.max_steps_factor * table.ts.shape[0] + 16,
        )
        ys = sol_sde.ys  # (steps, n + 1), or (1, n + 1)
        if on_grid:
            fstate, xs_grid, us = _on_grid(table, functionals, fstate, x, lam, ys[:, :-1])
        x, cost = ys[-1, :-1], ys[-1, -1]
        if table.penalty is not None:
            w, Cp, beta = table.penalty
            res = Cp @ x - beta
            cost = cost + w * jnp.sum(res * res)
        waypoints.append(x)
        if save:
            xs_saved.append(xs_grid)
            us_saved.append(us)
    out = {
        "waypoints": waypoints,
        "cost": cost,
        "values": tuple(f.value(s) for f, s in zip(functionals, fstate, strict=True)),
    }
    if save:
        out["x"] = jnp.concatenate(xs_saved)
        out["u"] = jnp.concatenate(us_saved)
    return out


def _on_grid(table, functionals, fstate, x, lam, xs_grid):
    """The controls on the grid, and the functionals updated along the saved states."""
    dtype = x.dtype
    grid = table.ts + table.h
    x_left = jnp.concatenate([x[None], xs_grid[:-1]])
    steps = x_left.shape[0]
    held = [] if lam is None else [jnp.broadcast_to(lam, (steps, lam.shape[0]))]
    z_left = jnp.concatenate([x_left, *held, jnp.ones((steps, 1), dtype)], axis=1)
    us = jnp.einsum("jmz,jz->jm", table.Uu, z_left)

    def fstep(states, inp):
        t, xj, uj = inp
        new = tuple(f.step(t, xj, uj, table.h, s) for f, s in zip(functionals, states, strict=True))
        return new, None

    if functionals:
        fstate, _ = jax.lax.scan(fstep, fstate, (grid, xs_grid, us))
    return fstate, xs_grid, us
