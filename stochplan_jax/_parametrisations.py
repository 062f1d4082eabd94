"""Maps from unconstrained parameters to a problem's constrained leaves, for tuning.

A Module rebuilt by a pytree operation skips `__init__`, so a tuned problem keeps its
invariants (a weight $\\ge 0$, $R \\succ 0$, a waypoint on a line) by parametrisation: the
optimiser moves an unconstrained $u$, and the problem holds `forward(u)`.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from ._checks import check_finite
from ._custom_types import ArrayLike, as_float_array, is_concrete


def _checked_finite(x, name: str):
    check_finite(x, name)  # an infinite bound or a NaN floor made the objective NaN
    return x


class AbstractParametrisation(eqx.Module):
    """A smooth bijection (or surjection) from unconstrained $u$ to a constrained value.

    Subclasses define `forward(u)` (what the problem holds) and `inverse(value)` (the
    $u$ a given starting value corresponds to).
    """

    @abc.abstractmethod
    def forward(self, u: Float[Array, "..."]) -> Float[Array, "..."]:
        """The constrained value for the unconstrained parameter `u`."""

    @abc.abstractmethod
    def inverse(self, value: Float[Array, "..."]) -> Float[Array, "..."]:
        """An unconstrained parameter whose `forward` is `value`."""


class Unconstrained(AbstractParametrisation):
    """The identity: the leaf is tuned as it is (a waypoint $\\alpha$, a time, $x_0$)."""

    def forward(self, u):
        return u

    def inverse(self, value):
        return jnp.asarray(value)


class Positive(AbstractParametrisation):
    """$x = \\text{floor} + \\mathrm{softplus}(u)$: a weight $w > \\text{floor}$.

    **Arguments:**

    - `floor`: the lower bound (default 0), never reached.
    """

    floor: Float[Array, ""]

    def __init__(self, floor: ArrayLike = 0.0):
        self.floor = _checked_finite(as_float_array(floor, "floor"), "floor")

    def forward(self, u):
        return self.floor + jax.nn.softplus(u)

    def inverse(self, value):
        value = jnp.asarray(value)
        _check_inside(value, self.floor, None, "Positive")
        excess = value - self.floor
        # log(expm1(x)), written to stay finite for large x
        return excess + jnp.log(-jnp.expm1(-excess))


class Interval(AbstractParametrisation):
    """$x = a + (b - a)\\,\\sigma(u)$: a value in the open interval $(a, b)$, e.g. a time.

    **Arguments:**

    - `lower`, `upper`: the bounds $a < b$ (scalars or arrays broadcasting with the leaf).
    """

    lower: Float[Array, "..."]
    upper: Float[Array, "..."]

    def __init__(self, lower: ArrayLike, upper: ArrayLike):
        # an infinite bound made the map's scale infinite, and the objective NaN
        self.lower = _checked_finite(as_float_array(lower, "lower"), "lower")
        self.upper = _checked_finite(as_float_array(upper, "upper"), "upper")
        if not np.all(np.asarray(self.lower) < np.asarray(self.upper)):
            raise ValueError(
                f"`Interval` needs lower < upper; got lower = {np.asarray(self.lower)}, "
                f"upper = {np.asarray(self.upper)}."
            )

    def forward(self, u):
        return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(u)

    def inverse(self, value):
        value = jnp.asarray(value)
        _check_inside(value, self.lower, self.upper, "Interval")
        f = (value - self.lower) / (self.upper - self.lower)
        return jnp.log(f) - jnp.log1p(-f)


class PositiveDefinite(AbstractParametrisation):
    """$X = L L^T + \\varepsilon I$ with $L$ lower triangular: a cost matrix $R \\succ 0$.

    The unconstrained parameter is a square matrix whose lower triangle is $L$ (its
    strict upper triangle has no effect).

    **Arguments:**

    - `eps`: the floor $\\varepsilon > 0$ of the eigenvalues.
    """

    eps: Float[Array, ""]

    def __init__(self, eps: ArrayLike = 1e-8):
        self.eps = _checked_finite(as_float_array(eps, "eps"), "eps")
        if is_concrete(self.eps) and not np.all(np.asarray(self.eps) > 0):
            # a negative floor let the map reach matrices that are not positive definite
            raise ValueError(
                f"`PositiveDefinite(eps=...)` must be > 0; got {np.asarray(self.eps).tolist()}."
            )

    def forward(self, u):
        L = jnp.tril(u)
        return L @ L.T + self.eps * jnp.eye(u.shape[-1], dtype=u.dtype)

    def inverse(self, value):
        value = jnp.asarray(value)
        if value.ndim != 2 or value.shape[0] != value.shape[1]:
            raise ValueError(f"`PositiveDefinite` needs a square matrix; got shape {value.shape}.")
        shifted = value - self.eps * jnp.eye(value.shape[0], dtype=value.dtype)
        L = jnp.linalg.cholesky(0.5 * (shifted + shifted.T))
        if not bool(jnp.all(jnp.isfinite(L))):
            raise ValueError(
                "`PositiveDefinite` needs a symmetric matrix with eigenvalues above "
                f"eps = {float(self.eps):g} to start from; got {np.asarray(value).tolist()}."
            )
        return L


class Map(AbstractParametrisation):
    """A user map, e.g. a waypoint on a line: `Map(lambda a: a * d, lambda x: x @ d)`.

    **Arguments:**

    - `forward`: $u \\mapsto$ the leaf's value (a differentiable JAX function).
    - `inverse`: the leaf's starting value $\\mapsto u$. It only sets the starting point,
      so a left inverse on the constraint set is enough.
    """

    to_value: Callable = eqx.field(static=True)
    to_parameter: Callable = eqx.field(static=True)

    def __init__(self, forward: Callable, inverse: Callable):
        if not (callable(forward) and callable(inverse)):
            raise ValueError("`Map(forward, inverse)` needs two callables.")
        self.to_value = forward
        self.to_parameter = inverse

    def forward(self, u):
        return self.to_value(u)

    def inverse(self, value):
        return jnp.asarray(self.to_parameter(jnp.asarray(value)))


def _check_inside(value, lower, upper, name: str) -> None:
    """A starting value on or outside the boundary has no finite parameter: say so."""
    v = np.asarray(value)
    bad = ~(v > np.asarray(lower))
    if upper is not None:
        bad = bad | ~(v < np.asarray(upper))
    if np.any(bad):
        bounds = (
            f"> {np.asarray(lower)}"
            if upper is None
            else (f"in ({np.asarray(lower)}, {np.asarray(upper)})")
        )
        raise ValueError(
            f"`{name}` needs a starting value {bounds} (the bounds themselves map to "
            f"an infinite parameter); got {v.tolist()}."
        )


def broadcast_parametrisations(
    parametrisation: "AbstractParametrisation | PyTree", values: PyTree, name: str
) -> list[AbstractParametrisation]:
    """One parametrisation per leaf of `values`, from one or a matching pytree of them."""
    leaves = jax.tree_util.tree_leaves(values)
    is_param = lambda x: isinstance(x, AbstractParametrisation)  # noqa: E731
    if is_param(parametrisation):
        return [parametrisation] * len(leaves)
    given = jax.tree_util.tree_leaves(parametrisation, is_leaf=is_param)
    if len(given) != len(leaves) or not all(is_param(g) for g in given):
        raise ValueError(
            f"`{name}` must be one parametrisation or one per tuned leaf ({len(leaves)} "
            f"leaves); got {len(given)} item(s): {parametrisation!r}."
        )
    return given
