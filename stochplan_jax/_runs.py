"""Runs of structurally identical stages, and where the multiplier is re-planned."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import on_device


def starts_segment(stages, k: int) -> bool:
    """A multiplier is computed at $t_k$: the first stage, or after a constraint."""
    return k == 0 or stages[k - 1].constraint is not None


def signature(tree, weak_types: bool = True) -> tuple:
    """What two pytrees must share to be stacked and scanned over as one run.

    The tree structure, every array leaf's shape and dtype (and weak type, if
    `weak_types`), and the non-array leaves. Compare two with [`same_signature`][].

    **Arguments:**

    - `tree`: a pytree.
    - `weak_types`: whether an array's weak type counts.

    **Returns:**

    `(treedef, arrays, static)`: the structure, `(shape, dtype[, weak type])` or None
    per leaf, and the non-array leaves (None for arrays).
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays = [
        ((a.shape, a.dtype, getattr(a, "weak_type", False)) if weak_types else (a.shape, a.dtype))
        if eqx.is_array(a)
        else None
        for a in leaves
    ]
    static = [None if eqx.is_array(a) else a for a in leaves]
    return treedef, arrays, static


def same_signature(a: tuple, b: tuple) -> bool:
    """Whether two [`signature`][]s are equal (the non-array leaves by `eqx.tree_equal`)."""
    return a[0] == b[0] and a[1] == b[1] and eqx.tree_equal(a[2], b[2]) is True


def runs(stages: tuple) -> list[list[int]]:
    """Stage indices from last to first, in runs of consecutive stages of one structure.

    Each run is swept by one `lax.scan`, so compilation does not grow with the number
    of stages when they share a structure (same shapes, same functions of time, same
    kind of waypoint).
    """
    runs: list[list[int]] = []
    previous = None
    for k in reversed(range(len(stages))):
        # each stage flattened once (an eager solve asks for them on every call)
        sig = (signature(stages[k], weak_types=False), starts_segment(stages, k))
        if previous is not None and same_signature(sig[0], previous[0]) and sig[1] == previous[1]:
            runs[-1].append(k)
        else:
            runs.append([k])
        previous = sig
    return runs


def structure_runs(items) -> list[list[int]]:
    """Indices of `items`, first to last, in runs of consecutive pytrees of one
    [`signature`][] (weak types included). A run can be stacked and scanned over (see
    [`scan_trees`][]).

    **Arguments:**

    - `items`: a sequence of pytrees.

    **Returns:**

    The runs, each a list of consecutive indices.
    """
    runs: list[list[int]] = []
    previous = None
    for k, item in enumerate(items):
        sig = signature(item)
        if previous is not None and same_signature(sig, previous):
            runs[-1].append(k)
        else:
            runs.append([k])
        previous = sig
    return runs


class Stacked(eqx.Module):
    """The outputs of a scan, kept stacked: element `i` of every array leaf is output `i`.

    A compiled program that unstacks its outputs compiles a slice and an output buffer
    per leaf and element: for 200 stages, minutes and gigabytes of XLA compilation
    (see benchmarks/README.md, "Memory"). The sweep returns its runs of more than
    [`SHORT_RUN`][] stages stacked, and [`unstack`][] takes them apart after the
    program has run; a shorter run is cut inside the program (`_sweep._cut_if_short`).

    **Fields:** `arrays`, the outputs' array leaves (a leading axis of the scan's
    length); `static`, their non-array parts, shared by every element.
    """

    arrays: Any
    static: Any = eqx.field(static=True)

    def __len__(self) -> int:
        return jax.tree_util.tree_leaves(self.arrays)[0].shape[0]

    def element(self, i: int):
        """Output `i`, taken inside the program (one slice per leaf)."""
        return eqx.combine(jax.tree_util.tree_map(lambda a: a[i], self.arrays), self.static)


def unstack(stacked: Stacked) -> list:
    """The outputs of a [`Stacked`][] scan, one by one.

    Concrete arrays are cut on the host and put back on the device in one transfer (no
    program is compiled per element); traced ones are indexed in the trace. A weakly
    typed leaf (a Python scalar that went through the scan, such as a time or a step
    count) is cut on the device instead, so that it stays weakly typed.

    **Arguments:**

    - `stacked`: the stacked outputs.

    **Returns:**

    A list of `len(stacked)` pytrees.
    """
    leaves, treedef = jax.tree_util.tree_flatten(stacked.arrays)
    if not all(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) for x in leaves):
        return [stacked.element(i) for i in range(len(stacked))]
    count = len(stacked)
    strong = [i for i, x in enumerate(leaves) if not x.weak_type]
    host = jax.device_get([leaves[i] for i in strong])
    cut = [[np.asarray(h[k]) for h in host] for k in range(count)]
    on_device = jax.device_put(cut, leaves[0].sharding if leaves else None)
    out = []
    for k in range(count):
        one = [None] * len(leaves)
        for i, x in zip(strong, on_device[k], strict=True):
            one[i] = x
        for i, x in enumerate(leaves):
            if x.weak_type:
                one[i] = _take(x, k)
        out.append(eqx.combine(jax.tree_util.tree_unflatten(treedef, one), stacked.static))
    return out


@jax.jit  # one tiny program per leaf shape: no compiler options worth passing
def _take(x, k):
    return x[k]


# A run of at most this many stages is handled inside the program, as a traced one is:
# its inputs stacked there, its outputs cut there. A few parameters and slices to
# compile cost less than a host round trip of every leaf on every eager call
# (investment, 3 stages: a dense solve took 23.9 ms cut after the program and 16.1 ms
# cut inside it, and a `dense=False` one 7.6 ms stacked before it against 5.1 ms
# stacked inside; benchmarks/README.md, "Gradients, short runs and the Monte Carlo
# kernels" and "A run's inputs stacked before the sweep's program"). A longer run is
# stacked before the program and cut after it, so that compilation does not grow with
# its length.
SHORT_RUN = 8


def stack_before_the_program(xs: list):
    """The array leaves of `xs` stacked now, outside a compiled program: what
    [`scan_trees`][] takes as `prestacked`.

    Stacked inside the program, a run of $N$ stages costs one parameter and one
    broadcast per stage and leaf, and a concatenation of $N$ operands per leaf: XLA's
    compile time then grows with $N$ (benchmarks/README.md, "Compilation"). Stacked
    here, the program takes one array per leaf. Strongly typed leaves are stacked by
    numpy on the host; weakly typed ones (Python scalars such as the stage times) by a
    small jitted `jnp.stack`, which keeps them weak as the stacking inside the program
    would.

    **Arguments:**

    - `xs`: a list of pytrees of one structure whose array leaves are concrete and of
      equal shapes.

    **Returns:**

    The stacked array leaves, with `None` where `xs` holds non-array parts.
    """
    treedef = jax.tree_util.tree_structure(eqx.partition(xs[0], eqx.is_array)[0])
    leaves = [[a for a in jax.tree_util.tree_leaves(x) if eqx.is_array(a)] for x in xs]
    columns = zip(*leaves, strict=True)

    def stack(*leaves):
        if getattr(leaves[0], "weak_type", False):
            return _stack_weak(*leaves)
        return on_device(np.stack([np.asarray(a) for a in leaves]))

    return jax.tree_util.tree_unflatten(treedef, [stack(*column) for column in columns])


@jax.jit  # one small program per count and dtype: one dispatch, not one per leaf
def _stack_weak(*leaves):
    return jnp.stack(leaves)


def scan_trees(f, carry, xs: list, stacked: bool = False, prestacked=None):
    """`lax.scan` of `f(carry, x)` over a list of pytrees of one structure.

    Unlike `lax.scan` itself, the elements of `xs` and the outputs of `f` may hold
    non-array parts (equinox Modules with static fields, None): those are taken from
    the first element, and the arrays are stacked (and, unless `stacked`, unstacked)
    around the scan.

    **Arguments:**

    - `f`: `(carry, x) -> (carry, out)`.
    - `carry`: the initial carry (arrays only).
    - `xs`: a list of pytrees whose array leaves have equal shapes.
    - `stacked`: return the outputs as one [`Stacked`][] instead of a list.
    - `prestacked`: the array leaves of `xs` already stacked (see
      [`stack_before_the_program`][]), or None to stack them here. With them, the
      program reads no leaf of `xs` itself, so JAX leaves those out of it.

    **Returns:**

    `(carry, outs)` with `outs` a list, one output per element of `xs`, or a
    [`Stacked`][].
    """
    static = eqx.partition(xs[0], eqx.is_array)[1]
    if prestacked is None:
        arrays = [eqx.partition(x, eqx.is_array)[0] for x in xs]
        stacked_xs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *arrays)
    else:
        stacked_xs = prestacked
    out_static = []

    def body(carry, x):
        carry, out = f(carry, eqx.combine(x, static))
        out_arrays, out_rest = eqx.partition(out, eqx.is_array)
        out_static.append(out_rest)
        return carry, out_arrays

    carry, outs = jax.lax.scan(body, carry, stacked_xs)
    outs = Stacked(outs, out_static[0])
    return carry, outs if stacked else [outs.element(i) for i in range(len(xs))]
