"""Construction-time checks: shapes, finiteness and the convexity condition (2.3).

Value checks run only on concrete arrays; inside `jax.jit` or `jax.grad` the arrays
are tracers and the checks that need values are skipped (the invariants are then kept
by parametrisation, and value-dependent failures are caught in the solve itself).
"""

import operator

import numpy as np

from ._custom_types import is_concrete, is_function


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
        # relative to R's own size: the problem is the same for every scale of u
        if not eig[0] > 1e-12 * abs(eig[-1]):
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
    if eig[0] < -1e-10 * abs(eig[-1]):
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
