"""The nonlinear model: [`stochplan_jax.NonlinearStage`][] and
[`stochplan_jax.NonlinearProblem`][]."""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float

from .._checks import (
    check_finite,
    check_shape,
    check_type,
    checked_count,
    checked_entries,
    increasing_times,
)
from .._custom_types import ArrayLike, Scalar, as_float_array, is_concrete
from .._problem import Constraint, Penalty


class NonlinearStage(eqx.Module):
    """One stage $[t_k, t_{k+1}]$ of a nonlinear stochastic problem

    $$dX = f(t, X, u, \\text{args})\\,dt + \\sigma(t, X, u, \\text{args})\\,dZ$$

    (Itô, $\\sigma$ of shape `(n, d)`), with the running cost
    $\\ell(t, x, u, \\text{args})$ and, at its end, the constraint
    $E\\{C X(t_{k+1})\\} = \\alpha$ and the penalty $w |C X(t_{k+1}) - \\beta|^2$ of the
    linear library. Each function takes `(t, x, u, args)` like a diffrax vector field and
    is written in `jax.numpy`: the deviation problem's coefficients are its derivatives
    (`jax.jacfwd`, `jax.hessian`) on the nominal trajectory (notes §10).

    **Arguments:**

    - `t1`: the stage's end time $t_{k+1}$.
    - `drift`: $f$, returning shape `(n,)`.
    - `diffusion`: $\\sigma$, returning shape `(n, d)`, or None (a deterministic stage).
    - `cost`: $\\ell$, returning a scalar, or None (no running cost; the control then
      costs nothing and the deviation problem has no regular solution: give a cost
      with $\\ell_{uu} \\succ 0$).
    - `constraint`: a [`stochplan_jax.Constraint`][] at $t_{k+1}$, or None.
    - `penalty`: a [`stochplan_jax.Penalty`][] at $t_{k+1}$, or None.
    """

    t1: Scalar = eqx.field(converter=lambda t: _time(t, "t1"))
    drift: Callable = eqx.field(static=True)
    diffusion: Callable | None = eqx.field(static=True, default=None)
    cost: Callable | None = eqx.field(static=True, default=None)
    constraint: Constraint | None = eqx.field(default=None, kw_only=True)
    penalty: Penalty | None = eqx.field(default=None, kw_only=True)

    def __check_init__(self):
        for name, optional in (("drift", False), ("diffusion", True), ("cost", True)):
            fn = getattr(self, name)
            if (fn is None and not optional) or (fn is not None and not callable(fn)):
                raise ValueError(
                    f"`{name}` must be a function `(t, x, u, args) -> ...`"
                    + (" or None" if optional else "")
                    + f"; got {type(fn).__name__}."
                )
        for name, kind in (("constraint", Constraint), ("penalty", Penalty)):
            check_type(
                getattr(self, name),
                (kind, type(None)),
                name,
                f"a stochplan_jax.{kind.__name__} or None",
            )
        if self.penalty is not None and self.penalty.C is None and self.constraint is None:
            raise ValueError(
                "`penalty` follows the stage's constraint (it has no `C` of its own), but "
                "the stage has no `constraint`: give `Penalty(weight, C, beta)`."
            )


def _time(t: ArrayLike, name: str) -> Scalar:
    """`t` as a finite scalar time, or an error naming it."""
    t = as_float_array(t, name)
    check_shape(t.shape, (), name, "(a scalar time)")
    check_finite(t, name)
    return t


class NonlinearProblem(eqx.Module):
    """A nonlinear stochastic planning problem: the initial state, the stages and their
    functions' shared `args`.

    The shapes of what each stage's functions return are checked here, by
    `jax.eval_shape` at $(t_0, x_0, 0, \\text{args})$, with messages that name the
    function and the stage; so are the stage times and the constraints' and penalties'
    widths.

    **Arguments:**

    - `x0`: the initial state, shape `(n,)`.
    - `stages`: a sequence of [`stochplan_jax.NonlinearStage`][].
    - `m`: the number of controls.
    - `t0`: the initial time.
    - `args`: a pytree passed to every function as its last argument (differentiable:
      `jax.grad` of a converged value reaches it).
    """

    x0: Float[Array, " n"]
    t0: Scalar
    stages: tuple[NonlinearStage, ...]
    args: Any
    m: int = eqx.field(static=True)
    d: int = eqx.field(static=True)

    def __init__(
        self,
        x0: ArrayLike,
        stages,
        *,
        m: int,
        t0: ArrayLike = 0.0,
        args: Any = None,
    ):
        self.x0 = as_float_array(x0, "x0")
        if self.x0.ndim != 1:
            raise ValueError(f"`x0` must be a state vector, shape (n,); got {self.x0.shape}.")
        check_finite(self.x0, "x0")
        self.t0 = _time(t0, "t0")
        self.m = checked_count(m, "m")
        stages = checked_entries(
            stages,
            NonlinearStage,
            "stages",
            "a non-empty list of NonlinearStage",
            "a stochplan_jax.NonlinearStage",
        )
        self.stages = stages
        self.args = args
        times = [self.t0, *(s.t1 for s in stages)]
        if all(is_concrete(t) for t in times):
            for k, ok in enumerate(increasing_times([np.asarray(t) for t in times])):
                if not ok:
                    raise ValueError(
                        f"`stages[{k}].t1` must be after the stage's start "
                        f"{float(times[k])}; got {float(times[k + 1])}."
                    )
        self.d = _check_functions(self)


def _check_functions(problem: NonlinearProblem) -> int:
    """Check each stage's functions' output shapes at $(t_0, x_0, 0)$; the noise
    dimension $d$ (0 without noise)."""
    n, m = problem.x0.shape[0], problem.m
    x = jax.ShapeDtypeStruct((n,), problem.x0.dtype)
    u = jax.ShapeDtypeStruct((m,), problem.x0.dtype)
    t = jax.ShapeDtypeStruct((), problem.x0.dtype)
    d = None
    for k, stage in enumerate(problem.stages):
        where = f"stages[{k}]"
        out = _shape_of(stage.drift, t, x, u, problem.args, f"{where}.drift")
        if out.shape != (n,):
            raise ValueError(
                f"`{where}.drift` must return the state's rate, shape ({n},) for x0 of "
                f"shape ({n},); got shape {out.shape}."
            )
        if stage.diffusion is not None:
            out = _shape_of(stage.diffusion, t, x, u, problem.args, f"{where}.diffusion")
            if len(out.shape) != 2 or out.shape[0] != n:
                raise ValueError(
                    f"`{where}.diffusion` must return an (n, d) matrix, shape ({n}, d) with "
                    f"d the noise dimension; got shape {out.shape}"
                    + (
                        " (a vector: write it as a column, `sigma[:, None]`)."
                        if len(out.shape) == 1
                        else "."
                    )
                )
            if d is not None and out.shape[1] != d:
                raise ValueError(
                    f"`{where}.diffusion` must have the noise dimension d = {d} of the stages "
                    f"before it; got shape {out.shape}."
                )
            d = out.shape[1]
        if stage.cost is not None:
            out = _shape_of(stage.cost, t, x, u, problem.args, f"{where}.cost")
            if out.shape != ():
                raise ValueError(f"`{where}.cost` must return a scalar; got shape {out.shape}.")
        for name in ("constraint", "penalty"):
            part = getattr(stage, name)
            C = None if part is None else part.C
            if C is not None and C.shape[1] != n:
                raise ValueError(
                    f"`{where}.{name}.C` must have n = {n} columns (the state's size); got "
                    f"shape {C.shape}."
                )
    return 0 if d is None else d


def _shape_of(fn, t, x, u, args, name: str):
    """`jax.eval_shape` of `fn(t, x, u, args)`, its failure named."""
    try:
        out = jax.eval_shape(fn, t, x, u, args)
    except Exception as error:  # the user's function: any exception, named
        raise ValueError(
            f"`{name}` failed when called as `{name.split('.')[-1]}(t, x, u, args)` with a "
            f"scalar t, x of shape {x.shape} and u of shape {u.shape}: "
            f"{type(error).__name__}: {error}"
        ) from None
    if not isinstance(out, jax.ShapeDtypeStruct):
        raise ValueError(f"`{name}` must return one array; got {type(out).__name__}.")
    return out
