"""Array types and the helpers that turn user input into coefficients."""

from collections.abc import Callable, Sequence
from typing import Any, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# What the library's constructors and methods accept for an array: jax's `ArrayLike`
# (JAX and numpy arrays and scalars, Python numbers) and nested lists or tuples of
# numbers, which `jnp.asarray` converts too (jaxtyping's `ArrayLike` has no lists).
ArrayLike: TypeAlias = jax.typing.ArrayLike | Sequence[Any]
Scalar: TypeAlias = Float[Array, ""]
# A coefficient of the dynamics or the cost: a constant array, or a function of time
# returning one. A function may be an `eqx.Module` with array fields, which then
# differentiates like any other leaf.
Coefficient: TypeAlias = Float[Array, "..."] | Callable[[Scalar], Float[Array, "..."]]
# What a coefficient may be given as: anything array-like, or a function of time.
CoefficientLike: TypeAlias = ArrayLike | Callable[[Scalar], Any]

# The registry of a stage's coefficients, each a constant array or a function of time,
# in the order of `Stage`'s keywords and of the fields of `_augmented.Coefficients`:
# `Stage`, `RouteStage`, the problem files and every check iterate over these names.
DYNAMICS = ("A", "B", "c", "G", "H", "G0")
COSTS = ("Q", "S", "R", "q", "r", "rho")
COEFFICIENTS = DYNAMICS + COSTS
NOISE = ("G", "H", "G0")  # their last axis is the noise dimension d
OPTIONAL = ("c", "H", "G0")  # None when the stage has no such term


def coefficient_shapes(n: int, m: int, d) -> dict[str, tuple]:
    """Each coefficient's shape on a stage, in the registry's order (`COEFFICIENTS`).

    **Arguments:**

    - `n`, `m`, `d`: the state, control and noise dimensions (`d` may be None: any).

    **Returns:**

    The shapes by name.
    """
    shapes = {"A": (n, n), "B": (n, m), "c": (n,), "G": (n, n, d), "H": (m, n, d)}
    shapes |= {"G0": (n, d)}
    shapes |= {"Q": (n, n), "S": (n, m), "R": (m, m), "q": (n,), "r": (m,), "rho": ()}
    return shapes


def is_function(x: Any) -> bool:
    """True for a time-dependent coefficient (a callable that is not an array)."""
    return callable(x) and not isinstance(x, (jax.Array, np.ndarray))


def is_concrete(x: Any) -> bool:
    """True when `x` holds values that can be inspected now (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def real_array(x: ArrayLike, name: str) -> Array:
    """`x` as a JAX array of real numbers, or a `ValueError` naming `name`.

    Checked as [`as_float_array`][] checks, but an integer or bool `x` is returned as
    `jnp.asarray` gives it (a Python int stays weakly typed), so that it promotes with
    the problem's float32 or float64 values as it did before it was checked.

    **Arguments:**

    - `x`: a number, nested list, numpy or JAX array.
    - `name`: the argument's name, used in the error message.

    **Returns:**

    A JAX array of a real dtype.
    """
    arr = as_float_array(x, name)
    if isinstance(x, jax.core.Tracer) or isinstance(x, float):
        return arr
    kind = np.asarray(x).dtype.kind if not isinstance(x, jax.Array) else x.dtype.kind
    return jnp.asarray(x) if kind in "biu" else arr


def as_float_array(x: ArrayLike, name: str) -> Float[Array, "..."]:
    """Convert `x` to a floating JAX array, or raise a `ValueError` naming `name`.

    **Arguments:**

    - `x`: a number, nested list, numpy or JAX array.
    - `name`: the argument's name, used in the error message.

    **Returns:**

    A JAX array of a floating dtype (the default float dtype for integer input).
    """
    if isinstance(x, jax.core.Tracer):
        arr = x
    elif isinstance(x, (jax.Array, bool, int, float, complex)):
        # a Python number keeps its weak type (one small program per dtype, compiled once)
        arr = jnp.asarray(x)
    else:
        # lists and numpy arrays are checked and converted in numpy and put on the device
        # as they are: `jnp.asarray` would compile a small program for every new shape
        try:
            host = np.asarray(x)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"`{name}` must be an array of real numbers; got {type(x).__name__} ({e})."
            ) from None
        if host.dtype.kind not in "biufc":
            raise ValueError(
                f"`{name}` must be an array of real numbers; got {type(x).__name__} "
                f"of dtype {host.dtype}."
            )
        if host.dtype.kind in "biu":
            host = host.astype(jnp.result_type(float))
        arr = jax.device_put(host.astype(jax.dtypes.canonicalize_dtype(host.dtype)))
    if jnp.issubdtype(arr.dtype, jnp.complexfloating):
        raise ValueError(f"`{name}` must be real; got dtype {arr.dtype}.")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        if not (jnp.issubdtype(arr.dtype, jnp.integer) or jnp.issubdtype(arr.dtype, jnp.bool_)):
            raise ValueError(f"`{name}` must be an array of real numbers; got {arr.dtype}.")
        arr = arr.astype(jnp.result_type(float))
    check_precision(arr.dtype, f"`{name}`")
    return arr


# The floating dtypes the library computes in: half precision (float16, bfloat16, the
# float8 kinds) resolves about three digits, and numpy's linear algebra refuses it
FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def check_precision(dtype, what: str) -> None:
    """Refuse a floating dtype other than float32 or float64.

    **Arguments:**

    - `dtype`: the dtype received.
    - `what`: what has it, for the message, e.g. "`A`".

    **Raises:**

    A `ValueError` naming `what`, the dtypes accepted and the one received.
    """
    if jnp.issubdtype(dtype, jnp.floating) and np.dtype(dtype) not in FLOAT_DTYPES:
        raise ValueError(
            f"{what} must be float32 or float64 (integers and bools are converted); got "
            f"{np.dtype(dtype).name}, whose precision is too low to plan with: convert "
            "it with `.astype(np.float64)`."
        )


def on_device(x: Any) -> Array:
    """`x` as a JAX array: a numpy array or scalar put on the device as it is.

    `jnp.asarray` of a numpy array compiles a small program for every new shape and
    dtype (about 10-40 ms each on the 2-core CPU); `jax.device_put` compiles none. A JAX
    array or a tracer is returned as it is, anything else goes through `jnp.asarray`.
    On the CPU the result may share the numpy array's memory: pass an array that is
    not changed afterwards (the library passes results it has just computed).

    **Arguments:**

    - `x`: a numpy or JAX array or scalar, a tracer, or a Python number.

    **Returns:**

    The JAX array.
    """
    if isinstance(x, (np.ndarray, np.generic)):
        return jax.device_put(x)
    return jnp.asarray(x)


def as_coefficient(x: CoefficientLike, name: str) -> Coefficient:
    """Keep a function of time as it is; convert anything else to a float array."""
    return x if is_function(x) else as_float_array(x, name)


def evaluate(coefficient: Coefficient, t: Scalar) -> Float[Array, "..."]:
    """The value of a coefficient at time `t`."""
    return coefficient(t) if is_function(coefficient) else coefficient


def shape_of(coefficient: Coefficient, t: Scalar, name: str) -> tuple[int, ...]:
    """The shape of a coefficient, tracing a function of time abstractly at `t`."""
    if not is_function(coefficient):
        return tuple(coefficient.shape)
    t_struct = jax.ShapeDtypeStruct((), jnp.result_type(t))
    try:
        out = jax.eval_shape(_called(coefficient), t_struct)
    except Exception as e:  # noqa: BLE001 - re-raised with the field named
        raise ValueError(
            f"`{name}` must be an array or a function of time alone, `{name}(t)`; calling "
            f"it on a scalar time failed ({type(e).__name__}: {e}). Coefficients depend on "
            "time only: one that depends on the state, such as `A(t, x)`, makes the SDE "
            "nonlinear, which this linear planner does not take. Linearise the model about "
            "an operating point or a nominal path first (as `examples.chemostat` does for "
            "the Monod model) and give the Jacobians as functions of time."
        ) from None
    if not hasattr(out, "shape"):
        raise ValueError(f"`{name}` is a function of time and must return one array; got {out!r}.")
    return tuple(out.shape)


def _called(coefficient):
    """`coefficient` as a plain function for `jax.eval_shape`: given an equinox Module,
    JAX takes its `repr` for the trace's source information, which pretty-prints every
    array it holds (0.6 s of a nonlinear deviation problem's 0.9 s construction)."""
    return lambda t: coefficient(t)
