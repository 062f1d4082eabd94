"""Differentiable objectives from the exact moments: variances, energy, tail surrogates.

Each takes a [`stochplan_jax.Moments`][] and returns a scalar that is smooth in the
problem's leaves, so `jax.grad` of `lambda p: f(sp.moments(sp.solve(p)), ...)` tunes it.
Waypoint indices `k` count the times $t_0, \\ldots, t_N$ (`k = 0` is the start).
"""

import jax.numpy as jnp
from jax.scipy.special import ndtr
from jaxtyping import Array, Float

from ._checks import checked_index, checked_value
from ._custom_types import ArrayLike, Scalar, is_concrete, real_array
from ._moments import Moments


def _moments(mom) -> Moments:
    if not isinstance(mom, Moments):
        raise ValueError(
            f"`mom` must be the Moments from `sp.moments(plan)`; got {type(mom).__name__}."
        )
    return mom


def _waypoint(mom: Moments, k):
    """`k` as a waypoint index in `0..N`: a Python or numpy integer now, a traced integer
    at run time (`eqx.error_if`: an index out of range would be clamped, silently)."""
    return checked_index(k, mom.mean.shape[0], "k", "a waypoint index")


def _vector(x, size: int, name: str) -> Float[Array, " size"]:
    x = real_array(x, name)
    if x.shape != (size,):
        raise ValueError(f"`{name}` must have shape ({size},); got {x.shape}.")
    return x


def _output_matrix(C, n: int, name: str = "C") -> Float[Array, "p n"]:
    C = real_array(C, name)
    if C.ndim != 2 or C.shape[1] != n:
        raise ValueError(f"`{name}` must have shape (p, {n}); got {C.shape}.")
    return C


def _scalar(x, name: str, positive: bool = False) -> Scalar:
    x = real_array(x, name)
    if x.shape != ():
        raise ValueError(f"`{name}` must be a scalar; got shape {x.shape}.")
    if positive:
        kind = "a positive, finite number" if is_concrete(x) else "positive and finite"
        return checked_value(
            x, lambda xp, v: ~xp.isfinite(v) | (v <= 0), f"`{name}` must be {kind}", float
        )
    return checked_value(x, lambda xp, v: ~xp.isfinite(v), f"`{name}` must be finite", float)


def output_mean_and_variance(mom: Moments, k: int, c: ArrayLike) -> tuple[Scalar, Scalar]:
    """$E\\{c^T X(t_k)\\}$ and $\\mathrm{Var}\\{c^T X(t_k)\\}$ for an output vector `c`.

    **Arguments:**

    - `mom`: exact moments.
    - `k`: the waypoint index in $0..N$.
    - `c`: the output, shape `(n,)`.

    **Returns:**

    `(mean, variance)`, two scalars.
    """
    mom = _moments(mom)
    k = _waypoint(mom, k)
    c = _vector(c, mom.mean.shape[1], "c")
    return c @ mom.mean[k], c @ mom.cov[k] @ c


def position_spread(mom: Moments, k: int, C: ArrayLike) -> Scalar:
    """The RMS spread $\\sqrt{\\mathrm{tr}(C\\,\\mathrm{Cov}\\{X(t_k)\\}\\,C^T)}$ of an output.

    For the robot's position rows this is the root-mean-square distance of $(x, y)(t_k)$
    from its mean.

    **Arguments:**

    - `mom`: exact moments; `k`: the waypoint index in $0..N$; `C`: `(p, n)`.

    **Returns:**

    A scalar $\\ge 0$.
    """
    mom = _moments(mom)
    k = _waypoint(mom, k)
    C = _output_matrix(C, mom.mean.shape[1])
    return jnp.sqrt(jnp.trace(C @ mom.cov[k] @ C.T))


def expected_energy(mom: Moments) -> Scalar:
    """$E \\int_{t_0}^{t_N} |u|^2 dt$ under the plan's policy.

    **Arguments:**

    - `mom`: exact moments.

    **Returns:**

    A scalar.
    """
    return jnp.sum(_moments(mom).energy)


def gaussian_tail(mom: Moments, k: int, c: ArrayLike, level: ArrayLike) -> Scalar:
    """$P\\{c^T X(t_k) > \\text{level}\\}$ if $c^T X(t_k)$ were Gaussian with its exact moments.

    Multiplicative noise makes $X$ non-Gaussian, so this is a smooth surrogate, not the
    probability; [`stochplan_jax.cantelli_tail`][] is a true upper bound.

    **Arguments:**

    - `mom`: exact moments; `k`: the waypoint index; `c`: `(n,)`; `level`: a scalar.

    **Returns:**

    $\\Phi((\\mu - \\text{level}) / \\sigma)$, a scalar in $[0, 1]$.
    """
    mu, var = output_mean_and_variance(mom, k, c)
    level = _scalar(level, "level")
    # a deterministic output (zero variance, e.g. at t0): the probability itself, 0 or
    # 1, not 0/0; the variance is replaced inside the square root so that its gradient
    # stays finite too
    spread = jnp.sqrt(jnp.where(var > 0, var, 1.0))
    return jnp.where(var > 0, ndtr((mu - level) / spread), (mu > level).astype(mu.dtype))


def cantelli_tail(mom: Moments, k: int, c: ArrayLike, level: ArrayLike) -> Scalar:
    """Cantelli's bound on $P\\{c^T X(t_k) \\ge \\text{level}\\}$, for any distribution.

    $\\sigma^2 / (\\sigma^2 + a^2)$ with $a = \\text{level} - \\mu > 0$, and 1 for $a \\le 0$
    (continuously differentiable at $a = 0$).

    **Arguments:**

    - `mom`: exact moments; `k`: the waypoint index; `c`: `(n,)`; `level`: a scalar.

    **Returns:**

    A scalar in $(0, 1]$.
    """
    mu, var = output_mean_and_variance(mom, k, c)
    a = jnp.maximum(_scalar(level, "level") - mu, 0.0)
    total = var + a**2  # 0 only for a deterministic output at or above the level: bound 1
    return jnp.where(total > 0, var / jnp.where(total > 0, total, 1.0), 1.0)


def ball_exit_bound(
    mom: Moments, k: int, C: ArrayLike, centre: ArrayLike, radius: ArrayLike
) -> Scalar:
    """Markov's bound on $P\\{|C X(t_k) - \\text{centre}| \\ge r\\}$: $E|CX - c|^2 / r^2$.

    **Arguments:**

    - `mom`: exact moments; `k`: the waypoint index; `C`: `(p, n)`; `centre`: `(p,)`;
      `radius`: $r > 0$.

    **Returns:**

    A scalar $\\ge 0$ (a bound, so possibly above 1).
    """
    mom = _moments(mom)
    k = _waypoint(mom, k)
    C = _output_matrix(C, mom.mean.shape[1])
    centre = _vector(centre, C.shape[0], "centre")
    radius = _scalar(radius, "radius", positive=True)
    offset: Float[Array, " p"] = C @ mom.mean[k] - centre
    return (jnp.trace(C @ mom.cov[k] @ C.T) + offset @ offset) / radius**2
