"""The construction-time value checks of a problem, as one check that also runs traced.

`Stage` and `Problem` check their values when they are built, but only values that can be
read then: under `jax.jit`, `jax.grad` or `jax.vmap` the leaves are tracers, and a
problem changed with `eqx.tree_at` is never rebuilt. [`violations`][] computes the same
conditions with `jax.numpy`, so that [`stochplan_jax.solve`][] can raise them eagerly
(concrete leaves) or thread them into the compiled program (traced leaves) with
`eqx.branched_error_if`, and report them with `throw=False` as
`RESULTS.invalid_problem`. [`concrete_violations`][] is the eager form, remembered for
a problem whose leaves are all (immutable) JAX arrays, so that solving one problem
again and again checks it once.
"""

import collections
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool

from ._bounds import bound_conditions
from ._checks import CONTROL_SCALING, convexity_failures, increasing_times
from ._custom_types import COEFFICIENTS, is_function
from ._problem import Problem, weight_failure


def violations(
    problem: Problem, xp=jnp
) -> tuple[Bool[Array, " V"] | Bool[np.ndarray, " V"], tuple[str, ...]]:
    """Every value condition a problem must meet, and a message for each.

    The same conditions as the constructors: finite leaves, strictly increasing times,
    penalty weights $\\ge 0$ (matrix weights symmetric positive semidefinite), the bounds'
    values (a bound $> 0$, a probability in $(0, 1)$, a radius $> 0$, a Cantelli bound's
    mean fixed by the stage's constraint), and for a stage without control-dependent noise `R`
    positive definite and $[[Q, S], [S^T, R]] \\succeq 0$ (condition (2.3)), both of
    their symmetric parts. Symmetry itself is checked at construction only: a finite
    difference in one entry of `Q` or `R` is not a user's error. Coefficients that are
    functions of time are checked for finiteness by the sweep itself (a non-finite
    value fails the ODE solve).

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `xp`: `jax.numpy` (traced leaves), or `numpy` for concrete ones (no dispatch
      cost on every eager `solve`).

    **Returns:**

    `(failed, messages)`: a boolean per condition (true where it fails) and its message,
    which names the field and the stage.
    """
    failed, messages = [], []
    if xp is jnp:  # a yes/no test: keep eigvalsh's derivative out of grad
        problem = jax.tree_util.tree_map(
            lambda x: jax.lax.stop_gradient(x) if isinstance(x, jax.Array) else x, problem
        )

    def add(bad, message):
        failed.append(xp.asarray(bad))
        messages.append(message)

    def _finite(x):
        return xp.all(xp.isfinite(xp.asarray(x)))

    add(~_finite(problem.x0), "`x0` must be finite.")
    add(~_finite(problem.t0), "`t0` must be finite.")
    increasing = increasing_times([problem.t0, *(s.t1 for s in problem.stages)], xp)
    for k, stage in enumerate(problem.stages):
        where = f"stages[{k}]"
        add(~_finite(stage.t1), f"`{where}.t1` must be finite.")
        before = "t0" if k == 0 else f"stages[{k - 1}].t1"
        add(
            ~increasing[k],
            f"Stage times must be strictly increasing: `{where}.t1` must be > `{before}`.",
        )
        for name in COEFFICIENTS:
            value = getattr(stage, name)
            if value is not None and not is_function(value):
                add(~_finite(value), f"`{where}.{name}` must be finite.")
        for part in ("constraint", "penalty"):
            obj = getattr(stage, part)
            if obj is None:
                continue
            for leaf in jax.tree_util.tree_leaves(obj):
                add(~_finite(leaf), f"`{where}.{part}` must be finite.")
        if stage.penalty is not None:
            matrix = xp.asarray(stage.penalty.weight).ndim == 2
            add(
                weight_failure(stage.penalty.weight, xp),
                f"`{where}.penalty.weight` must be "
                + ("a symmetric positive semidefinite matrix." if matrix else ">= 0."),
            )
        for j, bound in enumerate(stage.bounds):
            name = f"{where}.bounds[{j}]"
            for bad, message in bound_conditions(bound, stage.constraint, name, xp):
                add(bad, message)
        if any(is_function(getattr(stage, k)) for k in ("Q", "S", "R")):
            continue
        Q, S, R = (xp.asarray(x) for x in (stage.Q, stage.S, stage.R))
        if xp is np and not all(np.all(np.isfinite(x)) for x in (Q, S, R)):
            continue  # flagged above; numpy's eigvalsh refuses non-finite input
        if stage.H is not None:
            continue  # with H, M(P) = R + Lambda(P) > 0 is checked by the sweep
        # first: an R of a scale beyond the dtype also looks singular to eigvalsh
        info, scale = xp.finfo(R.dtype), xp.max(xp.abs(R))
        add(
            ((scale > 0) & (scale < info.tiny)) | (scale > info.max / 16),
            f"`{where}.R` has a scale (its largest entry) that {info.dtype.name} cannot "
            "carry (beyond its normal numbers; the sweep forms the inverse of `R`): "
            f"rescale the control, {CONTROL_SCALING}, so that `R` comes near 1.",
        )
        r_fails, cost_fails = convexity_failures(Q, S, R, xp)
        add(r_fails, f"`{where}.R` must be positive definite (every control must cost).")
        add(
            cost_fails,
            f"`{where}`: `[[Q, S], [S^T, R]]` must be positive semidefinite (condition (2.3)).",
        )
    return xp.stack(failed), tuple(messages)


# the most problems whose concrete checks are remembered
_MAX_REMEMBERED = 64
_remembered: collections.OrderedDict = collections.OrderedDict()


def concrete_violations(problem: Problem) -> tuple[np.ndarray, tuple[str, ...]]:
    """[`violations`][] of a problem with concrete leaves, in numpy, remembered.

    The checks of an eager `solve` cost about a millisecond (one host read per leaf,
    two `eigvalsh` per stage), a sixth of a small problem's solve. JAX arrays cannot
    change, so a problem whose every leaf is one gives the same answer each time: the
    answer is kept, keyed by the leaves' identities and held with weak references, so
    that a leaf that is freed (and whose `id` may be reused) ends the entry. A problem
    with any other leaf (a numpy array, which may be changed in place, a Python number,
    a function) is checked every time.

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][], every array leaf concrete.

    **Returns:**

    `(failed, messages)`, as [`violations`][] with `xp=numpy`.
    """
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    if not all(isinstance(x, jax.Array) for x in leaves):
        return violations(problem, np)
    key = (treedef, tuple(id(x) for x in leaves))
    try:
        entry = _remembered.get(key)
    except TypeError:  # a static field that cannot be hashed: nothing is remembered
        return violations(problem, np)
    if entry is not None:
        refs, answer = entry
        if all(r() is x for r, x in zip(refs, leaves, strict=True)):
            _remembered.move_to_end(key)
            return answer
    answer = violations(problem, np)
    _remembered[key] = (tuple(weakref.ref(x) for x in leaves), answer)
    if len(_remembered) > _MAX_REMEMBERED:
        _remembered.popitem(last=False)
    return answer
