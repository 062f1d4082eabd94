"""Streaming Monte Carlo statistics: raw sums over sampling units, merged by addition.

A *unit* is one path, or one antithetic pair (whose two paths are not independent, so
the standard errors must treat the pair as one sample). Each quantity is recorded
relative to a shift, the run's first path's value: the shifted values are of the order
of the noise (one path's distance from another), so the raw sums lose no digits to
cancellation, and because every chunk uses the same shift and sums merge by addition,
the result does not depend on how the paths are split into chunks or over devices (up
to the rounding of a sum's order).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

# host arrays (numpy) or device arrays: the host accumulates and estimates in numpy
HostArray = Array | np.ndarray


class Sums(eqx.Module):
    """Sums over units of a shifted quantity $d$ of size `size`.

    With $\\bar a_u$ the unit's average of $d$ and $\\bar b_u$ its average of $d^2$:
    `units` $= \\sum_u 1$, `s1` $= \\sum_u \\bar a_u$, `s2` $= \\sum_u
    \\overline{d d^T}_u$, `s11` $= \\sum_u \\bar a_u \\bar a_u^T$, `s22` $= \\sum_u \\bar
    b_u^2$, `s12` $= \\sum_u \\bar a_u \\bar b_u$. Sums of disjoint sets of units add
    leaf by leaf (`jax.tree.map(jnp.add, a, b)`, or `psum` across devices).
    """

    units: Float[HostArray, ""]
    s1: Float[HostArray, " size"]
    s2: Float[HostArray, "size size"]
    s11: Float[HostArray, "size size"]
    s22: Float[HostArray, " size"]
    s12: Float[HostArray, " size"]


def unit_sums(d: Float[Array, "size q U"], mask: Bool[Array, " U"] | Float[Array, " U"]) -> Sums:
    """The [`Sums`][] of `d`, grouped as `q` paths per unit, over the units with mask 1.

    **Arguments:**

    - `d`: the shifted quantity per path, with the `q` paths of each unit on axis 1.
    - `mask`: True (or 1) for the units that count, False (0) for padding.

    **Returns:**

    The [`Sums`][].
    """
    a = jnp.mean(d, axis=1)
    b = jnp.mean(d * d, axis=1)
    w = mask.astype(d.dtype)
    return Sums(
        units=jnp.sum(w),
        s1=a @ w,
        s2=jnp.einsum("iqu,jqu,u->ij", d, d, w) / d.shape[1],
        s11=jnp.einsum("iu,ju,u->ij", a, a, w),
        s22=(b * b) @ w,
        s12=(a * b) @ w,
    )


def zero_sums(size: int, dtype, xp=np) -> Sums:
    """Empty [`Sums`][] for a quantity of size `size`, as `xp` arrays.

    The host adds each chunk's sums to them in numpy (the default: no small program is
    compiled per leaf's shape); a run being differentiated passes `xp=jax.numpy`.
    """
    z1, z2 = xp.zeros((size,), dtype), xp.zeros((size, size), dtype)
    return Sums(xp.zeros((), dtype), z1, z2, z2, z1, z1)


class Estimate(eqx.Module):
    """Estimates from [`Sums`][] with `q` paths per unit and a shift.

    **Fields:**

    - `mean`, `mean_stderr`: the sample mean and its standard error, `(size,)`.
    - `cov`: the sample covariance, `(size, size)` (divisor: paths minus one).
    - `var_stderr`: the standard error of the diagonal of `cov`, by the delta method.
    """

    mean: Float[HostArray, " size"]
    mean_stderr: Float[HostArray, " size"]
    cov: Float[HostArray, "size size"]
    var_stderr: Float[HostArray, " size"]


def estimate(s: Sums, q: int, shift: Float[HostArray, " size"], xp=np) -> Estimate:
    """The [`Estimate`][] of sums `s` of a quantity shifted by `shift`.

    **Arguments:**

    - `s`: the accumulated sums.
    - `q`: paths per unit (1, or 2 with antithetic pairs).
    - `shift`: the value subtracted from each sample.
    - `xp`: numpy (the default: on the host, where jnp would compile one small program
      per operation and shape), or `jax.numpy` for a run being differentiated.

    **Returns:**

    The [`Estimate`][].
    """
    U, s1, s2, s11, s22, s12 = (xp.asarray(x) for x in (s.units, s.s1, s.s2, s.s11, s.s22, s.s12))
    N = q * U
    # one unit has no spread: its standard errors are NaN (reported as such, or as null
    # with the reason in JSON), as jnp gives them, without numpy's warnings; sums that
    # overflow are refused by the caller (`_results._check_finite`)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        m = s1 / U
        var_a = (xp.diag(s11) - U * m * m) / (U - 1)
        cov = (q * s2 - N * xp.outer(m, m)) / (N - 1)
        B = xp.diag(s2)  # sum over units of the unit average of d^2
        Bm = B / U
        var_b = (s22 - U * Bm * Bm) / (U - 1)
        cov_ab = (s12 - U * m * Bm) / (U - 1)
        var_var = (var_b - 4 * m * cov_ab + 4 * m * m * var_a) / U
        return Estimate(
            mean=xp.asarray(shift) + m,
            mean_stderr=xp.sqrt(xp.clip(var_a, 0, None) / U),
            cov=0.5 * (cov + cov.T),
            var_stderr=xp.sqrt(xp.clip(var_var, 0, None)) * N / (N - 1),
        )
