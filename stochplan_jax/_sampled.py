"""Coefficients given by their values on a time grid: [`stochplan_jax.Sampled`][]."""

import abc
from typing import Literal

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._custom_types import COEFFICIENTS, Scalar, is_concrete, real_array

_KINDS = ("linear", "cubic")


class AbstractSampled(eqx.Module):
    """A coefficient known through its knots `ts`, between which it is interpolated.

    The sweep and the moments step onto the knots inside a stage (the interpolant's
    derivative jumps there), and a stage refuses one whose knots do not cover it. A
    subclass holds `ts` and defines `__call__(t)`; [`Sampled`][] is the one users build,
    and the nonlinear planner's deviation coefficients are others.
    """

    ts: eqx.AbstractVar[Float[Array, " k"]]

    @abc.abstractmethod
    def __call__(self, t: Scalar) -> Float[Array, "..."]:
        """The coefficient at time `t`, within `[ts[0], ts[-1]]`."""

    def knots(self, t0: Scalar, t1: Scalar) -> Float[Array, " k"]:
        """The knots strictly inside `(t0, t1)`, the others replaced by `t1`.

        A fixed-length array (as `jax.jit` needs), for a step-size controller's
        `jump_ts`: repeated entries and entries at the interval's end change nothing.

        **Arguments:**

        - `t0`, `t1`: an interval, `t0 < t1`.

        **Returns:**

        An array of shape `(k,)`.
        """
        inside = (self.ts > t0) & (self.ts < t1)
        return jnp.where(inside, self.ts, t1)

    def covers(self, t0: Scalar, t1: Scalar) -> jax.Array:
        """Whether the knots cover `[t0, t1]` (a bool array, traced under `jit`).

        **Arguments:**

        - `t0`, `t1`: an interval.

        **Returns:**

        `ts[0] <= t0` and `t1 <= ts[-1]`.
        """
        return (self.ts[0] <= t0) & (t1 <= self.ts[-1])


class Sampled(AbstractSampled):
    """A coefficient sampled on a time grid and interpolated between its knots.

    Any coefficient of a [`stochplan_jax.Stage`][] may be one (`A=Sampled(ts, As)`), as
    it may be any function of time. Linear interpolation is exact for piecewise-linear
    data; cubic interpolation is diffrax's Hermite cubic with derivatives from backward
    differences (`diffrax.backward_hermite_coefficients`), continuously differentiable
    at the knots. The values are leaves: `jax.grad` and [`stochplan_jax.tune`][] reach
    them.

    The grid must cover every stage the coefficient is used on: a stage refuses a
    `Sampled` whose knots end before the stage does, or start after it, rather than
    extrapolate. Between knots the interpolant is smooth but its derivative jumps at
    them (linear) or its second derivative does (cubic), so the sweep and the moments
    step onto each knot inside a stage (`knots`).

    **Arguments:**

    - `ts`: the knots, strictly increasing, shape `(k,)` with `k >= 2`.
    - `values`: the coefficient at each knot, shape `(k, ...)`: `values[i]` is the
      coefficient at `ts[i]`.
    - `interpolation`: `"linear"` (default) or `"cubic"`.
    - `derivatives`: with `"cubic"`, the values' time derivatives at the knots, shape
      `(k, ...)`: the Hermite cubic then takes these slopes instead of backward
      differences (fourth-order accurate where they are exact). None: backward
      differences.
    """

    ts: Float[Array, " k"]
    values: Float[Array, "k ..."]
    interpolation: Literal["linear", "cubic"] = eqx.field(static=True)
    coeffs: tuple | None

    def __init__(
        self,
        ts: ArrayLike,
        values: ArrayLike,
        interpolation: Literal["linear", "cubic"] = "linear",
        derivatives: ArrayLike | None = None,
    ):
        if interpolation not in _KINDS:
            raise ValueError(f"`interpolation` must be one of {_KINDS}; got {interpolation!r}.")
        ts = real_array(ts, "ts")
        values = real_array(values, "values")
        if ts.ndim != 1 or ts.shape[0] < 2:
            raise ValueError(
                f"`ts` must be a 1-d array of at least 2 knots; got shape {tuple(ts.shape)}."
            )
        if values.ndim < 1 or values.shape[0] != ts.shape[0]:
            raise ValueError(
                f"`values` must have one entry per knot, shape ({ts.shape[0]}, ...) for "
                f"{ts.shape[0]} knots; got shape {tuple(values.shape)}."
            )
        dtype = jnp.result_type(ts, values, jnp.float32)
        ts, values = ts.astype(dtype), values.astype(dtype)
        if is_concrete(ts):
            t = np.asarray(ts)
            if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
                raise ValueError(
                    f"`ts` must be finite and strictly increasing; got {t.tolist()[:8]}"
                    + (" ..." if t.size > 8 else "")
                    + "."
                )
        if is_concrete(values) and not np.all(np.isfinite(np.asarray(values))):
            raise ValueError("`values` must be finite; some entries are infinite or NaN.")
        self.ts = ts
        self.values = values
        self.interpolation = interpolation
        self.coeffs = None
        if derivatives is not None:
            if interpolation != "cubic":
                raise ValueError(
                    "`derivatives` go with `interpolation=\"cubic\"` (the Hermite cubic's "
                    f"slopes); got interpolation={interpolation!r}."
                )
            derivatives = real_array(derivatives, "derivatives").astype(dtype)
            if derivatives.shape != values.shape:
                raise ValueError(
                    f"`derivatives` must have the shape of `values`, {tuple(values.shape)}; "
                    f"got {tuple(derivatives.shape)}."
                )
            self.coeffs = hermite_coefficients(ts, values, derivatives)
        elif interpolation == "cubic":
            self.coeffs = dfx.backward_hermite_coefficients(ts, values)

    def _path(self):
        if self.interpolation == "linear":
            return dfx.LinearInterpolation(self.ts, self.values)
        return dfx.CubicInterpolation(self.ts, self.coeffs)

    def derivative(self, t: Scalar) -> Float[Array, "..."]:
        """The interpolant's derivative in time at `t` (one-sided at a knot).

        **Arguments:**

        - `t`: a scalar time within `[ts[0], ts[-1]]`.

        **Returns:**

        An array of shape `values.shape[1:]`.
        """
        return self._path().derivative(t)

    def __call__(self, t: Scalar) -> Float[Array, "..."]:
        """The interpolated coefficient at time `t`.

        **Arguments:**

        - `t`: a scalar time within `[ts[0], ts[-1]]`.

        **Returns:**

        An array of shape `values.shape[1:]`.
        """
        return self._path().evaluate(t)


def hermite_coefficients(
    ts: Float[Array, " k"], values: Float[Array, "k ..."], slopes: Float[Array, "k ..."]
) -> tuple:
    """The coefficients of the Hermite cubic through `values` with `slopes` at the
    knots, in the form `diffrax.CubicInterpolation` takes.

    On $[t_j, t_{j+1}]$, with $s = t - t_j$, $h = t_{j+1} - t_j$ and $\\delta =
    (y_{j+1} - y_j)/h$: $y_j + m_j s + (3\\delta - 2 m_j - m_{j+1}) s^2 / h +
    (m_j + m_{j+1} - 2\\delta) s^3 / h^2$.

    **Arguments:**

    - `ts`: the knots, `(k,)`.
    - `values`, `slopes`: the values and their derivatives at the knots, `(k, ...)`.

    **Returns:**

    `(d, c, b, a)`, each `(k - 1, ...)`: the cubic, quadratic, linear and constant
    coefficients of each interval.
    """
    h = (ts[1:] - ts[:-1]).reshape((-1,) + (1,) * (values.ndim - 1))
    y0, y1, m0, m1 = values[:-1], values[1:], slopes[:-1], slopes[1:]
    delta = (y1 - y0) / h
    return ((m0 + m1 - 2 * delta) / h**2, (3 * delta - 2 * m0 - m1) / h, m0, y0)


def stage_knots(stage, t_start: Scalar, length: Scalar) -> Float[Array, " k"] | None:
    """The knots of a stage's `Sampled` coefficients in its normalised time.

    **Arguments:**

    - `stage`: a [`stochplan_jax.Stage`][].
    - `t_start`, `length`: the stage's start $t_k$ and length $L$.

    **Returns:**

    The knots as $s = (t - t_k)/L$, clipped to $[0, 1]$ (one array for every `Sampled`
    coefficient of the stage), or None if it has none.
    """
    grids = [
        getattr(stage, k).ts for k in COEFFICIENTS if isinstance(getattr(stage, k), AbstractSampled)
    ]
    if not grids:
        return None
    return jnp.clip((jnp.concatenate(grids) - t_start) / length, 0.0, 1.0)


def with_knots(
    controller: dfx.AbstractStepSizeController, knots: Float[Array, " k"] | None
) -> dfx.AbstractStepSizeController:
    """`controller`, made to step onto `knots` (where a sampled coefficient's derivative
    jumps, so that an adaptive solver does not grind on the kink).

    **Arguments:**

    - `controller`: the solve's step-size controller.
    - `knots`: times in the solve's own time, or None.

    **Returns:**

    A `diffrax.ClipStepSizeController` around an adaptive `controller` with the knots
    added to its `step_ts` (merged with those of a `ClipStepSizeController` given);
    `controller` itself without knots or with a constant step size.
    """
    if knots is None:
        return controller
    if isinstance(controller, dfx.ClipStepSizeController):
        given = controller.step_ts
        return dfx.ClipStepSizeController(
            controller.controller,
            step_ts=knots if given is None else jnp.concatenate([given, knots]),
            jump_ts=controller.jump_ts,
            store_rejected_steps=controller.store_rejected_steps,
        )
    if not isinstance(controller, dfx.AbstractAdaptiveStepSizeController):
        return controller
    return dfx.ClipStepSizeController(controller, step_ts=knots)
