"""Differentiable objectives from the exact moments: variances, energy, tail surrogates.

Each takes a [`stochplan_jax.Moments`][] and returns a scalar that is smooth in the
problem's leaves, so `jax.grad` of `lambda p: f(sp.moments(sp.solve(p)), ...)` tunes it.
Waypoint indices `k` count the times $t_0, \\ldots, t_N$ (`k = 0` is the start).
"""

import jax.numpy as jnp
from jax.scipy.special import ndtr
from jaxtyping import Array, Float

from ._custom_types import ArrayLike, Scalar
from ._moments import Moments


def output_mean_and_variance(mom: Moments, k: int, c: ArrayLike) -> tuple[Scalar, Scalar]:
    """$E\\{c^T X(t_k)\\}$ and $\\mathrm{Var}\\{c^T X(t_k)\\}$ for an output vector `c`.

    **Arguments:**

    - `mom`: exact moments.
    - `k`: the waypoint index in $0..N$.
    - `c`: the output, shape `(n,)`.

    **Returns:**

    `(mean, variance)`, two scalars.
    """
    c = jnp.asarray(c)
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
    C = jnp.asarray(C)
    return jnp.sqrt(jnp.trace(C @ mom.cov[k] @ C.T))


def expected_energy(mom: Moments) -> Scalar:
    """$E \\int_{t_0}^{t_N} |u|^2 dt$ under the plan's policy.

    **Arguments:**

    - `mom`: exact moments.

    **Returns:**

    A scalar.
    """
    return jnp.sum(mom.energy)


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
    return ndtr((mu - level) / jnp.sqrt(var))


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
    a = jnp.maximum(level - mu, 0.0)
    return var / (var + a**2)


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
    C, centre = jnp.asarray(C), jnp.asarray(centre)
    offset: Float[Array, " p"] = C @ mom.mean[k] - centre
    return (jnp.trace(C @ mom.cov[k] @ C.T) + offset @ offset) / radius**2
