"""Streaming Monte Carlo statistics: raw sums over sampling units, merged by addition.

A *unit* is one path, or one antithetic pair (whose two paths are not independent, so
the standard errors must treat the pair as one sample). Each quantity is recorded
relative to a shift, the noise-free path's value: the shifted values are of the order
of the noise, so the raw sums lose no digits to cancellation, and because sums merge by
addition, the result does not depend on how the paths are split into chunks or over
devices (up to the rounding of a sum's order).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import Scalar


class Sums(eqx.Module):
    """Sums over units of a shifted quantity $d$ of size `k`.

    With $\\bar a_u$ the unit's average of $d$ and $\\bar b_u$ its average of $d^2$:
    `units` $= \\sum_u 1$, `s1` $= \\sum_u \\bar a_u$, `s2` $= \\sum_u
    \\overline{d d^T}_u$, `s11` $= \\sum_u \\bar a_u \\bar a_u^T$, `s22` $= \\sum_u \\bar
    b_u^2$, `s12` $= \\sum_u \\bar a_u \\bar b_u$. Sums of disjoint sets of units add
    leaf by leaf (`jax.tree.map(jnp.add, a, b)`, or `psum` across devices).
    """

    units: Scalar
    s1: Float[Array, " k"]
    s2: Float[Array, "k k"]
    s11: Float[Array, "k k"]
    s22: Float[Array, " k"]
    s12: Float[Array, " k"]


def unit_sums(d: Float[Array, "k q U"], mask: Float[Array, " U"]) -> Sums:
    """The [`Sums`][] of `d`, grouped as `q` paths per unit, over the units with mask 1.

    **Arguments:**

    - `d`: the shifted quantity per path, with the `q` paths of each unit on axis 1.
    - `mask`: 1 for the units that count, 0 for padding.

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


def zero_sums(k: int, dtype) -> Sums:
    """Empty [`Sums`][] for a quantity of size `k`."""
    z1, z2 = jnp.zeros((k,), dtype), jnp.zeros((k, k), dtype)
    return Sums(jnp.zeros((), dtype), z1, z2, z2, z1, z1)


class Estimate(eqx.Module):
    """Estimates from [`Sums`][] with `q` paths per unit and a shift.

    **Fields:**

    - `mean`, `mean_stderr`: the sample mean and its standard error, `(k,)`.
    - `cov`: the sample covariance, `(k, k)` (divisor: paths minus one).
    - `var_stderr`: the standard error of the diagonal of `cov`, by the delta method.
    """

    mean: Float[Array, " k"]
    mean_stderr: Float[Array, " k"]
    cov: Float[Array, "k k"]
    var_stderr: Float[Array, " k"]


def estimate(s: Sums, q: int, shift: Float[Array, " k"]) -> Estimate:
    """The [`Estimate`][] of sums `s` of a quantity shifted by `shift`.

    **Arguments:**

    - `s`: the accumulated sums.
    - `q`: paths per unit (1, or 2 with antithetic pairs).
    - `shift`: the value subtracted from each sample.

    **Returns:**

    The [`Estimate`][].
    """
    U = s.units
    N = q * U
    m = s.s1 / U
    var_a = (jnp.diag(s.s11) - U * m * m) / (U - 1)
    cov = (q * s.s2 - N * jnp.outer(m, m)) / (N - 1)
    B = jnp.diag(s.s2)  # sum over units of the unit average of d^2
    Bm = B / U
    var_b = (s.s22 - U * Bm * Bm) / (U - 1)
    cov_ab = (s.s12 - U * m * Bm) / (U - 1)
    var_var = (var_b - 4 * m * cov_ab + 4 * m * m * var_a) / U
    return Estimate(
        mean=shift + m,
        mean_stderr=jnp.sqrt(jnp.clip(var_a, 0) / U),
        cov=0.5 * (cov + cov.T),
        var_stderr=jnp.sqrt(jnp.clip(var_var, 0)) * N / (N - 1),
    )
