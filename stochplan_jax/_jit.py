"""The library's `filter_jit`: equinox's, with XLA options for its small-matrix programs."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

# XLA:CPU's newer (MLIR) fusion emitters take about twice as long as its older loop
# emitters to compile the sweep's and the moments' programs (while loops of many small
# fusions over matrices of a few rows), and the programs run no faster for them: see
# benchmarks/README.md ("Compilation").
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def inside_a_transform(args, kwargs) -> bool:
    """Whether a call is being traced: a tracer among its arguments, or inside `jax.jit`.

    JAX takes compiler options on a top-level `jit` only; a nested one (under `jit`,
    `grad` or `vmap` of traced values) must be plain.

    **Arguments:**

    - `args`, `kwargs`: the call's arguments (any pytrees).

    **Returns:**

    True if the call must use a plain `jit`.
    """
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
        return True
    # inside a jit trace, even an array made from a constant is a tracer (`asarray` of a
    # Python float is the cheapest such operation measured: 38 us, against 153 us for
    # `jnp.zeros(()) + 0`; an eager solve asks twice)
    return isinstance(jnp.asarray(0.0), jax.core.Tracer)


def tuned_at_the_top_level(tuned: Callable, plain: Callable) -> Callable:
    """One function that calls `tuned` (a jit with compiler options) at the top level
    and `plain` (the same jit without them) inside a transform, where JAX refuses
    compiler options on a nested jit. The library's two jit wrappers, `filter_jit` here
    and the Monte Carlo's `_devices.jitted`, both dispatch through it.

    **Arguments:**

    - `tuned`, `plain`: the two compiled forms of one function, called alike.

    **Returns:**

    The dispatching function.
    """

    def call(*args, **kwargs):
        return (plain if inside_a_transform(args, kwargs) else tuned)(*args, **kwargs)

    return call


def filter_jit(fn: Callable) -> Callable:
    """`equinox.filter_jit(fn)`, compiled with [`CPU_COMPILER_OPTIONS`][] when called at
    the top level on a CPU backend (and plainly inside a transform or elsewhere).

    **Arguments:**

    - `fn`: the function, as for `equinox.filter_jit`.

    **Returns:**

    The wrapped function.
    """
    plain = eqx.filter_jit(fn)
    tuned = eqx.filter_jit(fn, compiler_options=CPU_COMPILER_OPTIONS)
    dispatch = tuned_at_the_top_level(tuned, plain)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return (dispatch if jax.default_backend() == "cpu" else plain)(*args, **kwargs)

    return call
