"""The deviation problem around a nominal trajectory (notes §10): a linear
[`stochplan_jax.Problem`][] in $\\xi = X - \\bar x$, $v = u - \\bar u$ whose
coefficients are the nonlinear model's derivatives on the interpolated nominal."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._custom_types import Scalar, is_concrete
from .._jit import filter_jit
from .._problem import Constraint, Penalty, Problem, Stage
from .._sampled import AbstractSampled, Sampled
from ._model import NonlinearProblem, NonlinearStage
from ._nominal import Nominal

# the deviation problem's coefficients, each a derivative of the model
_DYNAMICS = ("A", "B", "c")
NOISE = ("G", "H", "G0")
_COSTS = ("Q", "S", "R", "q", "r", "rho")


class Linearised(AbstractSampled):
    """One coefficient of the deviation problem: a derivative of the nonlinear model on
    the nominal $(\\bar x(t), \\bar u(t))$, evaluated exactly at every $t$ (the nominal
    is interpolated between its knots, the derivatives are not).

    With the affine drift $c = f(t, \\bar x, \\bar u) - d\\bar x/dt$ the deviation
    problem is the exact linearisation around the interpolated nominal, whatever that
    nominal is: for a linear model it is the problem itself.

    **Fields:**

    - `ts`: the nominal's knots on the stage.
    - `xbar`, `ubar`: the nominal, interpolated ([`stochplan_jax.Sampled`][]).
    - `stage`: the [`stochplan_jax.NonlinearStage`][].
    - `args`: the problem's `args`.
    - `damping`: $\\mu$, added to $Q$ and $R$ (Levenberg–Marquardt).
    - `name`: which coefficient (`"A"`, `"B"`, `"c"`, `"G"`, `"H"`, `"G0"`, `"Q"`,
      `"S"`, `"R"`, `"q"`, `"r"`, `"rho"`).
    """

    ts: Float[Array, " K"]
    xbar: Sampled
    ubar: Sampled
    stage: NonlinearStage
    args: Any
    damping: Scalar
    name: str = eqx.field(static=True)

    @eqx.filter_jit  # one program per coefficient for the eager calls of the checks
    def __call__(self, t: Scalar) -> Float[Array, "..."]:
        x, u = self.xbar(t), self.ubar(t)
        return _coefficient(self.stage, self.name, t, x, u, self.args, self.damping, self.xbar)


def _coefficient(stage: NonlinearStage, name: str, t, x, u, args, damping, xbar=None):
    """Coefficient `name` of the deviation problem at $(t, x, u)$."""
    n, m = x.shape[0], u.shape[0]
    if name == "A":
        return jax.jacfwd(stage.drift, argnums=1)(t, x, u, args)
    if name == "B":
        return jax.jacfwd(stage.drift, argnums=2)(t, x, u, args)
    if name == "c":
        return stage.drift(t, x, u, args) - xbar.derivative(t)
    if name == "G0":
        return stage.diffusion(t, x, u, args)
    if name == "G":  # G[i] = d sigma / d x_i, (n, n, d)
        return jnp.moveaxis(jax.jacfwd(stage.diffusion, argnums=1)(t, x, u, args), -1, 0)
    if name == "H":  # H[j] = d sigma / d u_j, (m, n, d)
        return jnp.moveaxis(jax.jacfwd(stage.diffusion, argnums=2)(t, x, u, args), -1, 0)
    if stage.cost is None:
        zeros = {"Q": (n, n), "S": (n, m), "R": (m, m), "q": (n,), "r": (m,), "rho": ()}
        value = jnp.zeros(zeros[name], x.dtype)
        return value + damping * jnp.eye(n if name == "Q" else m) if name in "QR" else value
    z = jnp.concatenate([x, u])

    def cost(z):
        return stage.cost(t, z[:n], z[n:], args)

    if name == "rho":
        return cost(z)
    if name in ("q", "r"):
        g = 0.5 * jax.grad(cost)(z)
        return g[:n] if name == "q" else g[n:]
    h = 0.5 * jax.hessian(cost)(z)
    h = 0.5 * (h + h.T)
    if name == "Q":
        return h[:n, :n] + damping * jnp.eye(n)
    if name == "S":
        return h[:n, n:]
    return h[n:, n:] + damping * jnp.eye(m)


@filter_jit
def _noise_at_knots(stage: NonlinearStage, ts, xs, us, args) -> dict:
    """The noise coefficients at every knot (to leave out those that are zero)."""

    def at(t, x, u):
        return {k: _coefficient(stage, k, t, x, u, args, 0.0) for k in NOISE}

    return jax.vmap(at)(ts, xs, us)


def deviation_problem(problem: NonlinearProblem, nominal: Nominal, damping: float = 0.0) -> Problem:
    """The linear problem in the deviation $(\\xi, v)$ from `nominal` (notes §10).

    $A = f_x$, $B = f_u$, $c = f - d\\bar x/dt$, $G_i = \\partial\\sigma/\\partial x_i$,
    $H_j = \\partial\\sigma/\\partial u_j$, $G_0 = \\sigma$ on the interpolated nominal;
    $Q, S, R, q, r, \\rho = \\tfrac12 \\ell_{xx} + \\mu I, \\tfrac12 \\ell_{xu},
    \\tfrac12 \\ell_{uu} + \\mu I, \\tfrac12 \\ell_x, \\tfrac12 \\ell_u, \\ell$ (each a
    [`Linearised`][] coefficient). The constraints become
    $E\\{C \\xi(t_k)\\} = \\alpha - C \\bar x(t_k)$ and the penalties
    $w |C \\xi - (\\beta - C \\bar x)|^2$. A noise term that is zero at every knot (an
    additive, a state- or a control-independent diffusion) is left out, so that the
    sweep carries no term it does not need.

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `nominal`: the [`stochplan_jax.Nominal`][] (it starts at $x_0$).
    - `damping`: $\\mu \\ge 0$.

    **Returns:**

    The deviation [`stochplan_jax.Problem`][], from $\\xi(t_0) = 0$.
    """
    stages = []
    mu = jnp.asarray(damping, problem.x0.dtype)
    for k, stage in enumerate(problem.stages):
        ts = nominal.times(problem, k)
        xbar, ubar = nominal.state(problem, k), nominal.control(problem, k)

        def coefficient(name, ts=ts, xbar=xbar, ubar=ubar, stage=stage):
            return Linearised(ts, xbar, ubar, stage, problem.args, mu, name)

        fields = {name: coefficient(name) for name in _DYNAMICS + _COSTS}
        fields |= {name: coefficient(name) for name in noise_terms(problem, nominal, k)}
        end = nominal.xs[k, -1]
        constraint = None
        if stage.constraint is not None:
            C = stage.constraint.C
            constraint = Constraint(C, stage.constraint.alpha - C @ end)
        penalty = stage.penalty
        if penalty is not None and penalty.C is not None:
            penalty = Penalty(penalty.weight, penalty.C, penalty.beta - penalty.C @ end)
        try:
            stages.append(Stage(stage.t1, constraint=constraint, penalty=penalty, **fields))
        except ValueError as error:
            raise ValueError(
                f"The deviation problem of `stages[{k}]` around the nominal is not one the "
                f"linear library solves: {error} Its coefficients are the model's "
                "derivatives on the nominal (Q, S, R = l_xx/2, l_xu/2, l_uu/2 of the "
                "stage's `cost`, plus the damping on Q and R): a cost that is not strictly "
                "convex in u along the nominal needs `damping` > 0, or a cost that is."
            ) from None
    return Problem(jnp.zeros_like(problem.x0), problem.t0, tuple(stages))


def noise_terms(problem: NonlinearProblem, nominal: Nominal, k: int) -> tuple:
    """The noise terms of stage `k`'s deviation problem around `nominal` that are not
    zero at every knot (those [`deviation_problem`][] keeps).

    **Arguments:**

    - `problem`, `nominal`: as for [`deviation_problem`][].
    - `k`: the stage.

    **Returns:**

    A tuple of names, of `"G"`, `"H"`, `"G0"`.
    """
    stage = problem.stages[k]
    if stage.diffusion is None:
        return ()
    ts = nominal.times(problem, k)
    noise = _noise_at_knots(stage, ts, nominal.xs[k], nominal.us[k], problem.args)
    return tuple(name for name in NOISE if not _zero(noise[name]))


def refreshed(deviation: Problem, problem: NonlinearProblem, nominal: Nominal, damping) -> Problem:
    """The deviation problem around `nominal`, made from `deviation`, one around an
    earlier nominal of the same knots: its [`Linearised`][] coefficients, constraint
    targets and penalty centres replaced, nothing else rebuilt.

    What [`deviation_problem`][] gives, with the noise terms of `deviation` (a term it
    left out is left out here too: [`noise_terms`][] says whether the new nominal needs
    it) and without the checks of its construction, which `deviation` passed: the
    shapes are those of the same functions, and the convexity of $Q, S, R$ along the
    new nominal is checked by the sweep (a `RESULTS` code). It runs under `jit`, as
    one step of the iteration's program.

    **Arguments:**

    - `deviation`: the deviation problem around an earlier nominal.
    - `problem`, `nominal`, `damping`: as for [`deviation_problem`][].

    **Returns:**

    The deviation [`stochplan_jax.Problem`][] around `nominal`.
    """
    mu = jnp.asarray(damping, problem.x0.dtype)
    stages = []
    for k, (stage, old) in enumerate(zip(problem.stages, deviation.stages, strict=True)):
        ts = nominal.times(problem, k)
        xbar, ubar = nominal.state(problem, k), nominal.control(problem, k)
        names = [
            name
            for name in _DYNAMICS + NOISE + _COSTS
            if isinstance(getattr(old, name), Linearised)
        ]
        new = [Linearised(ts, xbar, ubar, stage, problem.args, mu, name) for name in names]
        old = eqx.tree_at(lambda s, names=names: [getattr(s, n) for n in names], old, new)
        end = nominal.xs[k, -1]
        if stage.constraint is not None:
            c = stage.constraint
            old = eqx.tree_at(lambda s: s.constraint.alpha, old, c.alpha - c.C @ end)
        penalty = stage.penalty
        if penalty is not None and penalty.C is not None:
            old = eqx.tree_at(lambda s: s.penalty.beta, old, penalty.beta - penalty.C @ end)
        stages.append(old)
    return eqx.tree_at(lambda p: p.stages, deviation, tuple(stages))


def _zero(values) -> bool:
    """Whether values are known to be zero everywhere (concrete and all zero)."""
    return is_concrete(values) and not np.any(np.asarray(values))
