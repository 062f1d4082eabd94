"""Runs of structurally identical stages, and where the multiplier is re-planned."""

import equinox as eqx
import jax

from ._problem import Stage


def starts_segment(stages, k: int) -> bool:
    """A multiplier is computed at $t_k$: the first stage, or after a constraint."""
    return k == 0 or stages[k - 1].constraint is not None


def _signature(stages: tuple[Stage, ...], k: int):
    arrays, static = eqx.partition(stages[k], eqx.is_array)
    shapes = [(a.shape, a.dtype) for a in jax.tree_util.tree_leaves(arrays)]
    return jax.tree_util.tree_structure(arrays), shapes, static, starts_segment(stages, k)


def _same(a, b) -> bool:
    return a[0] == b[0] and a[1] == b[1] and a[3] == b[3] and eqx.tree_equal(a[2], b[2]) is True


def runs(stages) -> list[list[int]]:
    """Stage indices from last to first, in runs of consecutive stages of one structure.

    Each run is swept by one `lax.scan`, so compilation does not grow with the number
    of stages when they share a structure (same shapes, same functions of time, same
    kind of waypoint).
    """
    runs: list[list[int]] = []
    signatures = []
    for k in reversed(range(len(stages))):
        sig = _signature(stages, k)
        if runs and _same(sig, signatures[-1]):
            runs[-1].append(k)
        else:
            runs.append([k])
            signatures.append(sig)
    return runs


def scan_trees(f, carry, xs: list):
    """`lax.scan` of `f(carry, x)` over a list of pytrees of one structure.

    Unlike `lax.scan` itself, the elements of `xs` and the outputs of `f` may hold
    non-array parts (equinox Modules with static fields, None): those are taken from
    the first element, and the arrays are stacked and unstacked around the scan.

    **Arguments:**

    - `f`: `(carry, x) -> (carry, out)`.
    - `carry`: the initial carry (arrays only).
    - `xs`: a list of pytrees whose array leaves have equal shapes.

    **Returns:**

    `(carry, outs)` with `outs` a list, one output per element of `xs`.
    """
    static = eqx.partition(xs[0], eqx.is_array)[1]
    arrays = [eqx.partition(x, eqx.is_array)[0] for x in xs]
    stacked = jax.tree_util.tree_map(lambda *a: jax.numpy.stack(a), *arrays)
    out_static = []

    def body(carry, x):
        carry, out = f(carry, eqx.combine(x, static))
        out_arrays, out_rest = eqx.partition(out, eqx.is_array)
        out_static.append(out_rest)
        return carry, out_arrays

    carry, outs = jax.lax.scan(body, carry, stacked)
    unstack = [jax.tree_util.tree_map(lambda a, i=i: a[i], outs) for i in range(len(xs))]
    return carry, [eqx.combine(o, out_static[0]) for o in unstack]
