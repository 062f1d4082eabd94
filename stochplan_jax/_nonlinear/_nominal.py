"""The nominal trajectory on each stage's knots, and the forward pass that makes the
next one: the noise-free nonlinear closed loop under a deviation plan."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._augmented import coefficients
from .._jit import filter_jit
from .._ode_options import ODEOptions
from .._problem import Problem
from .._sampled import Sampled, with_knots
from .._solution import RESULTS, Plan, overflowed, stage_gains
from ._model import NonlinearProblem


class Nominal(eqx.Module):
    """A nominal trajectory $(\\bar x, \\bar u)$ at each stage's knots.

    Stage $k$'s knots are $t_k (1 - s_j) + t_{k+1} s_j$ for the normalised knots
    $s_j$ (so the first and last are the stage's ends exactly); between knots both are
    interpolated by Hermite cubics ([`stochplan_jax.Sampled`][]): the state with its
    own rate $f(t_j, \\bar x_j, \\bar u_j)$ as the slope at each knot (so that the
    interpolant is fourth-order accurate and the deviation problem's affine drift
    $c = f - d\\bar x/dt$ vanishes at the knots), the control with centred
    differences.

    **Fields:**

    - `s`: the normalised knots, `(K,)`, from 0 to 1.
    - `xs`: $\\bar x$ at the knots, `(N, K, n)`.
    - `us`: $\\bar u$ at the knots, `(N, K, m)`.
    - `rates`: $d\\bar x/dt$ at the knots, `(N, K, n)`: the drift there, as the
      forward pass computes it.
    """

    s: Float[Array, " K"]
    xs: Float[Array, "N K n"]
    us: Float[Array, "N K m"]
    rates: Float[Array, "N K n"]

    def times(self, problem: NonlinearProblem, k: int) -> Float[Array, " K"]:
        """Stage `k`'s knots in $t$."""
        t0 = problem.t0 if k == 0 else problem.stages[k - 1].t1
        return t0 * (1 - self.s) + problem.stages[k].t1 * self.s

    def state(self, problem: NonlinearProblem, k: int) -> Sampled:
        """$\\bar x(t)$ on stage `k`, interpolated."""
        return Sampled(self.times(problem, k), self.xs[k], "cubic", self.rates[k])

    def control(self, problem: NonlinearProblem, k: int) -> Sampled:
        """$\\bar u(t)$ on stage `k`, interpolated."""
        ts = self.times(problem, k)
        return Sampled(ts, self.us[k], "cubic", centred_slopes(ts, self.us[k]))


def centred_slopes(ts: Float[Array, " K"], values: Float[Array, "K ..."]) -> Float[Array, "K ..."]:
    """Second-order slopes at the knots: centred differences inside, the one-sided
    three-point differences at the ends (exact for quadratics on equal spacing).

    **Arguments:**

    - `ts`: the knots, `(K,)` with `K >= 3`.
    - `values`: the values at the knots, `(K, ...)`.

    **Returns:**

    The slopes, `(K, ...)`.
    """
    shape = (-1,) + (1,) * (values.ndim - 1)
    inner = (values[2:] - values[:-2]) / (ts[2:] - ts[:-2]).reshape(shape)
    h0, h1 = ts[1] - ts[0], ts[-1] - ts[-2]
    first = (-3 * values[0] + 4 * values[1] - values[2]) / (2 * h0)
    last = (3 * values[-1] - 4 * values[-2] + values[-3]) / (2 * h1)
    return jnp.concatenate([first[None], inner, last[None]])


def knots(count: int, dtype) -> Float[Array, " K"]:
    """`count` equally spaced normalised knots on [0, 1]."""
    return jnp.linspace(0.0, 1.0, count, dtype=dtype)


def across_knots(rate, ts, y0, saveat: dfx.SaveAt, options: ODEOptions, args=None) -> dfx.Solution:
    """One stage's ODE solve from its first knot to its last, made to step onto the
    knots between (where the interpolated nominal's derivative jumps).

    **Arguments:**

    - `rate`: the vector field, `rate(t, y, args)`.
    - `ts`: the stage's knots in $t$.
    - `y0`: the state at the first knot.
    - `saveat`: what to save.
    - `options`: the ODE options (their `throw` aside: the solve never raises, its
      `result` says how it went).
    - `args`: passed to `rate`.

    **Returns:**

    The `diffrax.Solution`.
    """
    return dfx.diffeqsolve(
        dfx.ODETerm(rate),
        options.solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=options.dt0,
        y0=y0,
        args=args,
        saveat=saveat,
        stepsize_controller=with_knots(options.stepsize_controller, ts[1:-1]),
        max_steps=options.max_steps,
        throw=False,
    )


@filter_jit
def forward(
    problem: NonlinearProblem,
    nominal: Nominal,
    deviation: Problem | None,
    plan: Plan | None,
    eps,
    options: ODEOptions,
) -> tuple[Nominal, RESULTS]:
    """The forward pass: the noise-free nonlinear closed loop from $x_0$.

    Under the deviation plan's policy around `nominal`, with its feed-forward (the
    constant column of $K$ and the multiplier's constant part) scaled by `eps`:
    $u = \\bar u(t) - K_x (x - \\bar x(t)) - \\epsilon K_1 - L \\lambda$, with
    $\\lambda = \\Lambda_x (x - \\bar x)(t_k) + \\epsilon \\Lambda_1$ at each segment
    start. With `plan` None: the open loop $u = \\bar u(t)$.

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `nominal`: the current [`stochplan_jax.Nominal`][].
    - `deviation`, `plan`: the deviation problem around it and its dense plan, or None.
    - `eps`: the feed-forward's scale, in (0, 1].
    - `options`: the ODE options of the solve.

    **Returns:**

    `(nominal, result)`: the new nominal at the same knots, and the solve's code
    (`RESULTS.non_finite_drift` where the drift returned infinity or NaN).
    """
    n = problem.x0.shape[0]
    x = problem.x0
    xs, us, rates = [], [], []
    result = RESULTS.successful
    lam = None
    for k, stage in enumerate(problem.stages):
        ts = nominal.times(problem, k)
        t_start = ts[0]
        ubar = nominal.control(problem, k)
        xbar = nominal.state(problem, k)
        sol = None if plan is None else plan.stages[k]
        if sol is not None and sol.segment_start:
            lam = None
            if sol.multiplier_map is not None:
                Lam = sol.multiplier_map
                lam = Lam[:, :n] @ (x - xbar(t_start)) + eps * Lam[:, n]

        def control(t, x, sol=sol, ubar=ubar, xbar=xbar, k=k, t_start=t_start, lam=lam):
            if sol is None:
                return ubar(t)
            xi = x - xbar(t)
            K, L = stage_gains(sol, coefficients(deviation.stages[k], t), t - t_start)
            v = -K[:, :n] @ xi - eps * K[:, n]
            if L is not None:
                v = v - L @ lam[: L.shape[1]]
            return ubar(t) + v

        def rate(t, x, args, stage=stage, control=control):
            return stage.drift(t, x, control(t, x), args)

        # t1: the last accepted state, on failure too
        out = across_knots(rate, ts, x, dfx.SaveAt(ts=ts, t1=True), options, problem.args)
        X, last = out.ys[:-1], out.ys[-1]
        code = RESULTS.promote(out.result)
        blown = overflowed(code, last, rate(out.ts[-1], last, problem.args))
        blown |= (code == RESULTS.successful) & ~jnp.all(jnp.isfinite(X))
        code = RESULTS.where(blown, RESULTS.non_finite_drift, code)
        result = RESULTS.where(result == RESULTS.successful, code, result)
        U = jax.vmap(control)(ts, X)
        xs.append(X)
        us.append(U)
        rates.append(jax.vmap(stage.drift, in_axes=(0, 0, 0, None))(ts, X, U, problem.args))
        x = X[-1]
    new = Nominal(nominal.s, jnp.stack(xs), jnp.stack(us), jnp.stack(rates))
    return new, result
