"""Vectorised studies: one function of a problem over a batch of variants, in one call."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PyTree

from ._checks import checked_count
from ._custom_types import as_float_array
from ._errors import raises_solve_error
from ._jit import filter_jit
from ._nonlinear._model import NonlinearProblem
from ._problem import Problem


@raises_solve_error
def study(
    fn: Callable[[Problem], PyTree],
    problem: Problem | NonlinearProblem,
    *,
    where: Callable[[Problem], PyTree],
    values: PyTree,
    batch_size: int | None = None,
) -> PyTree:
    """Evaluate `fn` on variants of `problem`, vectorised with `jax.vmap`.

    Variant $i$ is `problem` with the leaves that `where` names replaced by `values`
    sliced at $i$ on their leading axis (as `eqx.tree_at` would replace them). The whole
    batch is one compiled computation; `batch_size` splits it into vmapped chunks run one
    after another (`jax.lax.map`), bounding memory (a dense plan holds the solver's
    interpolation buffers per variant). The call is `filter_jit`-compiled and
    differentiable, so `jax.grad` of a sum over a study works too.

    **Arguments:**

    - `fn`: `problem -> pytree of arrays`, e.g. `lambda p: sp.solve(p, dense=False).value`.
      `study` integrates nothing itself, so it takes no ODE options: they go to the
      calls inside `fn`, by the keywords that [`stochplan_jax.solve`][] and
      [`stochplan_jax.moments`][] share (`solver`, `stepsize_controller`, `adjoint`,
      `dt0`, `max_steps`, `throw`), e.g.
      `lambda p: sp.solve(p, dense=False, max_steps=256).value`.
    - `problem`: the base [`stochplan_jax.Problem`][].
    - `where`: `problem -> leaf or pytree of leaves`, as for `eqx.tree_at`.
    - `values`: the new leaves, matching `where(problem)` with one leading batch axis on
      every leaf (all of one length `B`).
    - `batch_size`: the most variants vmapped at once (None: all `B`).

    A [`stochplan_jax.NonlinearProblem`][] is studied too, its variants one after
    another (its iteration is a loop on the host, which `vmap` cannot batch; `batch_size`
    is then not used): `fn` may call [`stochplan_jax.solve_nonlinear`][], e.g.
    `lambda p: sp.solve_nonlinear(p).value`.

    **Returns:**

    `fn`'s output with a leading axis of length `B`.
    """
    for name, f in (("fn", fn), ("where", where)):
        if not callable(f):
            raise ValueError(
                f"`{name}` must be a function (`where`: problem -> the leaves to vary, "
                f"`fn`: problem -> a result); got {f!r}."
            )
    old = where(problem)
    if jax.tree_util.tree_structure(old) != jax.tree_util.tree_structure(values):
        raise ValueError(
            "`values` must match the structure of `where(problem)` "
            f"({jax.tree_util.tree_structure(old)}); got {jax.tree_util.tree_structure(values)}."
        )
    sizes = set()
    for leaf_old, leaf_new in zip(
        jax.tree_util.tree_leaves(old), jax.tree_util.tree_leaves(values), strict=True
    ):
        shape_old, shape_new = np.shape(leaf_old), np.shape(leaf_new)
        if shape_new[1:] != shape_old or len(shape_new) != len(shape_old) + 1:
            raise ValueError(
                f"each leaf of `values` must have shape (B, *leaf) = (B, *{shape_old}) "
                f"for the leaf it replaces; got {shape_new}."
            )
        sizes.add(shape_new[0])
    if len(sizes) != 1:
        raise ValueError(
            f"the leaves of `values` must share one batch length; got {sorted(sizes)}."
        )
    if sizes == {0}:
        raise ValueError("`values` must hold at least one variant; got a batch length of 0.")
    # real numbers only, integers as floats (an integer leaf failed inside numpy, a
    # string one inside equinox, and a complex one gave a complex value)
    values = jax.tree_util.tree_map(lambda v: as_float_array(v, "values"), values)
    batch_size = checked_count(batch_size, "batch_size", none=True)
    if isinstance(problem, NonlinearProblem):
        return _one_by_one(fn, problem, where, values)
    return _study(fn, problem, where, values, batch_size)


def _one_by_one(fn, problem, where, values):
    """The variants of a nonlinear problem one after another (its iteration is a loop on
    the host, which `vmap` cannot batch), their outputs stacked."""
    count = jax.tree_util.tree_leaves(values)[0].shape[0]
    outs = [
        fn(eqx.tree_at(where, problem, jax.tree_util.tree_map(lambda v, i=i: v[i], values)))
        for i in range(count)
    ]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)


@filter_jit
def _study(fn, problem, where, values, batch_size):
    def one(v):
        return fn(eqx.tree_at(where, problem, v))

    if batch_size is None:
        return jax.vmap(one)(values)
    return jax.lax.map(one, values, batch_size=batch_size)
