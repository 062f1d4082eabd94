"""Second-moment bounds and chance constraints at a stage's end, and their report.

A [`stochplan_jax.SecondMomentBound`][] asks $E|C X(t_{k+1}) - \\beta|^2 \\le b$ (or, with a
matrix $\\Sigma$, $E\\{(C X - \\beta)(C X - \\beta)^T\\} \\preceq \\Sigma$); a
[`stochplan_jax.ChanceConstraint`][] asks for a probability and is turned into such a bound
by Markov's or Cantelli's inequality (a guarantee for any distribution), or by a Gaussian
quantile (an approximation). [`stochplan_jax.solve`][] meets them by finding their
multipliers (`_dual.py`); `plan.bounds`, a [`stochplan_jax.BoundsReport`][], reports them.
"""

import equinox as eqx
import numpy as np
from jax.scipy.special import ndtri
from jaxtyping import Array, Float

from ._checks import check_finite, check_shape, checked_entries, concrete_numpy
from ._custom_types import ArrayLike, Scalar, as_float_array

# a symmetric matrix counts as positive (semi)definite while its smallest eigenvalue is
# above (minus) this fraction of its largest: rounding
_DEFINITE_RTOL = 1e-12

METHODS = ("markov", "cantelli", "gaussian")


def _output(C, beta) -> tuple:
    """`(C, beta)` as float arrays, checked: `C` a (p, n) matrix, `beta` of shape (p,)."""
    C = as_float_array(C, "C")
    if C.ndim != 2 or C.shape[0] == 0 or C.shape[1] == 0:
        raise ValueError(f"`C` must be a (p, n) matrix with p >= 1; got shape {C.shape}.")
    beta = as_float_array(beta, "beta")
    check_shape(beta.shape, (C.shape[0],), "beta", f"to match `C` {C.shape}")
    check_finite(C, "C")
    check_finite(beta, "beta")
    return C, beta


def _scalar(x, name: str) -> Scalar:
    x = as_float_array(x, name)
    check_shape(x.shape, (), name, "(a scalar)")
    return x


def positive_definite_failure(S, xp=np):
    """Whether a symmetric matrix `S` fails $S \\succ 0$ (relative to its size), in numpy
    or `jax.numpy`; also true for a non-symmetric or non-finite `S`.

    **Arguments:**

    - `S`: the matrix, `(p, p)`.
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    A bool.
    """
    finite = xp.all(xp.isfinite(S))
    S = xp.where(finite, S, xp.eye(S.shape[0], dtype=S.dtype))
    scale = xp.max(xp.abs(S))
    asymmetric = xp.max(xp.abs(S - S.T)) > 1e-10 * xp.maximum(scale, 1.0)
    eig = xp.linalg.eigvalsh(0.5 * (S + S.T))
    return ~finite | asymmetric | ~(eig[0] > _DEFINITE_RTOL * xp.abs(eig[-1]))


class SecondMomentBound(eqx.Module):
    """A bound on the second moment of an output about a centre at a stage's end.

    With a scalar `bound` $b$: $E|C X(t_{k+1}) - \\beta|^2 \\le b$. With a `(p, p)` matrix
    `bound` $\\Sigma$: $E\\{(C X(t_{k+1}) - \\beta)(C X(t_{k+1}) - \\beta)^T\\} \\preceq
    \\Sigma$. Where the stage's constraint fixes the mean of $C X(t_{k+1})$ at $\\beta$,
    these bound its variance, $\\mathrm{tr}\\,\\mathrm{Var}$ or $\\mathrm{Var}$ itself.
    [`stochplan_jax.solve`][] meets the bound by a multiplier: a penalty
    $w |C X - \\beta|^2$ (or $(C X - \\beta)^T W (C X - \\beta)$, $W \\succeq 0$) whose
    weight it finds (see the page "Bounds and chance constraints").

    **Arguments:**

    - `C`: the output, `(p, n)`.
    - `beta`: the centre, `(p,)`.
    - `bound`: $b > 0$, a scalar, or $\\Sigma \\succ 0$, a symmetric `(p, p)` matrix. (A
      bound of zero, or a singular $\\Sigma$, pins the output exactly, which no policy
      with finite gains does.)
    """

    C: Float[Array, "p n"]
    beta: Float[Array, " p"]
    bound: Float[Array, ""] | Float[Array, "p p"]

    def __init__(self, C: ArrayLike, beta: ArrayLike, bound: ArrayLike):
        self.C, self.beta = _output(C, beta)
        self.bound = as_float_array(bound, "bound")
        p = self.C.shape[0]
        if self.bound.shape not in ((), (p, p)):
            raise ValueError(
                f"`bound` must be a scalar (E|C X - beta|^2 <= bound) or a (p, p) = "
                f"({p}, {p}) matrix (E(C X - beta)(C X - beta)^T <= bound) to match `C` "
                f"{self.C.shape}; got shape {self.bound.shape}."
            )
        check_finite(self.bound, "bound")
        value = concrete_numpy(self.bound)
        if value is not None and value.ndim == 0 and not value > 0:
            raise ValueError(
                f"`bound` must be > 0 (a second moment; zero would pin the output "
                f"exactly); got {float(value)}."
            )
        if value is not None and value.ndim == 2 and positive_definite_failure(value):
            raise ValueError(
                "`bound` must be a symmetric positive definite matrix (a covariance; a "
                f"singular one pins a direction exactly); got {value.tolist()}."
            )


class ChanceConstraint(eqx.Module):
    """A probability at a stage's end, met through a second-moment bound.

    With $Y = C X(t_{k+1})$, $r$ = `radius` and $p$ = `probability`, by `bound`:

    - `"markov"` (a guarantee, any distribution): $P(|Y - \\beta| < r) \\ge p$, from
      Markov's inequality $P(|Y - \\beta| \\ge r) \\le E|Y - \\beta|^2 / r^2$: the bound
      $E|Y - \\beta|^2 \\le (1 - p)\\,r^2$.
    - `"cantelli"` (a guarantee, any distribution; one output, `C` of one row, whose
      mean the stage's constraint fixes at $\\beta$): $P(Y \\le \\beta - r) \\le 1 - p$,
      from Cantelli's inequality $P(Y - \\mu \\le -r) \\le \\sigma^2 / (\\sigma^2 + r^2)$:
      the bound $\\mathrm{Var}\\,Y \\le (1 - p)\\,r^2 / p$. For the upper tail, negate
      `C` and `beta`.
    - `"gaussian"` (an **approximation, not a guarantee**; one output): $P(|Y - \\beta| <
      r) \\ge p$ *if* $Y$ were Gaussian with mean $\\beta$: the bound $E|Y - \\beta|^2 \\le
      (r / \\Phi^{-1}((1 + p)/2))^2$. With multiplicative noise $Y$ is not Gaussian (the
      portfolio's terminal wealth is skewed), so check the probability by Monte Carlo.

    **Arguments:**

    - `C`: the output, `(p, n)` (one row for `"cantelli"` and `"gaussian"`).
    - `beta`: the centre, `(p,)`.
    - `radius`: $r > 0$.
    - `probability`: $p \\in (0, 1)$, the probability promised for the good event.
    - `bound`: `"markov"` (default), `"cantelli"` or `"gaussian"`.
    """

    C: Float[Array, "p n"]
    beta: Float[Array, " p"]
    radius: Scalar
    probability: Scalar
    bound: str = eqx.field(static=True)

    def __init__(
        self,
        C: ArrayLike,
        beta: ArrayLike,
        radius: ArrayLike,
        probability: ArrayLike,
        bound: str = "markov",
    ):
        if bound not in METHODS:
            raise ValueError(
                f"`bound` must be one of {', '.join(map(repr, METHODS))}; got {bound!r}."
            )
        self.bound = bound
        self.C, self.beta = _output(C, beta)
        if bound != "markov" and self.C.shape[0] != 1:
            raise ValueError(
                f"`bound={bound!r}` bounds one output: `C` must have one row, shape (1, n); "
                f"got {self.C.shape}. Use `bound='markov'` for a ball of several outputs."
            )
        self.radius = _scalar(radius, "radius")
        self.probability = _scalar(probability, "probability")
        for name in ("radius", "probability"):
            check_finite(getattr(self, name), name)
        r, p = concrete_numpy(self.radius), concrete_numpy(self.probability)
        if r is not None and not r > 0:
            raise ValueError(f"`radius` must be > 0; got {float(r)}.")
        if p is not None and not 0 < p < 1:
            raise ValueError(f"`probability` must be in (0, 1); got {float(p)}.")

    def second_moment_bound(self) -> Float[Array, ""]:
        """The bound $b$ on $E|C X - \\beta|^2$ that gives the probability (see above).

        **Returns:**

        The scalar $b$, differentiable in `radius` and `probability`.
        """
        r2, p = self.radius**2, self.probability
        if self.bound == "markov":
            return (1 - p) * r2
        if self.bound == "cantelli":
            return (1 - p) * r2 / p
        return r2 / ndtri(0.5 * (1 + p)) ** 2


AnyBound = SecondMomentBound | ChanceConstraint


def second_moment(bound: AnyBound) -> tuple:
    """`(C, beta, b)`: the output, centre and second-moment bound (a scalar, or a matrix
    for a matrix [`SecondMomentBound`][]) that `bound` stands for."""
    if isinstance(bound, ChanceConstraint):
        return bound.C, bound.beta, bound.second_moment_bound()
    return bound.C, bound.beta, bound.bound


def is_matrix(bound: AnyBound) -> bool:
    """Whether `bound` is a matrix bound (its multiplier is a matrix $W \\succeq 0$)."""
    return isinstance(bound, SecondMomentBound) and bound.bound.ndim == 2


def describe(bound: AnyBound, b) -> str:
    """The bound in words, for messages: what it asks of the output."""
    if isinstance(bound, SecondMomentBound):
        if is_matrix(bound):
            return "E(C X - beta)(C X - beta)^T <= bound (a matrix bound)"
        return f"E|C X - beta|^2 <= {float(b):.6g}"
    what = {
        "markov": "P(|C X - beta| < radius) >= probability (Markov)",
        "cantelli": "P(C X <= beta - radius) <= 1 - probability (Cantelli)",
        "gaussian": "P(|C X - beta| < radius) >= probability (Gaussian approximation)",
    }[bound.bound]
    return f"{what}, i.e. E|C X - beta|^2 <= {float(b):.6g}"


def checked_bounds(bounds, constraint, n: int) -> tuple:
    """A stage's `bounds` argument as a tuple of bound objects, their shapes checked.

    **Arguments:**

    - `bounds`: None, one bound, or a tuple or list of them.
    - `constraint`: the stage's constraint, or None.
    - `n`: the state dimension.

    **Returns:**

    The tuple.
    """
    if bounds is None:
        return ()
    if isinstance(bounds, AnyBound):
        bounds = (bounds,)
    if isinstance(bounds, tuple | list) and not bounds:
        return ()
    bounds = checked_entries(
        bounds,
        AnyBound,
        "bounds",
        "a SecondMomentBound, a ChanceConstraint, or a tuple of them",
        "a SecondMomentBound or a ChanceConstraint",
    )
    for j, bound in enumerate(bounds):
        p, cols = bound.C.shape
        if cols != n:
            raise ValueError(
                f"`bounds[{j}].C` must have shape (p, n) = ({p}, {n}) to match `A`; got "
                f"{(p, cols)}."
            )
        if needs_pinned_mean(bound) and constraint is None:
            raise ValueError(_UNPINNED.format(where=f"bounds[{j}]", extra=" has no constraint"))
    return tuple(bounds)


def needs_pinned_mean(bound: AnyBound) -> bool:
    """Whether `bound` holds only where the stage's constraint fixes the output's mean."""
    return isinstance(bound, ChanceConstraint) and bound.bound == "cantelli"


_UNPINNED = (
    "`{where}` is a ChanceConstraint with bound='cantelli', which bounds a variance: it "
    "needs the mean of C X(t1) fixed at `beta` by the stage's constraint (C a "
    "combination of the constraint's rows, beta the same combination of its `alpha`), "
    "and the stage{extra}. Add the constraint, or use bound='markov' (a second moment "
    "about beta, for a free mean)."
)


def unpinned_message(where: str) -> str:
    """The error for a Cantelli bound whose output's mean the constraint does not fix."""
    return _UNPINNED.format(where=where, extra="'s constraint does not")


def pinned_mean_failure(bound: AnyBound, constraint, xp=np):
    """Whether the stage's constraint fails to fix the mean of `bound`'s output at its
    centre: `C` not in the row space of the constraint's `C`, or `beta` not the same
    combination of its `alpha` (relative to their sizes).

    **Arguments:**

    - `bound`: the bound; `constraint`: the stage's constraint (not None).
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    A bool.
    """
    C, beta = xp.asarray(bound.C), xp.asarray(bound.beta)
    Cc, alpha = xp.asarray(constraint.C), xp.asarray(constraint.alpha)
    T = C @ xp.linalg.pinv(Cc)
    # relative to the sizes, and never below the rounding of the dtype (float32's
    # pinv alone is off by about 1e-7)
    tol = max(1e-8, 100 * float(np.finfo(np.dtype(C.dtype)).eps))
    scale = xp.max(xp.abs(C)) + xp.max(xp.abs(T)) * xp.max(xp.abs(Cc))
    off_rows = xp.max(xp.abs(C - T @ Cc)) > tol * scale
    target = xp.max(xp.abs(beta)) + xp.max(xp.abs(T)) * xp.max(xp.abs(alpha))
    tiny = float(np.finfo(np.dtype(C.dtype)).tiny)
    off_target = xp.max(xp.abs(beta - T @ alpha)) > tol * xp.maximum(target, tiny)
    return off_rows | off_target


def bound_conditions(bound: AnyBound, constraint, where: str, xp=np) -> list:
    """The value conditions of one bound: `(failed, message)` pairs (see
    `_value_checks.violations`), each message naming `where`, e.g. `stages[1].bounds[0]`.

    **Arguments:**

    - `bound`: the bound; `constraint`: its stage's constraint, or None.
    - `where`: its name.
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    A list of pairs.
    """
    out = []
    for name in ("C", "beta", *(("bound",) if isinstance(bound, SecondMomentBound) else ())):
        finite = xp.all(xp.isfinite(xp.asarray(getattr(bound, name))))
        out.append((~finite, f"`{where}.{name}` must be finite."))
    if isinstance(bound, SecondMomentBound):
        b = xp.asarray(bound.bound)
        if b.ndim == 0:
            out.append((~(b > 0), f"`{where}.bound` must be > 0 (a second moment)."))
        else:
            out.append(
                (
                    positive_definite_failure(b, xp),
                    f"`{where}.bound` must be a symmetric positive definite matrix.",
                )
            )
    else:
        r, p = xp.asarray(bound.radius), xp.asarray(bound.probability)
        out.append((~(xp.isfinite(r) & (r > 0)), f"`{where}.radius` must be finite and > 0."))
        out.append((~((p > 0) & (p < 1)), f"`{where}.probability` must be in (0, 1)."))
    if needs_pinned_mean(bound) and constraint is None:  # the constraint removed later
        out.append((xp.asarray(True), _UNPINNED.format(where=where, extra=" has no constraint")))
    elif needs_pinned_mean(bound):
        out.append((pinned_mean_failure(bound, constraint, xp), unpinned_message(where)))
    return out


def bound_values(problem, mean, cov) -> tuple[tuple, tuple]:
    """Each bound's second moment under a policy, and its slack, from the policy's
    moments at the waypoints.

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `mean`, `cov`: $E X(t_k)$ and $\\mathrm{Cov} X(t_k)$, `(N + 1, n)` and
      `(N + 1, n, n)`.

    **Returns:**

    `(second_moments, slacks)`, a tuple each, per bound in the order of the stages and
    of each stage's `bounds`: $E|C X - \\beta|^2$ (or the matrix) and the bound minus it.
    """
    second, slack = [], []
    for k, stage in enumerate(problem.stages):
        for bound in stage.bounds:
            C, beta, b = second_moment(bound)
            r = C @ mean[k + 1] - beta
            S = C @ cov[k + 1] @ C.T + r[:, None] * r[None, :]
            S = S if is_matrix(bound) else S.trace()
            second.append(S)
            slack.append(b - S)
    return tuple(second), tuple(slack)
