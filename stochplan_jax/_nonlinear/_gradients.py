"""The converged value as a differentiable function of the problem: implicit
differentiation of the iteration's fixed point (notes §10).

The iteration's fixed point is a nominal $z = (\\bar x, \\bar u, d\\bar x/dt)$ at the
knots with $T(z, \\theta) = z$, $T$ one full step (the deviation problem around $z$
solved, then the forward pass with its whole feed-forward), and the value is
$V(z, \\theta)$, the deviation plan's value around $z$. With noise the fixed point is
not a stationary point of $V$ (it is stationary only up to $O(\\sigma^2)$), so the
envelope shortcut $dV/d\\theta = \\partial V/\\partial\\theta$ is not exact; the
implicit function theorem is:

$$\\frac{dV}{d\\theta} = V_\\theta + w^T T_\\theta, \\qquad (I - T_z)^T w = V_z^T,$$

solved by GMRES on vector-Jacobian products of $T$ (lineax), as optimistix's
`ImplicitAdjoint` differentiates a root.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx

from .._jit import filter_jit
from .._solution import RESULTS
from .._sweep import solve
from ._iteration import NonlinearPlan, aimed
from ._linearise import deviation_problem
from ._model import NonlinearProblem
from ._nominal import Nominal, forward

# GMRES on (I - T_z)^T: T is a contraction at the fixed point (its rate is the
# iteration's linear rate), so the system is well conditioned
_RTOL = 1e-11
_MAX_STEPS = 400


def converged_value(problem: NonlinearProblem, plan: NonlinearPlan) -> jax.Array:
    """The converged value of `problem`, differentiable in the problem's arrays (the
    initial state, the stage times, the targets, the penalties' weights and centres,
    the array leaves of `args`) by implicit differentiation of the plan's fixed point.

    Its value is `plan.value`; `jax.grad` of it is the derivative of the converged
    value, with the fixed point moving with the problem (checked against finite
    differences of re-solved values, `tests/test_nonlinear_gradients.py`). Give the
    problem the plan solved (`plan.problem`, or the same problem with traced leaves of
    the same values): the fixed point is the plan's, and at another problem it would
    not be one. The targets' `shift` is the plan's (held fixed).

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][] the plan solved.
    - `plan`: its converged [`stochplan_jax.NonlinearPlan`][].

    **Returns:**

    The value, a scalar.
    """
    if not isinstance(plan, NonlinearPlan):
        raise ValueError(
            "`plan` must be a stochplan_jax.NonlinearPlan from `solve_nonlinear`; got "
            f"{type(plan).__name__}."
        )
    if plan.result != RESULTS.successful or plan.iterations == 0:
        raise ValueError(
            "`plan` must be a converged plan (its nominal the iteration's fixed point); "
            f"got one with result {RESULTS[plan.result]!r} after {plan.iterations} "
            "iterations."
        )
    dynamic, static = eqx.partition(problem, eqx.is_inexact_array)
    z = (plan.nominal.xs, plan.nominal.us, plan.nominal.rates)
    fixed = _Fixed(plan.nominal.s, plan.shift, plan.formulation, plan.options)
    return _value(dynamic, static, z, fixed)


class _Fixed(eqx.Module):
    """What the fixed point holds fixed: the knots, the targets' shift, the formulation
    and the ODE options."""

    s: jax.Array
    shift: tuple
    formulation: str = eqx.field(static=True)
    options: object = eqx.field(static=True)


def _problem(dynamic, static, fixed: _Fixed) -> NonlinearProblem:
    return aimed(eqx.combine(dynamic, static), fixed.shift)


def _sweep(fixed: _Fixed, deviation):
    options = fixed.options
    return solve(
        deviation,
        formulation=fixed.formulation,
        solver=options.solver,
        stepsize_controller=options.stepsize_controller,
        dt0=options.dt0,
        max_steps=options.max_steps,
        throw=False,
    )


def _V(dynamic, static, z, fixed: _Fixed):
    """The deviation plan's value around the nominal `z`."""
    problem = _problem(dynamic, static, fixed)
    return _sweep(fixed, deviation_problem(problem, Nominal(fixed.s, *z))).value


def _T(dynamic, static, z, fixed: _Fixed):
    """One full step of the iteration from the nominal `z`: the new nominal's arrays."""
    problem = _problem(dynamic, static, fixed)
    nominal = Nominal(fixed.s, *z)
    deviation = deviation_problem(problem, nominal)
    plan = _sweep(fixed, deviation)
    one = jnp.ones((), problem.x0.dtype)
    new, _ = forward(problem, nominal, deviation, plan, one, fixed.options)
    return new.xs, new.us, new.rates


@eqx.filter_custom_vjp
def _value(dynamic, static, z, fixed):
    return _V(dynamic, static, z, fixed)


@_value.def_fwd
def _value_fwd(perturbed, dynamic, static, z, fixed):
    del perturbed
    return _V(dynamic, static, z, fixed), None


@_value.def_bwd
def _value_bwd(residuals, g, perturbed, dynamic, static, z, fixed):
    del residuals, perturbed
    return _implicit_vjp(dynamic, static, z, fixed, g)


@filter_jit
def _implicit_vjp(dynamic, static, z, fixed, g):
    """$g (V_\\theta + w^T T_\\theta)$ with $(I - T_z)^T w = g V_z^T$."""
    _, vjp_V = jax.vjp(lambda d, z: _V(d, static, z, fixed), dynamic, z)
    d_theta, d_z = vjp_V(g)
    _, vjp_T = jax.vjp(lambda d, z: _T(d, static, z, fixed), dynamic, z)

    def operator(w):
        return jax.tree.map(jnp.subtract, w, vjp_T(w)[1])

    structure = jax.eval_shape(lambda: d_z)
    solution = lx.linear_solve(
        lx.FunctionLinearOperator(operator, structure),
        d_z,
        solver=lx.GMRES(rtol=_RTOL, atol=_RTOL, max_steps=_MAX_STEPS),
        throw=False,
    )
    return jax.tree.map(jnp.add, d_theta, vjp_T(solution.value)[0])
