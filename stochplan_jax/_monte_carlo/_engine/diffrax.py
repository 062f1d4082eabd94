"""The diffrax engine: each path is a `diffeqsolve` of the closed-loop SDE.

Slower than the Euler-Maruyama tables, but any diffrax SDE solver, step-size controller
and Brownian path can be used, and the solve is differentiable path by path. The paper's
SDE is Itô. A Stratonovich solver (Heun, Midpoint, SPaRK, ...) is given the Itô-to-
Stratonovich drift correction $-\\frac12 \\sum_c J_c \\sigma_c$, where $\\sigma_c$ is column
$c$ of the closed-loop diffusion $\\sigma(x, u(x)) = \\sum_i x_i G_i + \\sum_j u_j H_j + G_0$
and $(J_c)_{ai} = (G_i)_{ac} + \\sum_j (H_j)_{ac} (U_u)_{ji}$ its Jacobian in $x$ (the
control is affine in $x$), so both kinds of solver converge to the same (Itô) process.
"""

import math
import numbers

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from ..._checks import checked_count
from .._tables import StageTable
from .base import AbstractEngine, SimulatedPaths, saved_controls


class DiffraxEngine(AbstractEngine):
    """Each path solved by `diffrax.diffeqsolve` with a `VirtualBrownianTree`.

    Pick it to use another SDE solver (e.g. `diffrax.ItoMilstein()`, or a Stratonovich
    solver such as `diffrax.Heun()`, which gets the Itô correction automatically), an
    adaptive step (`stepsize_controller=diffrax.PIDController(...)`, with a solver that
    has an error estimate), or to differentiate through each path's solve. It is much
    slower per path than [`stochplan_jax.EulerMaruyama`][] and its Brownian paths are
    different draws, so the two engines agree in distribution, not path by path. It
    reads each stage's policy in continuous time (`StageTable.policy`), so it runs the
    plan's optimal policy only (not the re-planning policy, nor branched tables).

    **Arguments:**

    - `solver`: a diffrax SDE solver (default `diffrax.Euler()`).
    - `stepsize_controller`: default `diffrax.ConstantStepSize()` (steps of `dt`).
    - `levy_area`: the Brownian path's Lévy area (some solvers need
      `diffrax.SpaceTimeLevyArea`).
    - `tol_fraction`: the Brownian tree's tolerance, as a fraction of the step, in
      (0, 0.5] (0.5, the default, is the coarsest the library checks).
    - `max_steps_factor`: at most this many steps per grid step.
    """

    solver: dfx.AbstractSolver = dfx.Euler()
    stepsize_controller: dfx.AbstractStepSizeController = dfx.ConstantStepSize()
    levy_area: type = eqx.field(static=True, default=dfx.BrownianIncrement)
    tol_fraction: float = eqx.field(static=True, default=0.5)
    max_steps_factor: int = eqx.field(static=True, default=16)

    def __check_init__(self):
        # a negative tolerance made the Brownian tree bisect for ever, and a NaN one, or
        # one coarser than the step, gave other statistics without a word
        if not isinstance(self.solver, dfx.AbstractSolver):
            raise ValueError(
                "`DiffraxEngine(solver=...)` must be a diffrax solver, e.g. "
                f"`diffrax.Euler()`; got {self.solver!r} ({type(self.solver).__name__})."
            )
        if not isinstance(self.stepsize_controller, dfx.AbstractStepSizeController):
            raise ValueError(
                "`DiffraxEngine(stepsize_controller=...)` must be a diffrax step-size "
                f"controller, e.g. `diffrax.ConstantStepSize()`; got {self.stepsize_controller!r}."
            )
        if not (
            isinstance(self.levy_area, type)
            and issubclass(self.levy_area, dfx.AbstractBrownianIncrement)
        ):
            raise ValueError(
                "`DiffraxEngine(levy_area=...)` must be a diffrax Brownian increment class, "
                f"e.g. `diffrax.BrownianIncrement` or `diffrax.SpaceTimeLevyArea`; got "
                f"{self.levy_area!r}."
            )
        tol = self.tol_fraction
        if (
            isinstance(tol, bool)
            or not isinstance(tol, numbers.Real)
            or not math.isfinite(tol)
            or not 0 < tol <= 0.5
        ):
            raise ValueError(
                "`DiffraxEngine(tol_fraction=...)` must be a number in (0, 0.5]: the "
                "Brownian tree resolves each step to this fraction of it (0.5, the "
                f"default, is the coarsest the library checks); got {tol!r}."
            )
        checked_count(self.max_steps_factor, "DiffraxEngine(max_steps_factor=...)")

    supports_replanning = False
    supports_branches = False
    blocks_per_device = 4

    def simulate(
        self, *, x0, t0, tables, keys, block, antithetic, functionals, save
    ) -> SimulatedPaths:
        if any(t.policy is None for t in tables):
            raise ValueError(
                "`DiffraxEngine` needs each stage's policy in continuous time; these "
                "tables have none (the re-planning policy, or branched tables): use "
                "`EulerMaruyama()`."
            )
        return _simulate(self, x0, t0, tables, keys, block, antithetic, functionals, save)

    def bytes_per_path(self, *, n, nz, d, n_waypoints, steps):
        return 8 * 8 * ((n + 1) * (steps + 8) + 16 * nz * nz + n * n_waypoints)


def _z(x, lam):
    return jnp.concatenate([x] + ([] if lam is None else [lam]) + [jnp.ones((1,), x.dtype)])


def _drift(offset, y, args):
    """The drift, at `offset` into the stage (each stage is solved in its own time)."""
    policy, lam, stratonovich = args
    x = y[:-1]
    loop = policy.closed_loop(offset)
    z = _z(x, lam)
    dx = loop.F @ z
    if stratonovich:
        n = x.shape[0]
        c = policy.coefficients(offset)
        J = jnp.transpose(c.G, (2, 1, 0))  # J[c] = (G_i)_{a c} in (a, i)
        if c.H is not None:
            J = J + jnp.einsum("jac,ji->cai", c.H, loop.Uu[:, :n])
        b = policy.diffusion(offset, x, loop.Uu @ z)
        dx = dx - 0.5 * jnp.einsum("cai,ic->a", J, b)
    return jnp.concatenate([dx, (z @ loop.cost @ z)[None]])


def _diffusion(offset, y, args):
    policy, lam, _ = args
    x = y[:-1]
    has_H = policy.coefficients(offset).H is not None
    u = policy.closed_loop(offset).Uu @ _z(x, lam) if has_H else None
    b = policy.diffusion(offset, x, u)
    return jnp.concatenate([b, jnp.zeros((1, b.shape[1]), b.dtype)])


def _simulate(engine, x0, t0, tables, keys, block, antithetic, functionals, save) -> SimulatedPaths:
    """Simulate the paths with `diffeqsolve`, one per path (vmapped).

    Each path's Brownian motion is a `VirtualBrownianTree` over the time since $t_0$,
    $[0, t_N - t_0]$, keyed by its block key and its index in the block; with
    `antithetic`, the second half of a block uses the first half's keys and negated
    increments. Each stage is solved in its own time, the offset from its start, and
    reads the tree from the stage's start on (`_StageNoise`): so the paths do not
    depend on where the time origin lies, but for the rounding of the times
    themselves. Functionals and saved states are evaluated on the fixed grid of the
    tables.
    """
    width = block // 2 if antithetic else block
    ks = jax.vmap(lambda k: jax.random.split(k, width))(keys)
    if antithetic:
        ks = jnp.concatenate([ks, ks], axis=1)
    path_keys = ks.reshape(-1)
    paths = keys.shape[0] * block
    sign = jnp.concatenate([jnp.ones(width), -jnp.ones(width)]) if antithetic else None
    signs = (jnp.tile(sign, keys.shape[0]) if antithetic else jnp.ones(paths)).astype(x0.dtype)

    def one(key, sign):
        return _one_path(engine, x0, t0, tables, key, sign, functionals, save)

    out = jax.vmap(one)(path_keys, signs)
    # paths first -> paths last, the layout of the Euler engine
    return SimulatedPaths(
        waypoints=tuple(w.T for w in out["waypoints"]),
        cost=out["cost"],
        values=out["values"],
        x=jnp.moveaxis(out["x"], 0, -1) if save else None,
        u=jnp.moveaxis(out["u"], 0, -1) if save else None,
    )


class _StageNoise(dfx.AbstractPath):
    """A path's Brownian motion seen from a stage: in the stage's own time (the offset
    from its start `start`, itself a time since $t_0$), its first `d` components (the
    stage's noise dimension; the tree has the widest stage's), times a sign (the
    antithetic partner of a path)."""

    path: dfx.AbstractPath
    start: jax.Array
    sign: jax.Array
    d: int = eqx.field(static=True)

    @property
    def t0(self):
        return self.path.t0 - self.start

    @property
    def t1(self):
        return self.path.t1 - self.start

    def _time(self, offset):
        # the last stage's end, start + length, may round past the tree's end
        return None if offset is None else jnp.minimum(self.start + offset, self.path.t1)

    def evaluate(self, t0, t1=None, left=True, use_levy=False):
        out = self.path.evaluate(self._time(t0), self._time(t1), left, use_levy)
        # W (and a Levy area's H, K) per component; a Levy area's `dt` is a scalar,
        # neither cut nor signed
        return jax.tree.map(lambda a: a if a.ndim == 0 else self.sign * a[: self.d], out)


def _one_path(engine, x0, t0, tables: tuple[StageTable, ...], key, sign, functionals, save):
    x = x0
    dtype = x.dtype
    # one tree for the whole path, as wide as the widest stage's noise: a stage with
    # fewer noise dimensions reads its first components (`_StageNoise`)
    d = max(t.G.shape[-1] for t in tables)
    horizon = tables[-1].policy.solution.t1 - t0
    stratonovich = isinstance(engine.solver, dfx.AbstractStratonovichSolver)
    tol = engine.tol_fraction * jnp.min(jnp.stack([t.h for t in tables]))
    bm = dfx.VirtualBrownianTree(
        jnp.zeros_like(horizon), horizon, tol=tol, shape=(d,), key=key, levy_area=engine.levy_area
    )
    cost = jnp.zeros((), dtype)
    fstate = tuple(f.init(t0, x) for f in functionals)
    waypoints, xs_saved, us_saved = [x], [x[None]], []
    lam = None
    for table in tables:
        sol = table.policy.solution
        if table.segment_start:
            Lam = table.multiplier_map
            lam = None if Lam is None else Lam @ jnp.concatenate([x, jnp.ones((1,), dtype)])
        elif lam is not None:  # held: the first p_k entries (precommitted: fewer ahead)
            p_k = table.F.shape[-1] - x.shape[0] - 1
            lam = lam[:p_k] if p_k else None
        args = (table.policy, lam, stratonovich)
        ode = dfx.ODETerm(_drift)
        noise = _StageNoise(bm, sol.t0 - t0, sign, table.G.shape[-1])
        terms = dfx.MultiTerm(ode, dfx.ControlTerm(_diffusion, noise))
        # the stage in its own time: [0, L], its grid's right ends j h (the last can
        # round past L)
        length = sol.t1 - sol.t0
        steps = table.ts.shape[0]
        grid = jnp.minimum(table.h * jnp.arange(1, steps + 1, dtype=dtype), length)
        on_grid = bool(functionals) or save  # else save the end only: memory per path
        sol_sde = dfx.diffeqsolve(
            terms,
            engine.solver,
            t0=jnp.zeros_like(length),
            t1=length,
            dt0=table.h,
            y0=jnp.concatenate([x, cost[None]]),
            args=args,
            saveat=dfx.SaveAt(ts=grid) if on_grid else dfx.SaveAt(t1=True),
            stepsize_controller=engine.stepsize_controller,
            max_steps=int(engine.max_steps_factor) * steps + 16,
        )
        ys = sol_sde.ys  # (steps, n + 1), or (1, n + 1)
        if on_grid:
            fstate, xs_grid, us = _on_grid(table, functionals, fstate, x, lam, ys[:, :-1])
        x, cost = ys[-1, :-1], ys[-1, -1]
        if table.penalty is not None:
            pen = table.penalty
            res = pen.C @ x - pen.beta
            cost = cost + pen.weight * jnp.sum(res * res)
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
        out["u"] = saved_controls(us_saved)  # (steps, m): stages may differ in m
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
