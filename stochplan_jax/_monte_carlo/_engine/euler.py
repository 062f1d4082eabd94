"""The fast Euler-Maruyama engine: all paths of a chunk advance together, one step at a
time, with the policy read from precomputed tables.

The state is held as `(n, paths)`, paths on the last (vectorised) axis. For the small
dimensions of typical problems the products with the tables are written as sums of
broadcast rows rather than matrix products: XLA then fuses a whole step, normals
included, into a few loops over the paths instead of calling a matrix kernel per term.
A branched table's matrices are gathered per path (`(r, k, paths)`); the same sums
then apply entry by entry.
"""

import dataclasses
import functools
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Key

from .._tables import StageTable, scan_run, table_runs
from .base import AbstractEngine, SimulatedPaths, saved_controls

_UNROLL = 16  # widest contraction written out term by term


def matvec(A: Float[Array, "r k *P"], z: Float[Array, "k P"]) -> Float[Array, "r P"]:
    """$A z$ for a small matrix (or one per path, on a last axis) and many columns."""
    per_path = A.ndim == 3
    if A.shape[1] > _UNROLL:
        return jnp.einsum("rkp,kp->rp", A, z) if per_path else A @ z
    col = (lambda l: A[:, l]) if per_path else (lambda l: A[:, l, None])
    # row l of z as (1, P): the same rank as the column, no implicit rank promotion
    out = col(0) * z[0:1]
    for l in range(1, A.shape[1]):
        out = out + col(l) * z[l : l + 1]
    return out


def quadratic(C: Float[Array, "k k *P"], z: Float[Array, "k P"]) -> Float[Array, " P"]:
    """$z^T C z$ per column, for a small symmetric `C` (or one per path; upper triangle)."""
    k = C.shape[0]
    if k > _UNROLL:
        return jnp.sum(z * matvec(C, z), axis=0)
    out = C[0, 0] * z[0] * z[0]
    for a in range(k):
        for b in range(a, k):
            if a or b:
                out = out + (C[a, b] if a == b else 2 * C[a, b]) * z[a] * z[b]
    return out


def noise(G: Float[Array, "k n d"], x: Float[Array, "k P"], dZ: Float[Array, "d P"], pattern=None):
    """$\\sum_i x_i G_i dZ$ for every path (`x`: the state, or the control with `H`).

    `pattern`, if given, lists the `(i, a, c)` of the entries of `G` that may be nonzero
    (from a concrete `G`); the others are skipped.
    """
    k, n, d = G.shape
    if pattern is not None:
        rows = [jnp.zeros_like(x[0]) for _ in range(n)]
        for i, a, c in pattern:
            rows[a] = rows[a] + G[i, a, c] * (x[i] * dZ[c])
        return jnp.stack(rows)
    if k * d > 4 * _UNROLL:
        return jnp.einsum("iac,ip,cp->ap", G, x, dZ)
    out = jnp.zeros((n, x.shape[1]), x.dtype)
    for i in range(k):
        for c in range(d):
            out = out + G[i, :, c, None] * (x[i] * dZ[c])[None, :]
    return out


NORMALS = ("float32", "float64")


def normals(keys: Key[Array, " b"], step, d: int, block: int, antithetic: bool, dtype, drawn=None):
    """Standard normals `(d, blocks * block)` for one step, drawn per block of paths.

    The library's one noise scheme. Block `b`'s normals depend on its key and the
    global step index only, so a path's noise does not depend on how the blocks are
    grouped into chunks or over devices. With `antithetic`, the second half of each
    block gets the negated first half. They are drawn in `drawn` (default: `dtype`) and
    returned in `dtype`.
    """
    width = block // 2 if antithetic else block
    drawn = dtype if drawn is None else drawn

    def one(key):
        z = jax.random.normal(jax.random.fold_in(key, step), (d, width), drawn).astype(dtype)
        return jnp.concatenate([z, -z], axis=1) if antithetic else z

    return jax.vmap(one, out_axes=1)(keys).reshape(d, -1)  # (d, blocks * block)


def _per_path(M, sel: Int[Array, " P"] | None):
    """A table entry for every path: `M` itself, or branch `sel[p]` of `M`, paths last."""
    if sel is None:
        return M
    return jnp.moveaxis(jnp.take(M, sel, axis=0), 0, -1)


class EulerMaruyama(AbstractEngine):
    """Fixed-step Euler-Maruyama with the policy tabulated on the grid (the default).

    All paths of a chunk advance together, paths on the vectorised axis; the gains,
    drift and cost matrices are computed once per step for all paths, and the normals
    are drawn per step for a whole chunk. Weak order 1 in the step size. The running
    cost is summed by the trapezoidal rule on the grid (the re-planning policy, whose
    gain is unbounded at a waypoint, by the left-point rule). Use it for throughput: it
    is the fastest way to simulate many paths.

    **Arguments:**

    - `normals`: the precision the Brownian increments' standard normals are drawn in
      (threefry bits through the inverse error function), before they are converted to
      the state's dtype. `"float32"` (the default) draws them about twice as fast as
      float64. They have float32 resolution, and their tails end near 5.3 standard
      deviations (beyond which lies a probability of $10^{-7}$), which no Monte Carlo
      estimate resolves: the tests check the increments' moments and distribution at
      $10^6$ draws, and the estimates at $10^6$ paths against the exact moments of the
      scheme.
      `"float64"` draws them in the state's dtype: the library's generator before this
      option, whose runs it reproduces. A float32 state always draws float32 normals.
    """

    normals: Literal["float32", "float64"] = eqx.field(default="float32", static=True)

    def __check_init__(self):
        if self.normals not in NORMALS:
            raise ValueError(
                f"`EulerMaruyama(normals=...)` must be one of {NORMALS}; got {self.normals!r}."
            )

    supports_replanning = True
    supports_branches = True
    blocks_per_device = 32
    supports_nonlinear = True

    @property
    def name(self) -> str:
        """The class name and the normals' precision (recorded in results)."""
        return f"EulerMaruyama(normals={self.normals!r})"

    def simulate(
        self, *, x0, t0, tables, keys, block, antithetic, functionals, save
    ) -> SimulatedPaths:
        drawn = jnp.float32 if self.normals == "float32" else x0.dtype
        return _simulate(x0, t0, tables, keys, block, antithetic, functionals, save, drawn)

    def bytes_per_path(self, *, n, nz, d, n_waypoints, steps):
        return 8 * 4 * (4 * nz + n * n_waypoints + 3 * d + 8)


def _simulate(
    x0: Float[Array, " n"],
    t0,
    tables: tuple[StageTable, ...],
    keys: Key[Array, " b"],
    block: int,
    antithetic: bool,
    functionals: tuple,
    save: bool,
    drawn=None,
) -> SimulatedPaths:
    """The Euler-Maruyama kernel of [`EulerMaruyama.simulate`][] (arguments as there;
    `drawn`: the dtype the normals are drawn in, default the state's)."""
    dtype = x0.dtype
    n = x0.shape[0]
    paths = keys.shape[0] * block
    x = jnp.broadcast_to(x0[:, None], (n, paths))
    cost = jnp.zeros((paths,), dtype)
    fstate = tuple(jax.vmap(f.init, in_axes=(None, 1))(t0, x) for f in functionals)
    waypoints, xs_saved, us_saved, branches = [x], [x[None]], [], []
    lam = None
    sel = jnp.zeros((paths,), jnp.int32)
    step0 = 0
    one = functools.partial(
        _stage,
        keys=keys,
        block=block,
        antithetic=antithetic,
        functionals=functionals,
        save=save,
        drawn=drawn,
    )
    for run in table_runs(tables):
        if len(run) > 1:
            # a run of one structure: one scan over its stages, so that compile time
            # does not grow with their number (the noise still follows the global step)
            def f(carry, item):
                table, first_step = item
                x, cost, fstate = carry
                x, cost, fstate, lam, out = one(x, cost, fstate, None, table, first_step, None)
                return (x, cost, fstate), (x, lam, out)

            counts = [tables[k].ts.shape[0] for k in run]
            firsts = step0 + np.cumsum([0, *counts[:-1]])
            # without `policy` (for engines that step in continuous time: this one reads
            # only the grid), which may differ between the run's stages in its functions
            # of time and holds the dense solutions, which the scan would copy
            items = [
                (dataclasses.replace(tables[k], policy=None), jnp.asarray(s))
                for k, s in zip(run, firsts, strict=True)
            ]
            (x, cost, fstate), (xs, lams, outs) = scan_run(f, (x, cost, fstate), items)
            waypoints.extend(xs[i] for i in range(len(run)))
            lam = None if lams is None else lams[-1]
            step0 += sum(counts)
            if save:
                xs_saved.append(outs[0].reshape(-1, *outs[0].shape[2:]))
                us_saved.append(outs[1].reshape(-1, *outs[1].shape[2:]))
            continue
        table = tables[run[0]]
        here = None
        if table.branching is not None:
            ones = jnp.ones((1, paths), dtype)
            sel = table.branching.select(jnp.concatenate([x, ones]), sel).astype(jnp.int32)
            branches.append(sel)
            here = sel
        x, cost, fstate, lam, out = one(x, cost, fstate, lam, table, step0, here)
        step0 += table.ts.shape[0]
        waypoints.append(x)
        if save:
            xs_saved.append(out[0])
            us_saved.append(out[1])
    values = tuple(jax.vmap(f.value)(s) for f, s in zip(functionals, fstate, strict=True))
    return SimulatedPaths(
        waypoints=tuple(waypoints),
        cost=cost,
        values=values,
        branches=tuple(branches) if branches else None,
        x=jnp.concatenate(xs_saved) if save else None,
        u=saved_controls(us_saved) if save else None,
    )


def _stage(
    x, cost, fstate, lam, table, step0, here, *, keys, block, antithetic, functionals, save, drawn
):
    """One stage of the kernel: `(x, cost, fstate, lam, saved)` at its end.

    `lam` is the multiplier held from the previous stage (None if none); `step0` the
    global index of the stage's first step (traced inside a run's scan); `here` each
    path's branch, or None.
    """
    dtype = x.dtype
    n, paths = x.shape
    ones = jnp.ones((1, paths), dtype)
    model = table.model

    def planned(x, at: int):
        """The plan's state: `x` itself, or its deviation from the nominal at grid
        point `at` (a nonlinear model's table)."""
        return x if model is None else model.deviation(x, model.xbar[at])

    if table.segment_start:
        Lam = table.multiplier_map
        xi = planned(x, 0)
        lam = None if Lam is None else matvec(_per_path(Lam, here), jnp.concatenate([xi, ones]))
    elif lam is not None:  # held: the first p_k entries (precommitted: fewer ahead)
        p_k = table.F.shape[-1] - n - 1
        lam = lam[:p_k] if p_k else None
    held = [] if lam is None else [lam]
    G = table.G
    d = G.shape[-1] if model is None else model.d

    def body(carry, xs):
        x, cost, fstate, Z = carry
        j, t, F, Uu, C, Gj, Hj, G0j, xb, ub = xs
        F, Uu, C = (_per_path(M, here) for M in (F, Uu, C))
        if table.constant_noise:
            Gj, Hj, G0j = table.G, table.H, table.G0
        h = table.h
        dZ = jnp.sqrt(h) * Z
        if model is not None:  # the model's own drift, noise and cost (see ModelTable)
            z = jnp.concatenate([model.deviation(x, xb), *held, ones])
            u = ub[:, None] + matvec(Uu, z)
            cost = cost + h * model.running_cost(t, x, u)
            x_new = x + h * model.rate(t, x, u) + model.noise(t, x, u, dZ)
        else:
            z = jnp.concatenate([x, *held, ones])
            cost = cost + h * quadratic(C, z)
            x_new = x + h * matvec(F, z)
            u = matvec(Uu, z) if (functionals or save or Hj is not None) else None
            x_new = x_new + noise(Gj, x, dZ, table.noise_pattern)
            if Hj is not None:  # control-dependent noise: sum_j u_j H_j dZ
                x_new = x_new + noise(Hj, u, dZ)
            if G0j is not None:  # additive noise: G0 dZ
                x_new = x_new + matvec(G0j, dZ)
        # the next step's normals, drawn here so that they enter the next step as a
        # loop-carried buffer: XLA would otherwise fuse the generator into each of
        # the loops that read the normals, computing them n times over
        Z = normals(keys, j + 1, d, block, antithetic, dtype, drawn)
        fstate = tuple(
            jax.vmap(f.step, in_axes=(None, 1, 1, None, 0))(t + h, x_new, u, h, s)
            for f, s in zip(functionals, fstate, strict=True)
        )
        out = (x_new, u) if save else None
        return (x_new, cost, fstate, Z), out

    n_steps = table.ts.shape[0]
    idx = step0 + jnp.arange(n_steps)
    per_step = (None, None, None) if table.constant_noise else (G, table.H, table.G0)
    nominal = (None, None) if model is None else (model.xbar[:-1], model.ubar[:-1])
    xs = (idx, table.ts, table.F, table.Uu, table.cost, *per_step, *nominal)
    Z = normals(keys, step0, d, block, antithetic, dtype, drawn)
    x_start = x
    (x, cost, fstate, _), out = jax.lax.scan(body, (x, cost, fstate, Z), xs)
    if table.cost_end is not None:
        # the left-point sums above plus this end correction are the trapezoidal
        # rule: the left rule alone is off by (h/2)(f(t_k) - f(t_{k+1})), which
        # dominates the error where the control grows towards a waypoint
        z0, z1 = (
            jnp.concatenate([planned(y, at), *held, ones]) for y, at in ((x_start, 0), (x, -1))
        )
        if model is not None:
            t_end = table.ts[-1] + table.h
            u0 = model.ubar[0][:, None] + matvec(table.Uu[0], z0)
            u1 = model.ubar[-1][:, None] + matvec(model.Uu_end, z1)
            end = model.running_cost(t_end, x, u1) - model.running_cost(table.ts[0], x_start, u0)
        else:
            C0 = _per_path(table.cost[0], here)
            end = quadratic(_per_path(table.cost_end, here), z1) - quadratic(C0, z0)
        cost = cost + 0.5 * table.h * end
    if table.penalty is not None:
        pen = table.penalty
        beta = pen.beta[here].T if here is not None else pen.beta[:, None]
        res = matvec(pen.C, x) - beta
        cost = cost + pen.weight * jnp.sum(res * res, axis=0)
    return x, cost, fstate, lam, out
