"""The fast Euler-Maruyama engine: all paths of a chunk advance together, one step at a
time, with the policy read from precomputed tables.

The state is held as `(n, paths)`, paths on the last (vectorised) axis. For the small
dimensions of typical problems the products with the tables are written as sums of
broadcast rows rather than matrix products: XLA then fuses a whole step, normals
included, into a few loops over the paths instead of calling a matrix kernel per term.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .._tables import StageTable

_UNROLL = 16  # widest contraction written out term by term


def matvec(A: Float[Array, "r k"], z: Float[Array, "k P"]) -> Float[Array, "r P"]:
    """$A z$ for a small matrix and many columns."""
    if A.shape[1] > _UNROLL:
        return A @ z
    out = A[:, 0, None] * z[0]
    for l in range(1, A.shape[1]):
        out = out + A[:, l, None] * z[l]
    return out


def quadratic(C: Float[Array, "k k"], z: Float[Array, "k P"]) -> Float[Array, " P"]:
    """$z^T C z$ per column, for a small symmetric `C` (its upper triangle only)."""
    k = C.shape[0]
    if k > _UNROLL:
        return jnp.sum(z * (C @ z), axis=0)
    out = C[0, 0] * z[0] * z[0]
    for a in range(k):
        for b in range(a, k):
            if a or b:
                out = out + (C[a, b] if a == b else 2 * C[a, b]) * z[a] * z[b]
    return out


def noise(G: Float[Array, "n n d"], x: Float[Array, "n P"], dZ: Float[Array, "d P"], pattern=None):
    """$\\sum_i x_i G_i dZ$ for every path.

    `pattern`, if given, lists the `(i, a, c)` of the entries of `G` that may be nonzero
    (from a concrete `G`); the others are skipped.
    """
    n, _, d = G.shape
    if pattern is not None:
        rows = [jnp.zeros_like(x[0]) for _ in range(n)]
        for i, a, c in pattern:
            rows[a] = rows[a] + G[i, a, c] * (x[i] * dZ[c])
        return jnp.stack(rows)
    if n * d > 4 * _UNROLL:
        return jnp.einsum("iac,ip,cp->ap", G, x, dZ)
    out = jnp.zeros_like(x)
    for i in range(n):
        for c in range(d):
            out = out + G[i, :, c, None] * (x[i] * dZ[c])
    return out


def normals(keys: PRNGKeyArray, step, d: int, block: int, antithetic: bool, dtype):
    """Standard normals `(d, blocks * block)` for one step, drawn per block of paths.

    Block `b`'s normals depend on its key and the global step index only, so a path's
    noise does not depend on how the blocks are grouped into chunks or over devices.
    With `antithetic`, the second half of each block gets the negated first half.
    """
    width = block // 2 if antithetic else block

    def one(key):
        z = jax.random.normal(jax.random.fold_in(key, step), (d, width), dtype)
        return jnp.concatenate([z, -z], axis=1) if antithetic else z

    return jax.vmap(one, out_axes=1)(keys).reshape(d, -1)  # (d, blocks * block)


def simulate_paths(
    tables: tuple[StageTable, ...],
    x0: Float[Array, " n"],
    t0,
    keys: PRNGKeyArray | None,
    *,
    paths: int,
    block: int,
    antithetic: bool,
    functionals: tuple,
    save: bool,
):
    """Simulate `paths` closed-loop paths from `x0` by Euler-Maruyama.

    **Arguments:**

    - `tables`: the policy per stage, from [`stage_tables`][].
    - `x0`, `t0`: the initial state and time.
    - `keys`: one key per block of `block` paths (`paths = len(keys) * block`); None
      for the noise-free path.
    - `antithetic`: negate the normals of each block's second half.
    - `functionals`: [`AbstractPathFunctional`][] objects, updated after every step.
    - `save`: also return the state and control at every step.

    **Returns:**

    A dict: `"waypoints"` (the states at $t_0, \\ldots, t_N$, each `(n, paths)`),
    `"cost"` (`(paths,)`), `"values"` (one array per functional, paths first), and with
    `save`, `"x"` `(steps+1, n, paths)` and `"u"` `(steps, m, paths)`.
    """
    dtype = x0.dtype
    n = x0.shape[0]
    x = jnp.broadcast_to(x0[:, None], (n, paths))
    ones = jnp.ones((1, paths), dtype)
    cost = jnp.zeros((paths,), dtype)
    fstate = tuple(jax.vmap(f.init, in_axes=(None, 1))(t0, x) for f in functionals)
    waypoints, xs_saved, us_saved = [x], [x[None]], []
    lam = None
    step0 = 0
    for table in tables:
        if table.resets:
            Lam = table.multiplier_map
            lam = None if Lam is None else matvec(Lam, jnp.concatenate([x, ones]))
        elif lam is not None:  # held: the first p_k entries (precommitted: fewer ahead)
            p_k = table.F.shape[-1] - n - 1
            lam = lam[:p_k] if p_k else None
        G = table.G
        d = G.shape[-1]

        def body(carry, xs, table=table, lam=lam, d=d):
            x, cost, fstate, Z = carry
            j, t, F, Uu, C, Gj = xs
            Gj = table.G if table.constant_noise else Gj
            z = jnp.concatenate([x] + ([] if lam is None else [lam]) + [ones])
            h = table.h
            cost = cost + h * quadratic(C, z)
            x_new = x + h * matvec(F, z)
            if keys is not None:
                x_new = x_new + noise(Gj, x, jnp.sqrt(h) * Z, table.noise_pattern)
                # the next step's normals, drawn here so that they enter the next step
                # as a loop-carried buffer: XLA would otherwise fuse the generator into
                # each of the loops that read the normals, computing them n times over
                Z = normals(keys, j + 1, d, block, antithetic, dtype)
            u = matvec(Uu, z) if (functionals or save) else None
            fstate = tuple(
                jax.vmap(f.step, in_axes=(None, 1, 1, None, 0))(t + h, x_new, u, h, s)
                for f, s in zip(functionals, fstate, strict=True)
            )
            out = (x_new, u) if save else None
            return (x_new, cost, fstate, Z), out

        n_steps = table.ts.shape[0]
        idx = step0 + jnp.arange(n_steps)
        xs = (idx, table.ts, table.F, table.Uu, table.cost, None if table.constant_noise else G)
        Z = None if keys is None else normals(keys, step0, d, block, antithetic, dtype)
        x_start = x
        (x, cost, fstate, _), out = jax.lax.scan(body, (x, cost, fstate, Z), xs)
        step0 += n_steps
        if table.cost_end is not None:
            # the left-point sums above plus this end correction are the trapezoidal
            # rule: the left rule alone is off by (h/2)(f(t_k) - f(t_{k+1})), which
            # dominates the error where the control grows towards a waypoint
            held = [] if lam is None else [lam]
            z0, z1 = (jnp.concatenate([y, *held, ones]) for y in (x_start, x))
            end = quadratic(table.cost_end, z1) - quadratic(table.cost[0], z0)
            cost = cost + 0.5 * table.h * end
        if table.penalty is not None:
            w, Cp, beta = table.penalty
            res = matvec(Cp, x) - beta[:, None]
            cost = cost + w * jnp.sum(res * res, axis=0)
        waypoints.append(x)
        if save:
            xs_saved.append(out[0])
            us_saved.append(out[1])
    values = tuple(jax.vmap(f.value)(s) for f, s in zip(functionals, fstate, strict=True))
    result = {"waypoints": waypoints, "cost": cost, "values": values}
    if save:
        result["x"] = jnp.concatenate(xs_saved)
        result["u"] = jnp.concatenate(us_saved)
    return result
