"""Monte Carlo of per-path scalars of tables that a caller builds: the family's entry
point for the other families (the routes' feedback re-selection).

[`stochplan_jax.monte_carlo`][] simulates a plan's own tables; `scalar_estimates` runs a
caller's function of an engine's paths over the same blocks of paths, the same keys
(`block_keys`) and chunks of the engine's width, and reduces it with the same statistics
(`_statistics`), relative to the run's first path.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Key, PRNGKeyArray, PyTree

from .._custom_types import on_device
from ._chunks import block_keys, group
from ._devices import host, jitted
from ._engine.base import AbstractEngine
from ._layout import BLOCK
from ._statistics import Estimate, estimate, unit_sums, zero_sums

# `scalars(data, keys)`: the per-path scalars `(width, len(keys) * BLOCK)` of the blocks
# of paths keyed by `keys`
Scalars = Callable[[PyTree, Key[Array, " b"]], Float[Array, "width P"]]


def scalar_estimates(
    scalars: Scalars,
    data: PyTree,
    key: PRNGKeyArray,
    *,
    n_paths: int,
    width: int,
    dtype,
    engine: AbstractEngine,
) -> Estimate:
    """The mean and standard errors of `width` per-path scalars over `n_paths` paths.

    **Arguments:**

    - `scalars`: `scalars(data, keys)`, the per-path scalars of the blocks of `BLOCK`
      paths keyed by `keys` (block `b`'s key is `fold_in(key, b)`, as in `monte_carlo`),
      `(width, len(keys) * BLOCK)`; a module-level function (it keys the compiled
      program).
    - `data`: what `scalars` reads (the tables, the engine): a pytree.
    - `key`: the run's PRNG key.
    - `n_paths`: the number of paths, checked (`check_n_paths`); the last chunk's
      paths past it count for nothing.
    - `width`, `dtype`: the number of scalars and their dtype.
    - `engine`: the engine `scalars` runs: its `blocks_per_device` sets the chunks' width.

    **Returns:**

    An [`Estimate`][] of the `width` scalars.
    """
    n_blocks = -(-int(n_paths) // BLOCK)
    # as few chunks as the engine's width allows, all of one width (one program), and
    # as even as can be, so that fewer blocks are padded than there are chunks
    n_chunks = -(-n_blocks // engine.blocks_per_device)
    chunk_blocks = -(-n_blocks // n_chunks)
    shift, total = np.zeros((width,), dtype), zero_sums(width, dtype)
    run = jitted(_chunk, jax.local_devices()[:1], static_argnums=())
    for i in range(0, n_blocks, chunk_blocks):
        ids = on_device(np.arange(i, i + chunk_blocks))
        sums, shift = host(run((scalars, data), key, ids, shift, jnp.asarray(i == 0), n_paths))
        total = jax.tree.map(np.add, total, sums)
    return estimate(total, 1, shift)


def first_block(paths: Callable, data: PyTree, key: PRNGKeyArray) -> PyTree:
    """`paths(data, keys)` on the run's first block of paths (the saved paths).

    **Arguments:**

    - `paths`: a module-level function of `data` and the block's key, `(1,)`.
    - `data`, `key`: as for [`scalar_estimates`][].

    **Returns:**

    What `paths` returns, for the first `BLOCK` paths of the run.
    """
    return jitted(_first_block, jax.local_devices()[:1], static_argnums=())((paths, data), key)


def _first_block(fn_data, key):
    paths, data = fn_data
    return paths(data, jax.random.fold_in(key, 0)[None])


def _chunk(fn_data, key, block_ids, shift, first, n_paths):
    """The sums of the blocks `block_ids`, relative to the shift (the first chunk takes
    its own path 0 as the shift, as `monte_carlo`'s chunks do), and the shift."""
    scalars, data = fn_data
    values = scalars(data, block_keys(key, block_ids))
    shift = jnp.where(first, values[:, 0], shift)
    paths = block_ids[:, None] * BLOCK + jnp.arange(BLOCK)[None, :]
    sums = unit_sums(group(values - shift[:, None], 1), (paths < n_paths).reshape(-1))
    return sums, shift
