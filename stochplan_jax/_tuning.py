"""Gradient-based tuning of a problem's leaves (weights, waypoints, times, costs) by optax."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PyTree

from ._checks import checked_count, is_nonnegative_real
from ._custom_types import Scalar
from ._errors import SolveError, raises_solve_error
from ._jit import filter_jit
from ._nonlinear._iteration import solve_nonlinear
from ._nonlinear._model import NonlinearProblem
from ._parametrisations import (
    AbstractParametrisation,
    Unconstrained,
    broadcast_parametrisations,
)
from ._problem import Problem

STATUSES = ("max_steps", "converged", "non_finite", "failed", "interrupted")


class Tuned(eqx.Module):
    """The result of [`stochplan_jax.tune`][].

    **Fields:**

    - `problem`: the problem with the tuned leaves (the last iterate with a finite
      objective and gradient).
    - `params`: the tuned leaves' values (not a selector), in the structure that
      `where(problem)` returns.
    - `value`: the objective at `problem`.
    - `objective`, `grad_norm`: per iterate $0, 1, \\ldots$, the objective and the norm
      of its gradient with respect to the unconstrained parameters.
    - `trajectory`: the tuned leaves per iterate (each leaf with a leading iterate axis).
    - `steps`: the number of optimiser updates made.
    - `status`: why it stopped: `"max_steps"`, `"converged"` (gradient norm below
      `gtol`), `"non_finite"` (a step led to a non-finite objective or gradient; the
      last finite iterate is returned), `"failed"` (the objective raised, e.g. a singular
      Gramian; see `message`), or `"interrupted"` (KeyboardInterrupt: the work so far is
      returned).
    - `message`: the error text for `"failed"`, else empty.
    """

    problem: Problem | NonlinearProblem
    params: PyTree
    value: Scalar
    objective: Float[Array, " iterates"]
    grad_norm: Float[Array, " iterates"]
    trajectory: PyTree
    steps: int = eqx.field(static=True)
    status: str = eqx.field(static=True)
    message: str = eqx.field(static=True, default="")


@raises_solve_error
def tune(
    problem: Problem | NonlinearProblem,
    objective: Callable[[Problem], Scalar],
    *,
    where: Callable[[Problem], PyTree],
    parametrisation: AbstractParametrisation | PyTree = Unconstrained(),
    optimizer: optax.GradientTransformation = optax.adam(1e-2),
    steps: int = 100,
    gtol: float | None = None,
    progress: bool = False,
    solve_options: dict | None = None,
) -> Tuned:
    """Minimise `objective(problem)` over some of the problem's leaves with optax.

    The tuned leaves are `forward(u)` of unconstrained parameters $u$ (one
    parametrisation per leaf); each step evaluates the objective and its gradient with
    respect to $u$ by reverse-mode autodiff through the solves, and applies one optax
    update. The step is compiled on the first step of each call and reused for every
    later step (a new `objective` or `optimizer` object is a new compilation). Optimisers
    that need the objective itself in their update (`optax.lbfgs`'s line search) are not
    supported.

    **Arguments:**

    - `problem`: the starting [`stochplan_jax.Problem`][].
    - `objective`: `problem -> scalar`, differentiable: for instance
      `lambda p: sp.solve(p, dense=False).value`, or an expression in
      `sp.moments(sp.solve(p))`. `tune` integrates nothing itself, so it takes no ODE
      options: they go to the calls inside `objective`, by the keywords that
      [`stochplan_jax.solve`][] and [`stochplan_jax.moments`][] share (`solver`,
      `stepsize_controller`, `adjoint`, `dt0`, `max_steps`, `throw`).
    - `where`: `problem -> leaf or pytree of leaves` naming what to tune, as for
      `eqx.tree_at` (and [`stochplan_jax.study`][]):
      `lambda p: [s.penalty.weight for s in p.stages]`.
    - `parametrisation`: one [`stochplan_jax.AbstractParametrisation`][] for all tuned
      leaves, or a pytree of them matching `where(problem)`: `Positive()` for weights,
      `PositiveDefinite()` for `R`, `Interval(a, b)` for a time, `Map(f, f_inv)` for a
      waypoint on a constraint set. Default: unconstrained.
    - `optimizer`: an optax `GradientTransformation`.
    - `steps`: the most optimiser updates.
    - `gtol`: stop when the gradient norm falls below this (None: run all steps).
    - `progress`: show a progress bar (tqdm) with the objective.
    - `solve_options`: for a [`stochplan_jax.NonlinearProblem`][] only, the keywords
      of its [`stochplan_jax.solve_nonlinear`][] (its `nominal` aside).

    A [`stochplan_jax.NonlinearProblem`][] is tuned too. Its converged value is not a
    traceable function of the problem (the iteration is a loop on the host), so each
    step solves the current problem eagerly, warm-started from the previous step's
    nominal, and `objective` takes that plan as well: `objective(problem, plan)`, e.g.
    `lambda p, plan: sp.converged_value(p, plan)`, whose gradient is the implicit
    derivative of the fixed point ([`stochplan_jax.converged_value`][]). The steps are
    then not compiled as one program.

    **Returns:**

    A [`stochplan_jax.Tuned`][] with the tuned problem and the history.
    """
    if not callable(where) or not callable(objective):
        raise ValueError(
            "`where` must be a function `problem -> leaves` and `objective` a function "
            f"`problem -> scalar`; got where={where!r}, objective={objective!r}."
        )
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(
            "`optimizer` must be an optax GradientTransformation (e.g. `optax.adam(1e-2)`); "
            f"got {type(optimizer).__name__}."
        )
    steps = checked_count(steps, "steps", minimum=0)
    if gtol is not None and not is_nonnegative_real(gtol):
        raise ValueError(f"`gtol` must be None or a finite number >= 0; got {gtol!r}.")
    start = where(problem)
    maps = broadcast_parametrisations(parametrisation, start, "parametrisation")
    spec = _Spec(where, jax.tree_util.tree_structure(start), tuple(maps))
    u = spec.inverse(start)
    state = optimizer.init(u)
    if isinstance(problem, NonlinearProblem):
        step = _nonlinear_step({} if solve_options is None else dict(solve_options))
    elif solve_options is not None:
        raise ValueError(
            "`solve_options` go with a NonlinearProblem (the keywords of its "
            "`solve_nonlinear`); a linear problem's objective takes its own options."
        )
    else:
        step = _step
    return _iterate(problem, objective, spec, optimizer, u, state, steps, gtol, progress, step)


class _Spec(eqx.Module):
    """Which leaves are tuned and how: `where`, their structure and parametrisations."""

    where: Callable = eqx.field(static=True)
    treedef: jax.tree_util.PyTreeDef = eqx.field(static=True)
    maps: tuple[AbstractParametrisation, ...]

    def inverse(self, values: PyTree) -> list[Array]:
        leaves = jax.tree_util.tree_leaves(values)
        u = [jnp.asarray(m.inverse(v)) for m, v in zip(self.maps, leaves, strict=True)]
        # strongly typed from the start: an update would otherwise turn a weakly typed
        # parameter strong and force a second trace of the step
        return [
            x + jnp.zeros(x.shape, jnp.result_type(x, jnp.asarray(v).dtype))
            for x, v in zip(u, leaves, strict=True)
        ]

    def values(self, u: list[Array]) -> PyTree:
        leaves = [m.forward(x) for m, x in zip(self.maps, u, strict=True)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def substitute(self, problem: Problem, u: list[Array]) -> Problem:
        return eqx.tree_at(self.where, problem, self.values(u))


@filter_jit
def _step(problem, objective, spec, optimizer, u, state):
    """Objective and gradient at `u`, and the optimiser's next `u` (compiled once)."""
    value, grad = jax.value_and_grad(lambda v: objective(spec.substitute(problem, v)))(u)
    norm = optax.tree.norm(grad)
    updates, new_state = optimizer.update(grad, state, u)
    return value, norm, optax.apply_updates(u, updates), new_state


def _nonlinear_step(options: dict) -> Callable:
    """The step of a nonlinear problem: solve it eagerly (warm-started from the last
    step's nominal), then the objective of `(problem, plan)` and its gradient."""
    if "nominal" in options:
        raise ValueError(
            "`solve_options` must not set `nominal`: each step starts from the previous "
            "step's nominal."
        )
    last = {}

    def step(problem, objective, spec, optimizer, u, state):
        plan = solve_nonlinear(spec.substitute(problem, u), nominal=last.get("nominal"), **options)
        last["nominal"] = plan.nominal

        def value(v):
            return objective(spec.substitute(problem, v), plan)

        value, grad = jax.value_and_grad(value)(u)
        norm = optax.tree.norm(grad)
        updates, new_state = optimizer.update(grad, state, u)
        return value, norm, optax.apply_updates(u, updates), new_state

    return step


def _iterate(
    problem, objective, spec, optimizer, u, state, steps, gtol, progress, step=_step
) -> Tuned:
    """The optimisation loop: host-side history, stopping rules and interruption."""
    values, norms, iterates = [], [], []
    status, message = "max_steps", ""
    bar = _progress_bar(steps, progress)
    try:
        for k in range(steps + 1):  # the last pass only evaluates the final iterate
            value, norm, u_next, state_next = step(problem, objective, spec, optimizer, u, state)
            value, norm = float(value), float(norm)
            if not (np.isfinite(value) and np.isfinite(norm)):
                if k == 0:
                    raise ValueError(
                        f"`objective` or its gradient is not finite at the starting point "
                        f"(objective = {value}, gradient norm = {norm}): check the problem "
                        "and the objective before tuning."
                    )
                status = "non_finite"
                break
            values.append(value)
            norms.append(norm)
            iterates.append(u)
            if bar is not None:
                bar.set_postfix(objective=f"{value:.6g}", grad=f"{norm:.2e}")
            if gtol is not None and norm < gtol:
                status = "converged"
                break
            if k == steps:
                break
            u, state = u_next, state_next
            if bar is not None:
                bar.update(1)
    except KeyboardInterrupt:
        status = "interrupted"
    except (eqx.EquinoxRuntimeError, SolveError) as e:
        if not values:
            raise
        status, message = "failed", str(e)
    finally:
        if bar is not None:
            bar.close()
    return _result(problem, spec, values, norms, iterates, status, message)


def _result(problem, spec, values, norms, iterates, status, message) -> Tuned:
    if not values:  # interrupted before the first evaluation: nothing was tuned
        raise KeyboardInterrupt
    u = iterates[-1]
    stacked = [jnp.stack([spec.maps[i].forward(it[i]) for it in iterates]) for i in range(len(u))]
    return Tuned(
        problem=spec.substitute(problem, u),
        params=spec.values(u),
        value=jnp.asarray(values[-1]),
        objective=jnp.asarray(values),
        grad_norm=jnp.asarray(norms),
        trajectory=jax.tree_util.tree_unflatten(spec.treedef, stacked),
        steps=len(values) - 1,
        status=status,
        message=message,
    )


def _progress_bar(steps: int, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=steps, desc="tune", unit="step")
