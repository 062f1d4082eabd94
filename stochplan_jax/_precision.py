"""A problem's floating precision: one dtype for all its arrays, and tolerances it resolves.

`Problem` promotes its arrays to one floating dtype when it is built (JAX's promotion
rules, as for `x + y`), so that a problem written in float32 stays in float32 and a
mixed one runs in the wider dtype; a function of time must return that dtype. `solve`
checks the same of a problem edited since (`eqx.tree_at`), and `solve` and `moments`
refuse tolerances below what the dtype resolves, which would end in `max_steps`.
"""

import collections

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import concrete_numpy
from ._custom_types import COEFFICIENTS, is_concrete, is_function

_ARRAYS = (jax.Array, np.ndarray, jax.ShapeDtypeStruct)


def _floating(x) -> bool:
    return isinstance(x, _ARRAYS) and jnp.issubdtype(x.dtype, jnp.floating)


def output_of(coefficient, t):
    """A coefficient as it enters the dtype: an array as it is, a function of time as
    the shape and dtype it returns at a time of `t`'s dtype."""
    if not is_function(coefficient):
        return coefficient
    try:
        return jax.eval_shape(_called(coefficient), jax.ShapeDtypeStruct((), jnp.result_type(t)))
    except Exception:  # noqa: BLE001 - the shape checks that follow name the field
        return None


def common_dtype(tree) -> np.dtype:
    """The floating dtype of `tree`'s arrays combined under JAX's promotion rules.

    A weakly typed array (from a Python number) does not widen the others, as in
    `jnp.float32(1) * 2.0`.

    **Arguments:**

    - `tree`: a pytree, e.g. a problem's `(x0, t0, stages)`.

    **Returns:**

    The dtype; the default float dtype when `tree` holds no floating array.
    """
    kinds = {}  # one array per (dtype, weak type): promotion needs no more
    for x in jax.tree_util.tree_leaves(tree):
        if _floating(x):
            kinds.setdefault((x.dtype, getattr(x, "weak_type", False)), x)
    if not kinds:
        return jnp.result_type(float)
    if len(kinds) == 1:
        return next(iter(kinds))[0]
    # the standard rules even where the user set "strict" promotion: a mixed problem
    # is promoted here, once, as documented (its arithmetic later sees one dtype)
    with jax.numpy_dtype_promotion("standard"):
        return jnp.result_type(*kinds.values())


def promoted(tree, dtype):
    """`tree` with every floating array of another dtype cast to `dtype`.

    **Arguments:**

    - `tree`: a pytree of arrays and functions of time (left as they are).
    - `dtype`: the floating dtype to cast to.

    **Returns:**

    The tree; the same objects where nothing differs.
    """

    def cast(x):
        if not _floating(x) or x.dtype == dtype:
            return x
        if not is_concrete(x):
            return x.astype(dtype)
        # on the host: `astype` on the device would compile a program per shape
        return jax.device_put(np.asarray(x).astype(dtype), getattr(x, "sharding", None))

    return jax.tree_util.tree_map(cast, tree)


def check_functions_return(stages, dtype, name: str = "stages") -> None:
    """Each function of time among the stages' coefficients must return `dtype`.

    **Arguments:**

    - `stages`: a tuple of `Stage`.
    - `dtype`: the problem's floating dtype.
    - `name`: how the error names the tuple.

    **Raises:**

    A `ValueError` naming the stage and coefficient whose function returns another dtype.
    """
    for k, stage in enumerate(stages):
        t = jax.ShapeDtypeStruct((), dtype)
        for field in COEFFICIENTS:
            coefficient = getattr(stage, field)
            if coefficient is None or not is_function(coefficient):
                continue
            out = jax.eval_shape(_called(coefficient), t)
            if out.dtype != dtype:
                raise ValueError(
                    f"`{name}[{k}].{field}` is a function of time that returns {out.dtype}, "
                    f"but the problem's arrays are {np.dtype(dtype).name}: return "
                    f"{np.dtype(dtype).name} (e.g. `.astype(t.dtype)`), or build the "
                    f"problem's arrays in {out.dtype}."
                )


def check_one_dtype(tree, name: str) -> None:
    """Every floating array of `tree` must have one dtype (no cost beyond the walk).

    **Arguments:**

    - `tree`: e.g. a problem.
    - `name`: the argument's name, the start of each path in the error.

    **Raises:**

    A `ValueError` naming the first array whose dtype is not that of most of them, by
    its path in `tree`.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    # the distinct dtypes first (an eager solve asks on every call: one `issubdtype` per
    # dtype, not per leaf), and counted only when there are several floating ones
    kinds = {x.dtype for x in leaves if isinstance(x, _ARRAYS)}
    if sum(1 for d in kinds if jnp.issubdtype(d, jnp.floating)) <= 1:
        return
    usual = collections.Counter(x.dtype for x in leaves if _floating(x)).most_common(1)[0][0]
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        if _floating(x) and x.dtype != usual:
            where = name + jax.tree_util.keystr(path)
            raise ValueError(
                f"`{where}` has dtype {x.dtype}, but the problem's other arrays are "
                f"{np.dtype(usual).name}: every array of a problem has one dtype. Build "
                f"the problem again (`Problem` promotes its arrays to one dtype), or give "
                f"the new value as {np.dtype(usual).name}."
            )


def check_tolerances(dtype, stepsize_controller) -> None:
    """Tolerances below what `dtype` can resolve end in `max_steps`: say so first.

    **Arguments:**

    - `dtype`: the problem's floating dtype.
    - `stepsize_controller`: the controller given to `solve` or `moments`.

    **Raises:**

    A `ValueError` naming `stepsize_controller` when its `rtol` is below ten times the
    dtype's machine epsilon.
    """
    eps = float(jnp.finfo(dtype).eps)
    rtol = concrete_numpy(getattr(stepsize_controller, "rtol", None))
    if rtol is not None and rtol < 10 * eps:
        raise ValueError(
            f"`stepsize_controller` asks for rtol = {float(rtol):g}, below what "
            f"{np.dtype(dtype).name} resolves (eps = {eps:.1e}). Build the problem in "
            "float64 (with `jax.config.update('jax_enable_x64', True)` first, if it is "
            "off), or pass a looser `stepsize_controller`."
        )


def _called(coefficient):
    """`coefficient` as a plain function for `jax.eval_shape`: given an equinox Module,
    JAX takes its `repr` for the trace's source information, which pretty-prints every
    array it holds (0.6 s of a nonlinear deviation problem's 0.9 s construction)."""
    return lambda t: coefficient(t)
