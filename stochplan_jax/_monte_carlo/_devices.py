"""Running chunk programs on one device or a mesh of them, and reading results back."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._jit import tuned_at_the_top_level
from ._chunks import ChunkSpec, RunInputs, chunk_sums


def compiler_options(devices):
    """XLA options for the chunk programs on `devices`."""
    # XLA:CPU's YNNPACK fusions make this small-matrix, many-column kernel several times
    # slower (and slower to compile) than its own loop fusions; and LLVM at -O1 makes it
    # run about 1.3 times faster than at XLA's default -O3 (robot, 65536 paths, dt =
    # 1e-3, one device: 14.8-15.3 s against 18.4-21.3 s), compiling no slower. Both
    # measured, see benchmarks/README.md.
    if devices[0].platform == "cpu":
        return {"xla_cpu_experimental_ynn_fusion_type": "", "xla_backend_optimization_level": 1}
    return None


_JITS: dict = {}


def split_static(tree):
    """`(arrays, static)`: the array leaves of `tree`, and a hashable rest (see [`join`][])."""
    leaves, treedef = jax.tree.flatten(tree)
    arrays = [x if eqx.is_array(x) else None for x in leaves]
    return arrays, (treedef, tuple(None if eqx.is_array(x) else x for x in leaves))


def join(arrays, static):
    """The tree split by [`split_static`][]."""
    treedef, rest = static
    leaves = [a if r is None else r for a, r in zip(arrays, rest, strict=True)]
    return jax.tree.unflatten(treedef, leaves)


def jitted(fn, devices, static_argnums):
    """`jax.jit(fn)` with [`compiler_options`][], cached; plain `jit` inside a transform
    (where JAX refuses compiler options on a nested jit), dispatched as the core's
    `filter_jit` is, by `_jit.tuned_at_the_top_level`.

    The first argument may hold non-array leaves (e.g. coefficients given as Python
    functions): they are split off and passed as static, as `eqx.filter_jit` does.
    """
    key = (fn, tuple(d.id for d in devices), static_argnums)
    if key not in _JITS:

        def split(dynamic, static, *rest):
            return fn(join(dynamic, static), *rest)

        statics = (1,) + tuple(i + 1 for i in static_argnums)
        tuned = jax.jit(split, static_argnums=statics, compiler_options=compiler_options(devices))
        plain = jax.jit(split, static_argnums=statics)

        dispatch = tuned_at_the_top_level(tuned, plain)

        def call(first, *rest):
            dynamic, static = split_static(first)
            return dispatch(dynamic, static, *rest)

        _JITS[key] = call
    return _JITS[key]


def host(tree):
    """Bring a (replicated, possibly multi-host) result to numpy on this host."""

    def one(a):
        if not isinstance(a, jax.Array):
            return a
        if not a.is_fully_addressable:
            a = a.addressable_data(0)
        return np.asarray(a)

    return jax.tree.map(one, tree)


def _sharded(devices):
    """[`chunk_sums`][] over a mesh of `devices`, the chunk's blocks split across them."""
    key = ("sharded", tuple(d.id for d in devices))
    if key not in _JITS:
        mesh = Mesh(np.array(devices), ("paths",))

        def run(dynamic, ids, shifts, first, static, spec):
            body = jax.shard_map(
                lambda d, b, c, f: chunk_sums(join(d, static), b, c, f, spec, axis="paths"),
                mesh=mesh,
                in_specs=(P(), P("paths"), P(), P()),
                out_specs=(P(), P()),
                check_vma=False,
            )
            return body(dynamic, ids, shifts, first)

        compiled = jax.jit(run, static_argnums=(4, 5), compiler_options=compiler_options(devices))
        _JITS[key] = (compiled, mesh)
    return _JITS[key]


def chunk_runner(inputs: RunInputs, spec: ChunkSpec, devices):
    """A function `(block_ids, shifts, first) -> (sums, shifts)` of a chunk on `devices`
    (the block ids in numpy; see [`chunk_sums`][])."""
    if len(devices) == 1:
        fn = jitted(chunk_sums, devices, static_argnums=(4,))
        device = devices[0]

        def run(ids, shifts, first):
            ids = jax.device_put(ids, device)  # numpy: no program per shape
            return fn(inputs, ids, shifts, jnp.asarray(first), spec)

        return run
    fn, mesh = _sharded(devices)
    dynamic, static = split_static(host(inputs))
    sharding = NamedSharding(mesh, P("paths"))

    def run(ids, shifts, first):
        ids_global = jax.make_array_from_callback(ids.shape, sharding, lambda idx: ids[idx])
        out = fn(dynamic, ids_global, host(shifts), np.asarray(first), static, spec)
        return jax.tree.map(jnp.asarray, host(out))

    return run
