"""One chunk of a run: simulate its blocks with the engine and reduce them to sums.

The per-path quantities are, per waypoint, the state and the constrained output
$(x, C x)$, and the scalars (the cost, then every functional's entries). Each is
recorded relative to the noise-free path's value (the shift, see `_statistics`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, Key, PRNGKeyArray

from ._engine.base import AbstractEngine, SimulatedPaths
from ._layout import BLOCK
from ._statistics import Sums, unit_sums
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
    shifts: "Shifts"
    key_data: Array
    n_units: Int[Array, ""]


class Shifts(eqx.Module):
    """The noise-free path's quantities: per waypoint `(x, C x)`, and the scalars."""

    waypoints: tuple[Float[Array, " _"], ...]  # one size per waypoint: n + p_k
    scalars: Float[Array, " s"]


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
    inputs: RunInputs, block_ids: Int[Array, " b"], spec: ChunkSpec, axis: str | None = None
) -> ChunkSums:
    """Simulate the blocks `block_ids` and reduce them to sums (psum'd over `axis`).

    **Arguments:**

    - `inputs`: the run's arrays.
    - `block_ids`: the blocks of this chunk (or of this device's share of it).
    - `spec`: the engine, functionals and pairing.
    - `axis`: the mesh axis to sum over, inside `shard_map`; None on one device.

    **Returns:**

    The [`ChunkSums`][]; blocks past the run's last unit count zero.
    """
    key = jax.random.wrap_key_data(inputs.key_data, impl=spec.key_impl)
    out = _simulate(inputs, spec, block_keys(key, block_ids), save=False)
    wps, scalars = quantities(inputs.outputs, out)
    q = spec.units_per_path
    units = block_ids[:, None] * (BLOCK // q) + jnp.arange(BLOCK // q)[None, :]
    mask = (units < inputs.n_units).reshape(-1)
    shifts = inputs.shifts
    sums = ChunkSums(
        waypoints=tuple(
            unit_sums(group(w - c[:, None], q), mask)
            for w, c in zip(wps, shifts.waypoints, strict=True)
        ),
        scalars=unit_sums(group(scalars - shifts.scalars[:, None], q), mask),
    )
    if axis is not None:
        sums = jax.lax.psum(sums, axis)
    return sums


def noise_free(inputs: RunInputs, spec: ChunkSpec) -> Shifts:
    """The noise-free path's quantities: the shift of every statistic."""
    wps, scalars = quantities(inputs.outputs, _simulate(inputs, spec, None, save=False))
    return Shifts(tuple(w[:, 0] for w in wps), scalars[:, 0])


def saved_run(inputs: RunInputs, spec: ChunkSpec, key: PRNGKeyArray):
    """Block 0 with its states and controls on the grid: `(x, u)`, paths last."""
    out = _simulate(inputs, spec, jax.random.fold_in(key, 0)[None], save=True)
    return out.x, out.u
