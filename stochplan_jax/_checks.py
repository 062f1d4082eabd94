"""The library's checks, one helper per kind: shapes, finiteness, positive integers,
flags, times in an interval, increasing times and the convexity condition (2.3).

Construction-time value checks run only on concrete arrays; inside `jax.jit` or
`jax.grad` the arrays are tracers and the checks that need values are skipped (the
invariants are then kept by parametrisation, and value-dependent failures are caught in
the solve itself). [`checked_value`][] is the one check that does both: a `ValueError`
now for a concrete value, `eqx.error_if` at run time for a traced one.
"""

import numbers
import operator
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._custom_types import as_float_array, is_concrete, is_function

# Condition (2.3) counts `R` as positive definite while its smallest eigenvalue exceeds
# this fraction of its largest (relative to R's own size: the problem is the same for
# every scale of u), and `[[Q, S], [S^T, R]]` as positive semidefinite while its
# smallest eigenvalue is above minus this fraction of its largest (rounding)
R_DEFINITE_RTOL = 1e-12
COST_SEMIDEFINITE_RTOL = 1e-10


def shown(value) -> str:
    """A received value as an error message shows it: short, with its type."""
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def is_count(value, minimum: int = 1) -> bool:
    """Whether `value` is an integer >= `minimum` (a Python or numpy integer, not a bool)."""
    return (
        isinstance(value, numbers.Integral)
        and not isinstance(value, bool | np.bool_)
        and value >= minimum
    )


def checked_count(
    value,
    name: str,
    *,
    minimum: int = 1,
    none: bool = False,
    why: str = "",
    show: Callable = repr,
) -> int | None:
    """`value` as an `int` >= `minimum` (a positive one by default), or a `ValueError`
    naming `name`.

    **Arguments:**

    - `value`: the value received.
    - `name`: the argument's name.
    - `minimum`: the smallest value accepted.
    - `none`: whether None is accepted (and returned).
    - `why`: optional words after "a positive integer", e.g. " for method 'beam'".
    - `show`: how the message shows the value received (`repr`, or [`shown`][]).

    **Returns:**

    The `int`, or None.
    """
    if none and value is None:
        return None
    if not is_count(value, minimum):
        kind = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        alternative = " or None" if none else ""
        raise ValueError(f"`{name}` must be {kind}{alternative}{why}; got {show(value)}.")
    return int(value)


def flag(value, name: str, show: Callable = repr) -> bool:
    """`value` if it is True or False (numpy's too; not 0 or 1), else a `ValueError`.

    **Arguments:**

    - `value`: the value received.
    - `name`: the argument's name.
    - `show`: how the message shows the value received.

    **Returns:**

    The bool.
    """
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"`{name}` must be True or False; got {show(value)}.")
    return bool(value)


def check_type(value, types, name: str, expected: str, hint: str = "") -> None:
    """Refuse `value` unless it is an instance of `types`, naming the argument.

    **Arguments:**

    - `value`: what was given; `types`: a class or a tuple of classes.
    - `name`: the argument's name, e.g. `"problem"` or `"stages[2]"`.
    - `expected`: what it must be, in words, e.g. `"a stochplan_jax.Problem"`.
    - `hint`: words after the type received, e.g. `" (a linear Problem is solved by
      `solve`)"`.

    **Raises:**

    A `ValueError`: "`name` must be expected; got type-name hint."
    """
    if not isinstance(value, types):
        raise ValueError(f"`{name}` must be {expected}; got {type(value).__name__}{hint}.")


def checked_entries(values, types, name: str, expected: str, each: str) -> tuple:
    """A non-empty list or tuple whose every entry is an instance of `types`, as a tuple.

    **Arguments:**

    - `values`: what was given; `types`: a class or a tuple of classes.
    - `name`: the argument's name, e.g. `"stages"`.
    - `expected`: what the whole must be, in words; `each`: what an entry must be.

    **Returns:**

    The tuple; a `ValueError` names the argument, or the first entry of another type
    (`name[k]`).
    """
    if not isinstance(values, list | tuple) or not values:
        raise ValueError(f"`{name}` must be {expected}; got {type(values).__name__}.")
    for k, value in enumerate(values):
        check_type(value, types, f"{name}[{k}]", each)
    return tuple(values)


def checked_value(x, bad: Callable, message: str, got: Callable | None = None):
    """Check a value now if it is concrete, at run time if it is traced.

    **Arguments:**

    - `x`: an array (or a tracer).
    - `bad`: `bad(xp, x)`, true where the check fails, with `xp` numpy for a concrete
      `x` and `jax.numpy` for a traced one.
    - `message`: what `x` must be, e.g. "`t` must be finite" (no final full stop).
    - `got`: `got(values)` shows a concrete `x`'s values in the `ValueError`; None
      shows them as they print.

    **Returns:**

    `x`: a concrete one after the check (a `ValueError` if it fails), a traced one
    through `eqx.error_if` (which raises when the program runs).
    """
    if is_concrete(x):
        values = np.asarray(x)
        if np.any(bad(np, values)):
            shown_values = values if got is None else got(values)
            raise ValueError(f"{message}; got {shown_values}.")
        return x
    return eqx.error_if(x, jnp.any(bad(jnp, x)), f"{message}.")


def checked_index(i, count: int, name: str, what: str):
    """`i` as an index in `0..count - 1`: an `int` now, or a traced integer checked at run
    time (`eqx.error_if`: JAX clamps an index out of range, silently).

    **Arguments:**

    - `i`: a Python, numpy or 0-d JAX integer, or a traced scalar integer.
    - `count`: how many there are.
    - `name`, `what`: the argument's name and what it indexes, e.g. `"k"`,
      `"a waypoint index"`.

    **Returns:**

    The `int`, or the traced integer.
    """
    if is_concrete(i):
        index = as_index(i)
        if index is not None and 0 <= index < count:
            return index
    elif jnp.issubdtype(i.dtype, jnp.integer) and i.shape == ():
        message = f"`{name}` must be {what} in 0..{count - 1}."
        return eqx.error_if(i, (i < 0) | (i >= count), message)
    raise ValueError(f"`{name}` must be {what} in 0..{count - 1}; got {i!r}.")


def checked_time(t, t0, t1, where: str, slack=0.0, name: str = "t"):
    """`t` (a scalar time, or an array of times) checked to lie in
    `[t0 - slack, t1 + slack]`.

    **Arguments:**

    - `t`: the time or times, concrete or traced.
    - `t0`, `t1`: the interval's ends.
    - `where`: the interval's name in the message, e.g. `"stage 1"`.
    - `slack`: how far outside the interval a time still counts (rounding, e.g.
      `0.7 * 3 != 2.1`), >= 0.
    - `name`: the argument's name.

    **Returns:**

    `t`, checked now (a `ValueError`) if it and the ends are concrete, else at run time
    (`eqx.error_if`): a time outside the interval, or NaN, raises.
    """
    a, b, tv = concrete_numpy(t0), concrete_numpy(t1), concrete_numpy(t)
    if a is not None and b is not None and tv is not None:
        if not np.all((a - slack <= tv) & (tv <= b + slack)):
            got = float(tv) if tv.ndim == 0 else tv.tolist()
            raise ValueError(
                f"`{name}` must lie in {where}'s interval [{float(a)}, {float(b)}]; got {got}."
            )
        return t
    inside = jnp.all((t0 - slack <= t) & (t <= t1 + slack))
    return eqx.error_if(t, ~inside, f"`{name}` must lie in {where}'s interval [t_k, t_(k+1)].")


def checked_grid(ts, t0, tN, name: str = "ts"):
    """A grid of times checked to be non-decreasing, finite and within `[t0, tN]`.

    A relative slack of 1e-12 admits rounding (`0.7 * 3 != 2.1` exactly); the times are
    then clipped into the interval.

    **Arguments:**

    - `ts`: the times, a 1-D array, concrete or traced.
    - `t0`, `tN`: the interval's ends (the problem's first and last times).
    - `name`: the argument's name in the message.

    **Returns:**

    `ts` as a float array, checked now (a `ValueError`) if it and the ends are
    concrete, else at run time (`eqx.error_if`).
    """
    ts = as_float_array(ts, name)
    if ts.ndim != 1:
        raise ValueError(f"`{name}` must be a 1-D array of times; got shape {ts.shape}.")
    tv, a, b = concrete_numpy(ts), concrete_numpy(t0), concrete_numpy(tN)
    if tv is not None and a is not None and b is not None:
        slack = 1e-12 * max(1.0, abs(float(a)), abs(float(b)))
        if tv.size and (
            not np.all(np.isfinite(tv))
            or tv.min() < a - slack
            or tv.max() > b + slack
            or not (tv[1:] >= tv[:-1]).all()
        ):
            raise ValueError(
                f"`{name}` must be non-decreasing times within [t0, t_N] = [{float(a)}, "
                f"{float(b)}]; got {tv.tolist()}."
            )
        return jnp.clip(ts, a, b)
    if ts.size == 0:
        return ts
    # traced (under jax.jit, jax.vmap or jax.grad): the same check at run time
    slack = 1e-12 * jnp.maximum(1.0, jnp.maximum(jnp.abs(t0), jnp.abs(tN)))
    bad = (
        ~jnp.all(jnp.isfinite(ts))
        | (jnp.min(ts) < t0 - slack)
        | (jnp.max(ts) > tN + slack)
        | ~jnp.all(ts[1:] >= ts[:-1])
    )
    message = f"`{name}` must be non-decreasing times within [t0, t_N]."
    return jnp.clip(eqx.error_if(ts, bad, message), t0, tN)


def increasing_times(times, xp=np):
    """Whether each time is above the one before it, for `times[1:]`.

    **Arguments:**

    - `times`: `(t0, t1, ..., t_N)`, numbers or arrays (numpy or JAX, after `xp`).
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    A boolean per stage, true where `t_(k+1) > t_k` (false for NaN).
    """
    return [xp.asarray(b) > xp.asarray(a) for a, b in zip(times[:-1], times[1:], strict=True)]


def not_positive_definite(eig, xp=np):
    """Whether ascending eigenvalues `eig` of `R` fail `R > 0` (relative to R's size)."""
    return ~(eig[0] > R_DEFINITE_RTOL * xp.abs(eig[-1]))


def not_semidefinite(eig, xp=np):
    """Whether ascending eigenvalues `eig` fail `>= 0`, to rounding."""
    return eig[0] < -COST_SEMIDEFINITE_RTOL * xp.abs(eig[-1])


def convexity_failures(Q, S, R, xp=np) -> tuple:
    """Condition (2.3) on the symmetric parts of `Q` and `R`, in numpy or `jax.numpy`.

    **Arguments:**

    - `Q`, `S`, `R`: the running cost's matrices at one time.
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    `(r_fails, cost_fails)`: whether `R` is not positive definite, and whether
    `[[Q, S], [S^T, R]]` is not positive semidefinite.
    """
    R = 0.5 * (R + R.T)
    big = xp.block([[Q, S], [S.T, R]])
    r_fails = not_positive_definite(xp.linalg.eigvalsh(R), xp)
    return r_fails, not_semidefinite(xp.linalg.eigvalsh(0.5 * (big + big.T)), xp)


def check_shape(value_shape: tuple, expected: tuple, name: str, why: str = "") -> None:
    """Raise a `ValueError` if `value_shape` differs from `expected`.

    **Arguments:**

    - `value_shape`: the shape received.
    - `expected`: the shape required.
    - `name`: the argument's name.
    - `why`: optional reason, e.g. "to match `B` (4, 2)".
    """
    if tuple(value_shape) != tuple(expected):
        reason = f" {why}" if why else ""
        raise ValueError(
            f"`{name}` must have shape {tuple(expected)}{reason}; got {tuple(value_shape)}."
        )


def as_index(value) -> int | None:
    """`value` as an `int` if it is an integer index, else None.

    **Arguments:**

    - `value`: anything `operator.index` takes (a Python, numpy or 0-d JAX integer) is
      an index; a bool is not.

    **Returns:**

    The `int`, or None.
    """
    if isinstance(value, bool | np.bool_):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def is_nonnegative_real(value) -> bool:
    """Whether `value` is a finite real number >= 0 (a tolerance): a Python or numpy
    int or float, not a bool."""
    return (
        not isinstance(value, bool | np.bool_)
        and isinstance(value, int | float | np.integer | np.floating)
        and bool(np.isfinite(value))
        and value >= 0
    )


def concrete_numpy(x) -> np.ndarray | None:
    """The values of a constant concrete array, or None for a function or a tracer."""
    if x is None or is_function(x) or not is_concrete(x):
        return None
    return np.asarray(x, dtype=float)


def check_finite(x, name: str) -> None:
    """Raise if a concrete array holds NaN or infinity."""
    arr = concrete_numpy(x)
    if arr is not None and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"`{name}` must be finite; got {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}."
        )


def check_symmetric(x, name: str) -> None:
    """Raise if a concrete square matrix is not symmetric (to rounding)."""
    arr = concrete_numpy(x)
    if arr is None:
        return
    scale = max(1.0, float(np.max(np.abs(arr), initial=0.0)))
    if np.max(np.abs(arr - arr.T), initial=0.0) > 1e-10 * scale:
        raise ValueError(f"`{name}` must be symmetric; got {arr.tolist()}.")


def check_convexity(Q, S, R) -> None:
    """Condition (2.3) for constant matrices: `R > 0` and `[[Q, S], [S^T, R]] >= 0`."""
    Rv = concrete_numpy(R)
    if Rv is not None:
        check_symmetric(R, "R")
        check_control_scale(Rv, getattr(R, "dtype", Rv.dtype))
        eig = np.linalg.eigvalsh(Rv)
        if not_positive_definite(eig):
            raise ValueError(
                "`R` must be positive definite (every control must cost: u^T R u > 0 "
                f"for u != 0); its smallest eigenvalue is {eig[0]:.3g}."
            )
    Qv, Sv = concrete_numpy(Q), concrete_numpy(S)
    if Rv is None or Qv is None or Sv is None:
        return
    check_symmetric(Q, "Q")
    big = np.block([[Qv, Sv], [Sv.T, Rv]])
    eig = np.linalg.eigvalsh(big)
    if not_semidefinite(eig):
        raise ValueError(
            "`[[Q, S], [S^T, R]]` must be positive semidefinite (condition (2.3)); its "
            f"smallest eigenvalue is {eig[0]:.3g}."
        )


# how the control can be rescaled without changing the problem
CONTROL_SCALING = (
    "the problem is the same for u = s v with B -> s B, R -> s^2 R, S -> s S, r -> s r, H -> s H"
)


def check_control_scale(R, dtype, name: str = "R") -> None:
    """Refuse an `R` whose scale (its largest entry) `dtype` cannot carry.

    The sweep forms $R^{-1}$ and gains that grow like $R^{-1/2}$: entries below the
    smallest normal number (2.2e-308 in float64) keep fewer digits, and the inverse of
    such an `R` overflows.
    """
    info = np.finfo(dtype if np.issubdtype(dtype, np.floating) else float)
    scale = float(np.max(np.abs(R), initial=0.0))
    if 0 < scale < info.tiny or scale > info.max / 16:
        raise ValueError(
            f"`{name}` has the scale {scale:.3g} (its largest entry), which "
            f"{info.dtype.name} cannot carry (its normal numbers run from {info.tiny:.3g} "
            f"to {info.max:.3g}, and the sweep forms the inverse of `{name}`): rescale the "
            f"control, {CONTROL_SCALING}, so that `{name}` comes near 1."
        )


def check_full_row_rank(C, name: str) -> None:
    """Raise if a concrete constraint matrix lacks full row rank."""
    Cv = concrete_numpy(C)
    if Cv is None:
        return
    p, n = Cv.shape
    rank = np.linalg.matrix_rank(Cv)
    if rank < p:
        raise ValueError(
            f"`{name}` must have full row rank (rank {p}, one independent row per "
            f"constrained output); got rank {rank} for shape {(p, n)}. Remove the "
            "repeated or dependent rows."
        )
