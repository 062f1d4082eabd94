"""The chance constraints' events as path functionals: what a Monte Carlo run estimates
beside each [`stochplan_jax.ChanceConstraint`][]'s promised probability."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._bounds import ChanceConstraint
from .._checks import concrete_numpy
from ._functionals import AtTime


class _GoodEvent(eqx.Module):
    """`fn(x)` of a chance constraint's functional: 1 where the promised event holds,
    $|C x - \\beta| < r$ (Markov, Gaussian) or $C x > \\beta - r$ (Cantelli), else 0.

    All fields are static (numbers, not arrays): a functional is part of the compiled
    Monte Carlo program's identity.
    """

    C: tuple = eqx.field(static=True)
    beta: tuple = eqx.field(static=True)
    radius: float = eqx.field(static=True)
    one_sided: bool = eqx.field(static=True)

    def __call__(self, x):
        y = jnp.asarray(self.C, x.dtype) @ x - jnp.asarray(self.beta, x.dtype)
        if self.one_sided:
            return (y[0] > -self.radius).astype(x.dtype)
        return (jnp.sum(y**2) < self.radius**2).astype(x.dtype)


def chance_functionals(problem) -> dict:
    """The path functionals whose Monte Carlo means estimate the probabilities that the
    chance constraints of `problem` promise.

    One [`stochplan_jax.AtTime`][] per [`stochplan_jax.ChanceConstraint`][], keyed by its
    place (`"stages[k].bounds[j]"`), whose value on a path is 1 where the promised event
    holds at the stage's end: $|C X(t_{k+1}) - \\beta| < r$ (`"markov"`, `"gaussian"`)
    or $C X(t_{k+1}) > \\beta - r$ (`"cantelli"`), else 0. Its mean is the probability
    to compare with `probability`. [`stochplan_jax.monte_carlo`][] adds these to its
    `functionals` by itself.

    **Arguments:**

    - `problem`: a [`stochplan_jax.Problem`][] whose bounds and times are concrete
      (not traced: a functional is part of the compiled program's identity).

    **Returns:**

    A dict `{label: functional}`, empty without chance constraints.
    """
    out = {}
    times = np.asarray(concrete_numpy(problem.times)) if problem.stages else None
    for k, stage in enumerate(problem.stages):
        for j, bound in enumerate(stage.bounds):
            if not isinstance(bound, ChanceConstraint):
                continue
            C, beta, r = (concrete_numpy(v) for v in (bound.C, bound.beta, bound.radius))
            if times is None or C is None or beta is None or r is None:
                raise ValueError(
                    f"`stages[{k}].bounds[{j}]` has traced values: its Monte Carlo "
                    "probability needs concrete ones (estimate it outside the transform)."
                )
            event = _GoodEvent(
                tuple(map(tuple, np.asarray(C, float).tolist())),
                tuple(np.asarray(beta, float).tolist()),
                float(r),
                bound.bound == "cantelli",
            )
            out[f"stages[{k}].bounds[{j}]"] = AtTime(event, float(times[k + 1]))
    return out


def with_chance_functionals(functionals: tuple, problem) -> tuple:
    """A run's `(name, functional)` pairs with those of [`chance_functionals`][] after
    them, where the problem's chance constraints and times are concrete (a run under a
    transform of the problem estimates none).

    **Arguments:**

    - `functionals`: the caller's checked pairs.
    - `problem`: the plan's [`stochplan_jax.Problem`][].

    **Returns:**

    The pairs.
    """
    chance = [
        (k, j) for k, s in enumerate(problem.stages) for j, b in enumerate(s.bounds)
        if isinstance(b, ChanceConstraint)
    ]
    if not chance:
        return functionals
    leaves = [problem.times] + [
        v for k, j in chance for v in (
            problem.stages[k].bounds[j].C,
            problem.stages[k].bounds[j].beta,
            problem.stages[k].bounds[j].radius,
        )
    ]
    if any(concrete_numpy(v) is None for v in leaves):
        return functionals
    added = chance_functionals(problem)
    taken = sorted(set(added) & {name for name, _ in functionals})
    if taken:
        raise ValueError(
            f"`functionals` uses the name {taken[0]!r}, which the run gives the Monte Carlo "
            "probability of the chance constraint there: choose another name."
        )
    return tuple(functionals) + tuple(added.items())
