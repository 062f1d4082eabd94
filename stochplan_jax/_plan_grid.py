"""The plan saved on a grid of times: the sweep's values and the feedback gains there.

`solve(problem, ts=...)` saves, on every stage, $\\hat P$, $\\hat N$, $W$ and the gains
$K$, $L$ of the control $u = -K \\hat x - L \\lambda$ at the given times: the ODE solver
writes its state at those times as it passes them (diffrax's `SaveAt(ts=...)`), so no
dense solution is kept. With `dense=False` under `jax.jit` the plan then holds no buffer
of `max_steps` steps per stage: only the grid, once per stage. Each stage saves every
time of the grid, clipped into the stage (a time before the stage reads its start, one
after it its end), so that the shapes do not depend on where the times fall;
[`stochplan_jax.PlanGrid`][] takes each time from the stage that holds it.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._augmented import coefficients, hat
from ._custom_types import ArrayLike


class StageGrid(eqx.Module):
    """One stage's sweep at every time of the grid, each time clipped into the stage.

    **Fields:**

    - `Phat`: $\\hat P_k(t_i)$, `(T, n+1, n+1)`.
    - `Nhat`: $\\hat N_k(t_i)$, `(T, n+1, p)`, or None without a constraint ahead.
    - `W`: the Gramian $W_k(t_i)$, `(T, p, p)`, or None.
    - `K`: the feedback gain $K(t_i)$, `(T, m, n+1)`.
    - `L`: the multiplier gain $L(t_i)$, `(T, m, p)`, or None.
    """

    Phat: Float[Array, "T n1 n1"]
    Nhat: Float[Array, "T n1 p"] | None
    W: Float[Array, "T p p"] | None
    K: Float[Array, "T m n1"]
    L: Float[Array, "T m p"] | None


def stage_times(ts: Float[Array, " T"], t_start, t1) -> Float[Array, " T"]:
    """The grid's times clipped into the stage $[t_k, t_{k+1}]$."""
    return jnp.clip(ts, t_start, t1)


def stage_grid(stage, times, Phat, Nhat, W) -> StageGrid:
    """The gains at the grid's times from the sweep's values there.

    **Arguments:**

    - `stage`: the [`stochplan_jax.Stage`][].
    - `times`: the grid's times clipped into the stage, `(T,)` (see [`stage_times`][]).
    - `Phat`, `Nhat`, `W`: the sweep's values at those times (of the constraints as
      given, not of the sweep's scaled rows), `Nhat` and `W` None without a constraint.

    **Returns:**

    The stage's [`stochplan_jax.StageGrid`][].
    """

    def gains(t, Ph, Nh):
        c = coefficients(stage, t)
        ito = c.ito_terms(Ph[:-1, :-1])
        K = c.feedback_gain(Ph, ito)[1]
        return K, None if Nh is None else c.multiplier_gain(Nh, ito)[1]

    K, L = jax.vmap(gains)(times, Phat, Nhat)
    return StageGrid(Phat=Phat, Nhat=Nhat, W=W, K=K, L=L)


class PlanGrid(eqx.Module):
    """The plan on a grid of times, each time read from the stage that holds it.

    Returned by [`stochplan_jax.Plan.on_grid`][] for a plan solved with
    `solve(problem, ts=...)`. Time $t_i$ belongs to stage $k$ with
    $t_k \\le t_i < t_{k+1}$ (the last stage holds $t_N$ too): at a waypoint time the
    next stage's values, which the policy uses from there on.

    **Fields:**

    - `ts`: the times, `(T,)`.
    - `stage`: the stage that holds each time, `(T,)` integers.
    - `Phat`, `K`: $\\hat P(t_i)$ and the feedback gain, `(T, n+1, n+1)` and
      `(T, m, n+1)`.
    - `Nhat`, `W`, `L`: the multiplier part $\\hat N(t_i)$, the Gramian and the
      multiplier gain, `(T, n+1, q)`, `(T, q, q)` and `(T, m, q)`, with `q` the widest
      multiplier of any stage: stage $k$'s $p_k$ columns first, zeros after them. None
      if no stage has a constraint ahead.
    - `width`: $p_k$ of the stage that holds each time, `(T,)` integers: how many
      entries of the held multiplier its control reads.
    """

    ts: Float[Array, " T"]
    stage: Int[Array, " T"]
    Phat: Float[Array, "T n1 n1"]
    K: Float[Array, "T m n1"]
    Nhat: Float[Array, "T n1 q"] | None
    W: Float[Array, "T q q"] | None
    L: Float[Array, "T m q"] | None
    width: Int[Array, " T"]

    def control(self, i: int, x: ArrayLike, lam: ArrayLike | None = None) -> Float[Array, " m"]:
        """The control $u = -K(t_i) \\hat x - L(t_i) \\lambda$ at grid time `ts[i]`.

        **Arguments:**

        - `i`: the index of the grid time.
        - `x`: the state, `(n,)`.
        - `lam`: the multiplier held on the stage that holds `ts[i]` (from
          [`stochplan_jax.Plan.multiplier`][]), `(p_k,)`; None where no constraint
          lies ahead.

        **Returns:**

        The control, `(m,)`.
        """
        u = -self.K[i] @ hat(jnp.asarray(x))
        if lam is None:
            return u
        lam = jnp.asarray(lam)
        width = self.width[i]
        if not isinstance(width, jax.core.Tracer) and int(width) != lam.shape[0]:
            raise ValueError(
                f"`lam` must be the multiplier held at ts[{i}], of shape ({int(width)},); "
                f"got {lam.shape}."
            )
        return u - self.L[i][:, : lam.shape[0]] @ lam


def plan_grid(solutions: tuple, ts: Float[Array, " T"]) -> PlanGrid:
    """The [`stochplan_jax.PlanGrid`][] of a plan's stage solutions.

    **Arguments:**

    - `solutions`: the plan's [`stochplan_jax.StageSolution`][]s, first to last, each
      with a [`stochplan_jax.StageGrid`][] in `grid`.
    - `ts`: the grid's times.

    **Returns:**

    The grid, each time read from the stage that holds it.
    """
    if len(solutions) > 1:
        ends = jnp.stack([jnp.asarray(sol.t1, ts.dtype) for sol in solutions[:-1]])
        owner = jnp.searchsorted(ends, ts, side="right")
    else:
        owner = jnp.zeros(ts.shape, int)
    widths = [0 if sol.grid.Nhat is None else sol.grid.Nhat.shape[-1] for sol in solutions]
    q = max(widths)

    def pick(name: str, axes: tuple = ()):
        """Field `name` of each time's own stage, the multiplier `axes` padded to `q`."""
        out = 0
        for k, sol in enumerate(solutions):
            value = getattr(sol.grid, name)
            if value is None:
                continue
            pad = [(0, q - value.shape[a] if a in axes else 0) for a in range(value.ndim)]
            value = jnp.pad(value, pad)
            mine = (owner == k).reshape((-1,) + (1,) * (value.ndim - 1))
            out = out + jnp.where(mine, value, 0)  # `where`: another stage's inf stays out
        return out

    multiplier = dict(Nhat=None, W=None, L=None)
    if q:
        multiplier = dict(Nhat=pick("Nhat", (2,)), W=pick("W", (1, 2)), L=pick("L", (2,)))
    return PlanGrid(
        ts=ts,
        stage=owner,
        Phat=pick("Phat"),
        K=pick("K"),
        width=jnp.asarray(widths)[owner],
        **multiplier,
    )
