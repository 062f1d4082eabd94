"""The problem class: stages with dynamics, costs, waypoint constraints and penalties.

On stage $k$, $t \\in [t_k, t_{k+1}]$,

$$dX = (A(t) X + B(t) u)\\,dt + \\Big(\\sum_{i=1}^n X_i G_i(t) + \\sum_{j=1}^m u_j H_j(t)
+ G_0(t)\\Big)\\,dZ,$$

with running cost $x^T Q x + 2 x^T S u + u^T R u + 2 q^T x + 2 r^T u + \\rho$, an
optional constraint $E\\{C X(t_{k+1})\\} = \\alpha$ and an optional penalty
$w |C X(t_{k+1}) - \\beta|^2$.
"""

import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._bounds import AnyBound, ChanceConstraint, SecondMomentBound, bound_conditions, checked_bounds
from ._checks import (
    check_convexity,
    check_finite,
    check_full_row_rank,
    check_shape,
    check_symmetric,
    concrete_numpy,
    increasing_times,
)
from ._custom_types import (
    COEFFICIENTS,
    COSTS,
    NOISE,
    ArrayLike,
    Coefficient,
    CoefficientLike,
    Scalar,
    as_coefficient,
    as_float_array,
    coefficient_shapes,
    evaluate,
    is_function,
    shape_of,
)
from ._precision import check_functions_return, common_dtype, output_of, promoted


class Constraint(eqx.Module):
    """A waypoint constraint $E\\{C X(t_{k+1})\\} = \\alpha$ at the end of a stage.

    **Arguments:**

    - `C`: the output matrix, shape `(p, n)`, of full row rank.
    - `alpha`: the target of the expected output, shape `(p,)`.
    """

    C: Float[Array, "p n"]
    alpha: Float[Array, " p"]

    def __init__(self, C: ArrayLike, alpha: ArrayLike):
        self.C = as_float_array(C, "C")
        self.alpha = as_float_array(alpha, "alpha")
        if self.C.ndim != 2 or self.C.shape[0] == 0:
            raise ValueError(f"`C` must be a (p, n) matrix with p >= 1; got {self.C.shape}.")
        check_shape(self.alpha.shape, (self.C.shape[0],), "alpha", f"to match `C` {self.C.shape}")
        check_finite(self.C, "C")
        check_finite(self.alpha, "alpha")
        check_full_row_rank(self.C, "C")


class Penalty(eqx.Module):
    """A waypoint penalty $w |C X(t_{k+1}) - \\beta|^2$ at the end of a stage, or, with a
    matrix weight $W \\succeq 0$, $(C X(t_{k+1}) - \\beta)^T W (C X(t_{k+1}) - \\beta)$.

    With `C` and `beta` left out the penalty follows the stage's constraint: it is
    $w |C X(t_{k+1}) - \\alpha|^2$ with the constraint's `C` and `alpha` as they are when
    the problem is solved, the variance of the constrained output. Changing the
    constraint (by `eqx.tree_at`, [`stochplan_jax.study`][] or [`stochplan_jax.tune`][])
    changes the penalty with it; `penalty.C` and `penalty.beta` then stay None, and
    [`stochplan_jax.Stage.penalised_output`][] gives the pair in use. With `C` given and
    `beta` left out, `beta` is zero.

    **Arguments:**

    - `weight`: $w \\ge 0$, a scalar, or $W \\succeq 0$, a symmetric `(p, p)` matrix (`p`
      the rows of the penalised output): a weight per output and between outputs.
    - `C`: the penalised output, shape `(p, n)`, or None.
    - `beta`: the penalty's centre, shape `(p,)`, or None.
    """

    weight: Scalar | Float[Array, "p p"]
    C: Float[Array, "p n"] | None = None
    beta: Float[Array, " p"] | None = None

    def __init__(
        self, weight: ArrayLike, C: ArrayLike | None = None, beta: ArrayLike | None = None
    ):
        self.weight = as_float_array(weight, "weight")
        if self.weight.ndim not in (0, 2) or (
            self.weight.ndim == 2 and self.weight.shape[0] != self.weight.shape[1]
        ):
            raise ValueError(
                "`weight` must be a scalar or a square (p, p) matrix; got shape "
                f"{self.weight.shape}."
            )
        check_finite(self.weight, "weight")
        check_weight_value(self.weight, "weight")
        self.C = None if C is None else as_float_array(C, "C")
        if self.C is not None and self.C.ndim != 2:
            raise ValueError(f"`C` must be a (p, n) matrix; got shape {self.C.shape}.")
        if beta is not None and C is None:
            raise ValueError("`beta` was given without `C`: give both, or neither.")
        if self.C is not None and beta is None:
            beta = np.zeros(self.C.shape[0], self.C.dtype)
        self.beta = None if beta is None else as_float_array(beta, "beta")
        if self.C is not None:
            check_shape(self.beta.shape, (self.C.shape[0],), "beta", f"to match `C` {self.C.shape}")
            check_finite(self.C, "C")
            check_finite(self.beta, "beta")
            if self.weight.ndim == 2:
                p = self.C.shape[0]
                check_shape(self.weight.shape, (p, p), "weight", f"to match `C` {self.C.shape}")

    @property
    def follows_constraint(self) -> bool:
        """Whether the penalty takes its `C` and `beta` from the stage's constraint."""
        return self.C is None


# a matrix weight counts as positive semidefinite while its smallest eigenvalue is above
# minus this fraction of its largest (rounding)
_WEIGHT_RTOL = 1e-10


def weight_failure(weight, xp=np):
    """Whether a penalty weight fails $w \\ge 0$ (a scalar) or $W = W^T \\succeq 0$ (a
    matrix), to rounding, in numpy or `jax.numpy`.

    **Arguments:**

    - `weight`: the weight, `()` or `(p, p)`.
    - `xp`: numpy or `jax.numpy`.

    **Returns:**

    A bool.
    """
    weight = xp.asarray(weight)
    if weight.ndim == 0:
        return weight < 0
    finite = xp.all(xp.isfinite(weight))
    W = xp.where(finite, weight, xp.zeros_like(weight))
    scale = xp.max(xp.abs(W))
    eig = xp.linalg.eigvalsh(0.5 * (W + W.T))
    asymmetric = xp.max(xp.abs(W - W.T)) > 1e-10 * xp.maximum(scale, 1.0)
    return finite & (asymmetric | (eig[0] < -_WEIGHT_RTOL * scale))


def check_weight_value(weight, name: str) -> None:
    """Raise if a concrete penalty weight is negative, or a matrix weight not symmetric
    positive semidefinite."""
    value = concrete_numpy(weight)
    if value is None or not np.all(np.isfinite(value)) or not weight_failure(value):
        return
    if value.ndim == 0:
        raise ValueError(f"`{name}` must be >= 0; got {float(value)}.")
    raise ValueError(
        f"`{name}` must be a symmetric positive semidefinite matrix; got {value.tolist()}."
    )


def weight_matrix(weight, p: int) -> Float[Array, "p p"]:
    """A penalty weight as a `(p, p)` matrix: $w I$ for a scalar $w$."""
    weight = jnp.asarray(weight)
    return weight * jnp.eye(p, dtype=weight.dtype) if weight.ndim == 0 else weight


def penalty_form(weight, Chat: Float[Array, "p n1"]) -> Float[Array, "n1 n1"]:
    """$\\hat C^T W \\hat C$ (or $w \\hat C^T \\hat C$): the penalty as a quadratic form in
    $\\hat x = (x, 1)$, with $\\hat C = [C, -\\beta]$.

    **Arguments:**

    - `weight`: the penalty's weight, a scalar or `(p, p)`.
    - `Chat`: $\\hat C$, `(p, n + 1)`.

    **Returns:**

    The `(n + 1, n + 1)` matrix.
    """
    if jnp.ndim(weight) == 0:
        return weight * Chat.T @ Chat
    return Chat.T @ weight @ Chat


class Stage(eqx.Module):
    """One stage $[t_k, t_{k+1}]$ of the problem, ending at `t1` $= t_{k+1}$.

    Each of `A, B, c, G, H, G0, Q, S, R, q, r, rho` is a constant array or a function of time
    returning one (a plain function, or an `eqx.Module` whose array fields are then
    differentiable). Everything after `B` is keyword-only: `Stage(t1, A, B, G=G, R=R)`.

    **Arguments:**

    - `t1`: the stage's end time $t_{k+1}$.
    - `A`: drift, `(n, n)`.
    - `B`: control matrix, `(n, m)`.
    - `c`: affine drift, `(n,)`: $dX = (A X + B u + c)\\,dt + \\dots$ (a gravity, an
      inflow, a linearisation's offset). None: none.
    - `G`: state-dependent noise, `(n, n, d)`: `G[i]` multiplies `x_i`. None: none.
    - `H`: control-dependent noise, `(m, n, d)`: `H[j]` is the `n x d` matrix that
      control `u_j` scales (the convention of `G`). None: none. With `H`, `R` need only
      be symmetric (it may be singular or indefinite): the sweep then requires the
      control weight plus the control-noise term,
      $M(P) = R + \\Lambda(P)$, $\\Lambda_{jl} = \\mathrm{tr}(H_j^T P H_l)$, to stay
      positive definite along the solution, and reports the stage where it does not.
    - `G0`: additive noise, `(n, d)`. None: none.
    - `Q`, `S`, `R`, `q`, `r`, `rho`: running cost, shapes `(n, n)`, `(n, m)`,
      `(m, m)`, `(n,)`, `(m,)`, `()`. Defaults: `R = I`, the rest zero, in the dtype
      of the arrays given. With control-dependent noise `H`, `R` must be given (any
      symmetric matrix, `R = 0` for a control that costs only through its noise): the
      default `R = I` would add a cost the control-noise class does not assume.
      Functions of time among `Q`, `S`, `R` are checked for condition (2.3) at `t1`
      here and along the stage by the sweep (`RESULTS.cost_not_convex`).
    - `constraint`: a [`stochplan_jax.Constraint`][] at `t1`, or None.
    - `penalty`: a [`stochplan_jax.Penalty`][] at `t1`, or None.
    - `bounds`: bounds at `t1`: a [`stochplan_jax.SecondMomentBound`][] or a
      [`stochplan_jax.ChanceConstraint`][], or a tuple of them (default none).
      [`stochplan_jax.solve`][] meets them by finding their multipliers.
    """

    t1: Scalar
    A: Coefficient
    B: Coefficient
    c: Coefficient | None
    G: Coefficient
    H: Coefficient | None
    G0: Coefficient | None
    Q: Coefficient
    S: Coefficient
    R: Coefficient
    q: Coefficient
    r: Coefficient
    rho: Coefficient
    constraint: Constraint | None
    penalty: Penalty | None
    bounds: tuple[AnyBound, ...]

    def __init__(
        self,
        t1: ArrayLike,
        A: CoefficientLike,
        B: CoefficientLike,
        *,
        c: CoefficientLike | None = None,
        G: CoefficientLike | None = None,
        H: CoefficientLike | None = None,
        G0: CoefficientLike | None = None,
        Q: CoefficientLike | None = None,
        S: CoefficientLike | None = None,
        R: CoefficientLike | None = None,
        q: CoefficientLike | None = None,
        r: CoefficientLike | None = None,
        rho: CoefficientLike | None = None,
        constraint: Constraint | None = None,
        penalty: Penalty | None = None,
        bounds: AnyBound | tuple[AnyBound, ...] | None = None,
    ):
        self.t1 = as_float_array(t1, "t1")
        check_shape(self.t1.shape, (), "t1", "(a scalar time)")
        check_finite(self.t1, "t1")
        self.A = as_coefficient(A, "A")
        self.B = as_coefficient(B, "B")
        a_shape = shape_of(self.A, self.t1, "A")
        if len(a_shape) != 2 or a_shape[0] != a_shape[1] or a_shape[0] == 0:
            raise ValueError(f"`A` must be a square (n, n) matrix; got shape {a_shape}.")
        n = a_shape[0]
        b_shape = shape_of(self.B, self.t1, "B")
        if len(b_shape) != 2 or b_shape[0] != n or b_shape[1] == 0:
            raise ValueError(
                f"`B` must have shape (n, m) = ({n}, m) with m >= 1 to match `A` {a_shape}; "
                f"got {b_shape}."
            )
        m = b_shape[1]
        self.c = None if c is None else as_coefficient(c, "c")
        self.H = None if H is None else as_coefficient(H, "H")
        self.G0 = None if G0 is None else as_coefficient(G0, "G0")
        given = {"G": G, "Q": Q, "S": S, "R": R, "q": q, "r": r, "rho": rho}
        given = {k: None if v is None else as_coefficient(v, k) for k, v in given.items()}
        # the defaults take the dtype of the arrays given (float32 stays float32)
        given_first = (self.A, self.B, self.c, self.H, self.G0, *given.values())
        dtype = common_dtype([output_of(v, self.t1) for v in given_first])
        d = _noise_dimension(self.t1, n, m, given["G"], self.H, self.G0)
        # built in numpy and put on the device (jnp.zeros, or jnp.asarray of a numpy
        # array, would compile a small program for every new shape)
        shapes = coefficient_shapes(n, m, d)
        for name, value in given.items():
            if value is None:  # R = I, the rest zero
                value = np.eye(m, dtype=dtype) if name == "R" else np.zeros(shapes[name], dtype)
                value = jax.device_put(value)
            setattr(self, name, value)
        g_shape = shape_of(self.G, self.t1, "G")
        if len(g_shape) != 3 or g_shape[:2] != (n, n) or g_shape[2] == 0:
            raise ValueError(
                f"`G` must have shape (n, n, d) = ({n}, {n}, d) to match `A` {a_shape} "
                f"(G[i] is the n x d matrix multiplying x_i); got {g_shape}."
            )
        for name in NOISE:
            if getattr(self, name) is not None:
                check_shape(
                    shape_of(getattr(self, name), self.t1, name),
                    shapes[name],
                    name,
                    f"to match `A` {a_shape}, `B` {b_shape} and the noise dimension d = {d}",
                )
        if self.c is not None:
            check_shape(shape_of(self.c, self.t1, "c"), shapes["c"], "c", f"to match `A` {a_shape}")
        if self.H is not None and R is None:
            raise ValueError(
                "`R` must be given with `H` (control-dependent noise): any symmetric (m, m) "
                f"= ({m}, {m}) matrix, `np.zeros(({m}, {m}))` for a control that costs only "
                f"through its noise, or `np.eye({m})` for the cost |u|^2 that `R` defaults "
                "to without `H`; got none."
            )
        for name in COSTS:
            check_shape(
                shape_of(getattr(self, name), self.t1, name),
                shapes[name],
                name,
                f"to match `A` {a_shape} and `B` {b_shape}",
            )
        for name in COEFFICIENTS:
            check_finite(getattr(self, name), name)
        timed = [k for k in ("Q", "S", "R") if is_function(getattr(self, k))]
        if self.H is not None:
            # the control weight is R + Lambda(P(t)): the sweep checks its definiteness
            check_symmetric(self.R, "R")
            check_symmetric(self.Q, "Q")
        elif not timed:
            check_convexity(self.Q, self.S, self.R)
        elif concrete_numpy(self.t1) is not None:
            # functions of time are checked where they can be: at the stage's end
            Q, S, R = (jnp.asarray(evaluate(getattr(self, k), self.t1)) for k in "QSR")
            try:
                check_convexity(Q, S, R)
            except ValueError as e:
                verb = "depends" if len(timed) == 1 else "depend"
                where = f"at t1 = {float(self.t1)}; {', '.join(timed)} {verb} on time"
                raise ValueError(f"{e} ({where})") from None
        self.constraint = _checked_constraint(constraint, n)
        self.penalty = _checked_penalty(penalty, self.constraint, n)
        self.bounds = checked_bounds(bounds, self.constraint, n)

    @property
    def n(self) -> int:
        """State dimension."""
        return shape_of(self.A, self.t1, "A")[0]

    @property
    def m(self) -> int:
        """Control dimension."""
        return shape_of(self.B, self.t1, "B")[1]

    @property
    def d(self) -> int:
        """Noise dimension."""
        return shape_of(self.G, self.t1, "G")[2]

    @property
    def p(self) -> int:
        """Number of constrained outputs (0 without a constraint)."""
        return 0 if self.constraint is None else self.constraint.C.shape[0]

    def penalised_output(self) -> tuple[Float[Array, "p n"], Float[Array, " p"]] | None:
        """The output $C$ and centre $\\beta$ that the stage's penalty uses.

        **Returns:**

        `(C, beta)`: the penalty's own, or, for a penalty that follows the constraint,
        the constraint's `(C, alpha)` as they are now. None without a penalty.
        """
        if self.penalty is None:
            return None
        if self.penalty.follows_constraint:
            if self.constraint is None:  # removed after the stage was built
                raise ValueError(
                    "`penalty` follows the stage's constraint (it has no `C` of its own), "
                    "but `constraint` is None: give `Penalty(weight, C, beta)` or keep "
                    "the constraint."
                )
            return self.constraint.C, self.constraint.alpha
        return self.penalty.C, self.penalty.beta


def _noise_dimension(t1, n: int, m: int, G, H, G0) -> int:
    """The noise dimension `d`: the last axis of `G`, `H` and `G0`, which must agree.

    A disagreement names every noise field given and its `d` (none is more likely to be
    the wrong one than another).
    """
    expected = {"G": f"(n, n, d) = ({n}, {n}, d)", "H": f"(m, n, d) = ({m}, {n}, d)"}
    expected["G0"] = f"(n, d) = ({n}, d)"
    ds = {}
    for name, value, rank in zip(NOISE, (G, H, G0), (3, 3, 2), strict=True):
        if value is None:
            continue
        shape = shape_of(as_coefficient(value, name), t1, name)
        if len(shape) != rank or shape[-1] == 0:
            raise ValueError(f"`{name}` must have shape {expected[name]} with d >= 1; got {shape}.")
        ds[name] = shape
    if len({shape[-1] for shape in ds.values()}) > 1:
        raise ValueError(noise_dimension_message(ds))
    return next(iter(ds.values()), (1,))[-1]


# the start of the message for noise fields of different `d` (`_io` names the file keys)
NOISE_DIMENSIONS_DIFFER = "The noise fields disagree on the noise dimension d"


def noise_dimension_message(shapes: dict) -> str:
    """The error for noise fields whose last axes, the noise dimension `d`, differ.

    **Arguments:**

    - `shapes`: each noise field's name (e.g. `"G"`, `"stages[1].H"`) and its shape.
    """
    listed = ", ".join(f"`{name}` has d = {shape[-1]}" for name, shape in shapes.items())
    options = []
    for d in dict.fromkeys(shape[-1] for shape in shapes.values()):
        others = [
            f"`{name}` of shape {(*shape[:-1], d)}"
            for name, shape in shapes.items()
            if shape[-1] != d
        ]
        options.append(f"for d = {d}, {' and '.join(others)}")
    return (
        f"{NOISE_DIMENSIONS_DIFFER} (the number of Brownian motions, their last axis): "
        f"{listed}. Give them one d: {'; or '.join(options)} (a Brownian motion that "
        "does not act on a field is a zero column there)."
    )


def _checked_constraint(constraint, n: int) -> Constraint | None:
    if constraint is None:
        return None
    if not isinstance(constraint, Constraint):
        raise ValueError(
            f"`constraint` must be a Constraint or None; got {type(constraint).__name__}."
        )
    p, cols = constraint.C.shape
    if cols != n:
        raise ValueError(
            f"`constraint.C` must have shape (p, n) = ({p}, {n}) to match `A`; got {(p, cols)}."
        )
    return constraint


def _checked_penalty(penalty, constraint: Constraint | None, n: int) -> Penalty | None:
    """Check a penalty's shape, or that a penalty that follows the constraint has one."""
    if penalty is None:
        return None
    if not isinstance(penalty, Penalty):
        raise ValueError(f"`penalty` must be a Penalty or None; got {type(penalty).__name__}.")
    if penalty.C is None:
        if constraint is None:
            raise ValueError(
                "`penalty` has no `C` and the stage has no constraint to take it from: "
                "give `Penalty(weight, C, beta)` or add a constraint."
            )
        p = constraint.C.shape[0]
        if penalty.weight.ndim == 2:
            check_shape(
                penalty.weight.shape,
                (p, p),
                "penalty.weight",
                f"to match the constraint's `C` {constraint.C.shape}, which the penalty follows",
            )
        return penalty
    p, cols = penalty.C.shape
    if cols != n:
        raise ValueError(
            f"`penalty.C` must have shape (p, n) = ({p}, {n}) to match `A`; got {(p, cols)}."
        )
    return penalty


class Problem(eqx.Module):
    """A multi-stage stochastic trajectory planning problem.

    **Arguments:**

    - `x0`: the initial state, shape `(n,)`.
    - `t0`: the initial time.
    - `stages`: a tuple of [`stochplan_jax.Stage`][], with strictly increasing end times
      after `t0`, all of state dimension `n`.

    All the arrays are promoted to one floating dtype, by JAX's rules (a problem built
    from float32 arrays and Python numbers is float32; one float64 array makes it
    float64). A function of time counts with what it returns at its stage's end time,
    and must return the problem's dtype.
    """

    x0: Float[Array, " n"]
    t0: Scalar
    stages: tuple[Stage, ...]

    def __init__(self, x0: ArrayLike, t0: ArrayLike, stages):
        self.stages = checked_stages(stages, Stage)
        self.x0 = as_float_array(x0, "x0")
        self.t0 = as_float_array(t0, "t0")
        check_shape(self.t0.shape, (), "t0", "(a scalar time)")
        check_finite(self.t0, "t0")
        check_finite(self.x0, "x0")
        n = self.stages[0].n
        check_shape(self.x0.shape, (n,), "x0", f"to match stages[0].A ({n}, {n})")
        for k, stage in enumerate(self.stages[1:], start=1):
            if stage.n != n:
                raise ValueError(
                    f"`stages[{k}]` has state dimension {stage.n}; every stage must have "
                    f"n = {n} (the dimension of `x0`)."
                )
        _check_times(self.t0, [s.t1 for s in self.stages])
        _check_sampled_cover(self.t0, self.stages)
        _check_bounds(self.stages)
        # one floating dtype for all the arrays (JAX's promotion, as for `x0 + t0`)
        dtype = common_dtype((self.x0, self.t0, self.stages))
        self.x0, self.t0, self.stages = promoted((self.x0, self.t0, self.stages), dtype)
        check_functions_return(self.stages, dtype)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.x0.shape[0]

    @property
    def times(self) -> Float[Array, " N1"]:
        """The waypoint times $(t_0, t_1, \\ldots, t_N)$ (`N1` = N + 1)."""
        return jnp.stack([self.t0, *(s.t1 for s in self.stages)])


def check_problem_shapes(problem: Problem, name: str = "problem") -> None:
    """Every array of `problem` must have the shape its dimensions give it.

    `Problem` and `Stage` check the shapes when they are built; a problem changed since
    with `eqx.tree_at` was never rebuilt, and a wrong shape would otherwise surface as a
    shape error deep in the sweep that names no field. The shapes are known under
    `jax.jit` too, so the check is the same there. The dimensions: `n` from `x0`, on
    each stage `m` from `B` and `d` from `G`, `p` from the constraint's (or the
    penalty's) `C`. Coefficients that are functions of time were checked at
    construction and are not called again here.

    **Arguments:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `name`: the argument's name, the start of each field's name in the error.

    **Raises:**

    A `ValueError` naming the field, the shape expected (and the field it follows) and
    the shape received.
    """
    # an eager solve asks on every call: the problems (immutable) and the structures
    # and shapes that passed are kept
    if _PASSED.get(id(problem)) is problem:
        return
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    key = (name, treedef, tuple(getattr(x, "shape", None) for x in leaves))
    try:
        if key in _SHAPES_PASSED:
            return
    except TypeError:  # a static field that cannot be hashed: checked every time
        key = None
    _check_problem_shapes(problem, name)
    _PASSED[id(problem)] = problem
    if key is not None:
        _SHAPES_PASSED[key] = None
        while len(_SHAPES_PASSED) > 256:
            _SHAPES_PASSED.pop(next(iter(_SHAPES_PASSED)))


_SHAPES_PASSED: dict = {}
_PASSED: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def _check_problem_shapes(problem: Problem, name: str) -> None:
    x0 = getattr(problem.x0, "shape", ())
    if len(x0) != 1 or x0[0] == 0:
        raise ValueError(f"`{name}.x0` must be a state vector of shape (n,); got {x0}.")
    _expect(problem.t0, (), f"{name}.t0", "(a scalar time)")
    n, ref = x0[0], f"`{name}.x0` {x0}"
    for k, stage in enumerate(problem.stages):
        where = f"{name}.stages[{k}]"
        _expect(stage.t1, (), f"{where}.t1", "(a scalar time)")
        _expect(stage.A, (n, n), f"{where}.A", f"to match {ref}")
        B = _shape(stage.B)
        if B is not None and (len(B) != 2 or B[0] != n or B[1] == 0):
            raise ValueError(
                f"`{where}.B` must have shape (n, m) = ({n}, m) with m >= 1 to match {ref}; "
                f"got {B}."
            )
        m = stage.m if B is None else B[1]
        b_ref = f"`{where}.B` ({n}, {m})"
        ds = {}
        for field, rank in zip(NOISE, (3, 3, 2), strict=True):
            shape = _shape(getattr(stage, field))
            if shape is not None and len(shape) == rank:
                ds[f"{where}.{field}"] = shape
        if len({shape[-1] for shape in ds.values()}) > 1:
            raise ValueError(noise_dimension_message(ds))
        d = next(iter(ds.values()), (None,))[-1]
        noise = "the noise dimension d" if d is None else f"the noise dimension d = {d}"
        for field, shape in coefficient_shapes(n, m, d).items():
            if field in ("A", "B"):  # checked above
                continue
            why = f"to match {b_ref if field in _HAS_M else ref}"
            why = f"{why} and {noise}" if field in NOISE else why
            why = why if shape else "(a scalar)"
            _expect(getattr(stage, field), shape, f"{where}.{field}", why)
        for part in ("constraint", "penalty"):
            _check_output_shapes(getattr(stage, part), n, f"{where}.{part}", ref)
        for j, bound in enumerate(getattr(stage, "bounds", ())):
            _check_output_shapes(bound, n, f"{where}.bounds[{j}]", ref)
        if stage.penalty is not None and stage.penalty.C is None and stage.constraint is None:
            raise ValueError(
                f"`{where}.penalty` follows the stage's constraint (it has no `C` of its "
                f"own), but `{where}.constraint` is None: give `Penalty(weight, C, beta)` "
                "or keep the constraint."
            )
        pen, con = stage.penalty, stage.constraint
        if pen is not None and pen.C is None and len(_shape(pen.weight)) == 2:
            rows = _shape(con.C)[0]
            _expect(
                pen.weight,
                (rows, rows),
                f"{where}.penalty.weight",
                f"to match `{where}.constraint.C`, which the penalty follows",
            )


# the coefficients whose shape follows `B`'s control dimension m (the rest follow `A`)
_HAS_M = ("B", "H", "S", "R", "r")


def _check_output_shapes(obj, n: int, where: str, ref: str) -> None:
    """The shapes of a constraint's `(C, alpha)` or a penalty's `(weight, C, beta)`."""
    if obj is None:
        return
    if isinstance(obj, Penalty):
        if len(_shape(obj.weight)) != 2:
            _expect(obj.weight, (), f"{where}.weight", "(a scalar or a (p, p) matrix)")
        C, target = obj.C, obj.beta
    elif isinstance(obj, Constraint):
        C, target = obj.C, obj.alpha
    else:  # a bound
        C, target = obj.C, obj.beta
    if C is None:
        return
    shape = _shape(C)
    if len(shape) != 2 or shape[1] != n or shape[0] == 0:
        raise ValueError(
            f"`{where}.C` must have shape (p, n) = (p, {n}) with p >= 1 to match {ref}; "
            f"got {shape}."
        )
    label = "alpha" if isinstance(obj, Constraint) else "beta"
    _expect(target, (shape[0],), f"{where}.{label}", f"to match `{where}.C` {shape}")
    p = shape[0]
    if isinstance(obj, Penalty) and len(_shape(obj.weight)) == 2:
        _expect(obj.weight, (p, p), f"{where}.weight", f"to match `{where}.C` {shape}")
    if isinstance(obj, SecondMomentBound) and len(_shape(obj.bound)) != 0:
        _expect(obj.bound, (p, p), f"{where}.bound", f"to match `{where}.C` {shape}")
    if isinstance(obj, ChanceConstraint):
        for name in ("radius", "probability"):
            _expect(getattr(obj, name), (), f"{where}.{name}", "(a scalar)")


def _shape(x) -> tuple | None:
    """The shape of an array (or tracer), None for a function of time or None."""
    if x is None or is_function(x):
        return None
    return tuple(getattr(x, "shape", ()))


def _expect(x, shape: tuple, name: str, why: str) -> None:
    """Raise if array `x` (not a function of time, not None) has another shape than
    `shape`; a None in `shape` matches any length."""
    got = _shape(x)
    if got is None:
        return
    if len(got) != len(shape) or any(
        e is not None and g != e for g, e in zip(got, shape, strict=True)
    ):
        want = ", ".join("d" if e is None else str(e) for e in shape)
        want = f"({want},)" if len(shape) == 1 else f"({want})"
        raise ValueError(f"`{name}` must have shape {want} {why}; got {got}.")


def constraint_rows(problem: Problem) -> int:
    """The rows of all of `problem`'s waypoint constraints: the most multipliers that
    any sweep or moment solve carries (the precommitted sweep carries them all)."""
    return sum(s.constraint.C.shape[0] for s in problem.stages if s.constraint is not None)


def checked_stages(stages, kind: type) -> tuple:
    """`stages` as a non-empty tuple of `kind` (one bare stage is accepted too).

    **Arguments:**

    - `stages`: the `stages` argument of a problem.
    - `kind`: the stage class expected (`Stage`, or `RouteStage` for a route).

    **Returns:**

    The tuple of stages.
    """
    if isinstance(stages, kind):
        stages = (stages,)
    if not isinstance(stages, (tuple, list)) or len(stages) == 0:
        raise ValueError(f"`stages` must be a non-empty tuple of {kind.__name__}; got {stages!r}.")
    for k, stage in enumerate(stages):
        if not isinstance(stage, kind):
            raise ValueError(
                f"`stages[{k}]` must be a {kind.__name__}; got {type(stage).__name__}."
            )
    return tuple(stages)


def _check_sampled_cover(t0, stages) -> None:
    """Refuse a `Sampled` coefficient whose knots do not cover a stage it is used on: it is
    never extrapolated (checked where the times and knots are concrete)."""
    from ._sampled import AbstractSampled

    start = concrete_numpy(t0)
    for k, stage in enumerate(stages):
        end = concrete_numpy(stage.t1)
        for name in COEFFICIENTS:
            value = getattr(stage, name)
            knots = concrete_numpy(value.ts) if isinstance(value, AbstractSampled) else None
            if knots is None or start is None or end is None:
                continue
            if knots[0] > start or knots[-1] < end:
                raise ValueError(
                    f"`stages[{k}].{name}` is sampled on [{knots[0]}, {knots[-1]}], which does "
                    f"not cover the stage [{float(start)}, {float(end)}]: a `Sampled` "
                    "coefficient is not extrapolated; give knots from the stage's start to "
                    "its end."
                )
        start = end


def _check_bounds(stages) -> None:
    """The bounds' value conditions that involve their stage (a Cantelli bound's mean
    fixed by the constraint), where the values are concrete, naming the stage."""
    for k, stage in enumerate(stages):
        for j, bound in enumerate(stage.bounds):
            if not all(
                concrete_numpy(x) is not None
                for x in jax.tree_util.tree_leaves((bound, stage.constraint))
            ):
                continue
            for failed, message in bound_conditions(
                bound, stage.constraint, f"stages[{k}].bounds[{j}]"
            ):
                if bool(failed):
                    raise ValueError(message)


def _check_times(t0, t1s) -> None:
    values = [concrete_numpy(t) for t in (t0, *t1s)]
    if any(v is None for v in values):
        return
    for k, increasing in enumerate(increasing_times(values), start=1):
        if not increasing:
            before = "t0" if k == 1 else f"stages[{k - 2}].t1"
            raise ValueError(
                f"Stage times must be strictly increasing: `stages[{k - 1}].t1` = "
                f"{float(values[k])} must be > `{before}` = {float(values[k - 1])}."
            )
