"""Path functionals: per-path quantities reduced on the fly during a simulation.

A functional sees one path at a time (the engine vectorises it over paths): it starts
from `init(t0, x0)`, is updated by `step` after every time step, and `value` turns its
state into the per-path result, whose mean and standard error the Monte Carlo run
reports. Nothing per step is stored.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .._custom_types import Scalar


class AbstractPathFunctional(eqx.Module):
    """A quantity of one path, accumulated step by step.

    Subclasses hold `fn` and define `init`, `step` and `value`; each acts on a single
    path.

    **Fields:**

    - `fn`: the function of one path's values that the functional reduces (its
      arguments are the subclass's to state, as `RunningMaximum`'s `fn(t, x)`); it is
      checked to be callable when the functional is built.
    """

    fn: eqx.AbstractVar[Callable]

    def __check_init__(self):
        fn = self.fn
        if not callable(fn):
            raise ValueError(
                f"`{type(self).__name__}(fn)` needs a function of one path's values "
                f"(see its docstring); got {fn!r} ({type(fn).__name__})."
            )

    @abc.abstractmethod
    def init(self, t: Scalar, x: Float[Array, " n"]) -> PyTree:
        """The state at the initial time `t` and state `x`."""

    @abc.abstractmethod
    def step(
        self, t: Scalar, x: Float[Array, " n"], u: Float[Array, " m"], h: Scalar, state: PyTree
    ) -> PyTree:
        """Update after a step of length `h` that applied control `u` and reached `x` at `t`."""

    @abc.abstractmethod
    def value(self, state: PyTree) -> Float[Array, "..."]:
        """The path's value (a scalar or a small array)."""


class RunningMaximum(AbstractPathFunctional):
    """$\\max_t f(t, X(t))$ over the simulation grid (including $t_0$).

    **Arguments:**

    - `fn`: `fn(t, x) -> scalar` for one path.
    """

    fn: Callable

    def init(self, t, x):
        return jnp.asarray(self.fn(t, x), x.dtype)

    def step(self, t, x, u, h, state):
        return jnp.maximum(state, self.fn(t, x))

    def value(self, state):
        return state


class Event(AbstractPathFunctional):
    """The indicator that $f(t, X(t)) > 0$ at some grid time: its mean is the event's
    probability (e.g. "the robot left the corridor").

    **Arguments:**

    - `fn`: `fn(t, x) -> scalar` for one path, positive where the event happens.
    """

    fn: Callable

    def init(self, t, x):
        return jnp.asarray(self.fn(t, x) > 0, x.dtype)

    def step(self, t, x, u, h, state):
        return jnp.maximum(state, (self.fn(t, x) > 0).astype(state.dtype))

    def value(self, state):
        return state


class Integral(AbstractPathFunctional):
    """$\\int f(t, X(t), u(t))\\,dt$ by the left-point rule on the simulation grid, the
    rule the engine uses for the running cost (e.g. the energy $\\int |u|^2 dt$).

    **Arguments:**

    - `fn`: `fn(t, x, u) -> scalar` for one path.
    """

    fn: Callable

    def init(self, t, x):
        return (jnp.zeros((), x.dtype), t, x)

    def step(self, t, x, u, h, state):
        total, t_prev, x_prev = state
        return (total + h * self.fn(t_prev, x_prev, u), t, x)

    def value(self, state):
        return state[0]


class Terminal(AbstractPathFunctional):
    """$f(X(t_N))$, a function of the final state (e.g. a squared miss distance).

    **Arguments:**

    - `fn`: `fn(x) -> scalar or array` for one path.
    """

    fn: Callable

    def init(self, t, x):
        return jnp.asarray(self.fn(x), x.dtype)

    def step(self, t, x, u, h, state):
        return jnp.asarray(self.fn(x), state.dtype)

    def value(self, state):
        return state


class AtTime(AbstractPathFunctional):
    """$f(X(t^*))$ at a given time $t^*$: the value at the first grid time within half a
    step of it or after it (the engines step onto every stage's end, so at a waypoint
    this is the state there), e.g. an indicator at a waypoint, whose mean is a
    probability.

    **Arguments:**

    - `fn`: `fn(x) -> scalar or array` for one path.
    - `t`: the time $t^*$, a Python number (part of the compiled program's identity).
    """

    fn: Callable
    t: float = eqx.field(static=True)

    def __init__(self, fn: Callable, t: float):
        self.fn = fn
        self.t = float(t)

    def init(self, t, x):
        value = jnp.asarray(self.fn(x), x.dtype)
        reached = t >= self.t
        return reached, jnp.where(reached, value, jnp.zeros_like(value))

    def step(self, t, x, u, h, state):
        # the grid time within half a step of t* is t* (the engines step onto a stage's
        # end, which the rounding of t0 + k h may leave an ulp short of, in float32)
        done, value = state
        now = ~done & (t >= self.t - 0.5 * h)
        return done | now, jnp.where(now, jnp.asarray(self.fn(x), value.dtype), value)

    def value(self, state):
        return state[1]
