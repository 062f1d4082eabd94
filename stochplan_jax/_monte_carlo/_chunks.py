"""One chunk of a run: simulate its blocks with the engine and reduce them to sums.

The per-path quantities are, per waypoint, the state and the constrained output
$(x, C x)$, and the scalars (the cost, then every functional's entries). Each is
recorded relative to a shift (see `_statistics`): the values of the run's first path
(block 0, path 0), which the first chunk takes from its own paths and hands back, and
every later chunk is given. So no separate program simulates a reference path.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key, PRNGKeyArray

from ._engine.base import AbstractEngine, SimulatedPaths
from ._layout import BLOCK
from ._statistics import HostArray, Sums, unit_sums
from ._tables import StageTable


class ChunkSpec(eqx.Module):
    """What identifies a compiled chunk program (every field static)."""

    engine: AbstractEngine = eqx.field(static=True)
    functionals: tuple = eqx.field(static=True)  # ((name, functional), ...)
    units_per_path: int = eqx.field(static=True)
    key_impl: str = eqx.field(static=True)


class RunInputs(eqx.Module):
    """The arrays every chunk of a run reads."""

    x0: Float[Array, " n"]
    t0: Float[Array, ""]
    tables: tuple[StageTable, ...]
    outputs: tuple[Float[Array, "_ n"] | None, ...]  # C_k of each stage's constraint (p_k rows)
    key_data: Array
    n_units: Int[Array, ""]


class Shifts(eqx.Module):
    """The run's first path's quantities: per waypoint `(x, C x)`, and the scalars."""

    # device arrays, or numpy on the host (where the run keeps them between chunks)
    waypoints: tuple[Float[HostArray, " _"], ...]  # one size per waypoint: n + p_k
    scalars: Float[HostArray, " s"]


class ChunkSums(eqx.Module):
    """The sums of one chunk (or of a whole run): per waypoint, and of the scalars."""

    waypoints: tuple[Sums, ...]
    scalars: Sums


def block_keys(key: PRNGKeyArray, block_ids: Int[Array, " b"]) -> Key[Array, " b"]:
    """The key of each block: `fold_in(key, b)` (the library's one keying of paths)."""
    return jax.vmap(lambda b: jax.random.fold_in(key, b))(block_ids)


def quantities(outputs, paths: SimulatedPaths):
    """Per waypoint `(x, C x)` and the scalars `(cost, functionals...)`, paths last."""
    wps = [paths.waypoints[0]]
    for C, x in zip(outputs, paths.waypoints[1:], strict=True):
        wps.append(x if C is None else jnp.concatenate([x, C @ x]))
    n = paths.cost.shape[0]
    scalars = [paths.cost[None]] + [v.reshape(n, -1).T for v in paths.values]
    return tuple(wps), jnp.concatenate(scalars)


def _simulate(inputs: RunInputs, spec: ChunkSpec, keys, save: bool) -> SimulatedPaths:
    return spec.engine.simulate(
        x0=inputs.x0,
        t0=inputs.t0,
        tables=inputs.tables,
        keys=keys,
        block=BLOCK,
        antithetic=spec.units_per_path == 2,
        functionals=tuple(f for _, f in spec.functionals),
        save=save,
    )


def group(v, q: int):
    """`(k, paths)` -> `(k, q, units)`: the `q` paths of each unit of a block on axis 1."""
    k, paths = v.shape
    v = v.reshape(k, paths // BLOCK, q, BLOCK // q)
    return jnp.moveaxis(v, 2, 1).reshape(k, q, -1)


def chunk_sums(
    inputs: RunInputs,
    block_ids: Int[Array, " b"],
    shifts: Shifts,
    first: Bool[Array, ""],
    spec: ChunkSpec,
    axis: str | None = None,
) -> tuple[ChunkSums, Shifts]:
    """Simulate the blocks `block_ids` and reduce them to sums (psum'd over `axis`).

    **Arguments:**

    - `inputs`: the run's arrays.
    - `block_ids`: the blocks of this chunk (or of this device's share of it).
    - `shifts`: the run's shift, as the first chunk returned it (ignored when `first`).
    - `first`: whether this is the run's first chunk, whose first block is block 0: its
      path 0 gives the shift (on a mesh, from the first device's share).
    - `spec`: the engine, functionals and pairing.
    - `axis`: the mesh axis to sum over, inside `shard_map`; None on one device.

    **Returns:**

    `(sums, shifts)`: the [`ChunkSums`][], blocks past the run's last unit counting
    zero, and the shift they are relative to.
    """
    key = jax.random.wrap_key_data(inputs.key_data, impl=spec.key_impl)
    out = _simulate(inputs, spec, block_keys(key, block_ids), save=False)
    wps, scalars = quantities(inputs.outputs, out)
    own = Shifts(tuple(w[:, 0] for w in wps), scalars[:, 0])
    if axis is not None:  # the first device's path 0, on every device
        lead = jax.lax.axis_index(axis) == 0
        own = jax.lax.psum(jax.tree.map(lambda v: jnp.where(lead, v, 0), own), axis)
    shifts = jax.tree.map(lambda a, b: jnp.where(first, a, b), own, shifts)
    q = spec.units_per_path
    units = block_ids[:, None] * (BLOCK // q) + jnp.arange(BLOCK // q)[None, :]
    mask = (units < inputs.n_units).reshape(-1)
    sums = ChunkSums(
        waypoints=tuple(
            unit_sums(group(w - c[:, None], q), mask)
            for w, c in zip(wps, shifts.waypoints, strict=True)
        ),
        scalars=unit_sums(group(scalars - shifts.scalars[:, None], q), mask),
    )
    if axis is not None:
        sums = jax.lax.psum(sums, axis)
    return sums, shifts


def zero_shifts(problem, functionals: tuple) -> Shifts:
    """Zeros shaped as a run's [`Shifts`][] (numpy): what the first chunk is passed.

    **Arguments:**

    - `problem`: the problem simulated.
    - `functionals`: the run's `((name, functional), ...)`.

    **Returns:**

    The [`Shifts`][] of zeros: per waypoint `n` entries (plus `p_k` at a constrained
    waypoint), and one scalar for the cost plus one per functional entry.
    """
    n, dtype = problem.n, problem.x0.dtype
    sizes = [n] + [n + s.p for s in problem.stages]
    values = [
        jax.eval_shape(lambda f=f: f.value(f.init(problem.t0, problem.x0))) for _, f in functionals
    ]
    scalar = jnp.result_type(dtype, *(v.dtype for v in values))  # as `quantities` concatenates
    k = 1 + sum(math.prod(v.shape) for v in values)
    return Shifts(tuple(np.zeros((m,), dtype) for m in sizes), np.zeros((k,), scalar))


def saved_run(inputs: RunInputs, spec: ChunkSpec, key: PRNGKeyArray):
    """Block 0 with its states and controls on the grid: `(x, u)`, paths last."""
    out = _simulate(inputs, spec, jax.random.fold_in(key, 0)[None], save=True)
    return out.x, out.u
