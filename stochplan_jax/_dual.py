r"""The bounds' multipliers: a projected Newton search on the dual (math notes 11).

For multipliers $w$ (a $w_k \ge 0$ per scalar bound, a $W_k \succeq 0$ per matrix bound)
the inner problem is the library's own: the problem with the penalties
$w_k |C_k X - \beta_k|^2$ (or $(C_k X - \beta_k)^T W_k (C_k X - \beta_k)$) added at the
bounds' waypoints, whose value is $V(w)$. The dual $g(w) = V(w) - \sum_k \langle w_k, b_k
\rangle$ is concave, with $\nabla g = E|C_k X - \beta_k|^2(w) - b_k$ (Danskin); the
search maximises it over $w \ge 0$ with Newton steps, the derivatives of $V$ by forward
differentiation of the sweep.

The variables are one vector $y$: a scalar multiplier as it is, a matrix one by its
upper triangle, the off-diagonal entries times $\sqrt 2$, so that $\langle W, S \rangle =
y \cdot s$ and the projection onto $W \succeq 0$ (eigenvalues clipped at zero) is the
Euclidean one. A step:

- for a scalar bound that is *free* ($w_k > 0$ or the bound violated), Newton on
  $\log E|\cdot|^2 = \log b_k$ in the variable $\log(w_k + w_{0,k})$: the second moment
  falls off like a power of the weight, so that this converges in a few steps where
  Newton on $E|\cdot|^2 = b_k$ itself creeps from $w = 0$ to a large $w^*$; a bound
  with $w_k = 0$ and $E|\cdot|^2 \le b_k$ stays at zero;
- for a matrix bound, the semismooth Newton step on $W = \Pi(W + c\,\nabla_W g)$;
- the step is projected, and quartered until the dual does not fall.

The Newton steps run at loosened tolerances (a `PIDController`'s $r_{tol}, a_{tol}$
times $10^5$, at most $10^{-7}$; $10^{-4}$ while a second moment is a factor $e$ or more
from its bound), each sweep differentiated twice (the Hessian costs about three times
the gradient). Where the optimality conditions hold to $10^{-5}$ the Hessian is held,
and the steps at the solve's own tolerances take the gradient alone (chord steps: the
held Hessian is as accurate as the loosened tolerances, and the step it errs in is
about the loosened tolerances' error). The last step, taken where the conditions hold
to $10^{-6}$ (and to $10^{-12}$ over the held Hessian's residual), is not evaluated
again: its second moments are predicted to second order, and the plan's sweep at the
multipliers follows.
"""

from typing import NamedTuple

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._bounds import ChanceConstraint, describe, is_matrix, second_moment
from ._jit import filter_jit
from ._ode_options import ODEOptions
from ._problem import Penalty, Problem, weight_matrix
from ._solution import RESULTS, BoundsReport
from ._sweep import sweep_value

# the most evaluations (each a sweep with its first, and in a Newton step second,
# derivatives)
MAX_ITERATIONS = 40
# the loosest tolerances of a Newton step far from the multipliers (see `_graded`)
_FAR = 1e-4
# the Newton steps at loosened tolerances end, their last Hessian held for the steps at
# the solve's tolerances, where the optimality conditions hold to this ...
_HELD = 1e-5
# ... or hold to this and no longer fall tenfold a step (the loosened tolerances' error)
_LOOSE_DONE = 1e-3
# ... and the search where they hold to this at the solve's tolerances, and their
# product with the residual where the held Hessian was evaluated to this squared: one
# more step, not evaluated, then brings them to about that product (or the square)
_TIGHT_DONE = 1e-6
# a multiplier this many times the weight that makes its bound's penalty as large as the
# unbounded value, with the bound still violated: the dual is unbounded
_CAP = 1e12
# a Newton step multiplies a scalar multiplier (plus its offset) by at most this
_MAX_GROWTH = 1e4
# the guard against division by zero: the smallest normal float32 (a float64 guard such
# as 1e-300 would be zero in float32)
_TINY = float(np.finfo(np.float32).tiny)


class Slot(NamedTuple):
    """Where one bound's multiplier lies in the search's vector $y$."""

    k: int  # the stage
    j: int  # the bound's index in `stage.bounds`
    p: int  # the output's rows
    matrix: bool  # a matrix bound (a (p, p) multiplier)
    start: int  # its first entry in y
    size: int  # its entries in y: 1, or p (p + 1) / 2


def slots(problem: Problem) -> tuple[Slot, ...]:
    """The bounds of `problem`, stage by stage, as [`Slot`][]s (empty without bounds)."""
    out, start = [], 0
    for k, stage in enumerate(problem.stages):
        for j, bound in enumerate(stage.bounds):
            p, matrix = bound.C.shape[0], is_matrix(bound)
            size = p * (p + 1) // 2 if matrix else 1
            out.append(Slot(k, j, p, matrix, start, size))
            start += size
    return tuple(out)


def _triangle(p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows, columns and scales ($1$ on the diagonal, $\\sqrt 2$ off it) of the
    upper triangle of a `(p, p)` matrix, in the order of $y$."""
    rows, cols = np.triu_indices(p)
    return rows, cols, np.where(rows == cols, 1.0, np.sqrt(2.0))


def to_vector(S: Float[Array, "p p"]) -> Float[Array, " q"]:
    """A symmetric matrix as its entries in $y$ (see the module's docstring)."""
    rows, cols, scale = _triangle(S.shape[0])
    return S[rows, cols] * jnp.asarray(scale, S.dtype)


def to_matrix(v: Float[Array, " q"], p: int) -> Float[Array, "p p"]:
    """The inverse of [`to_vector`][]."""
    rows, cols, scale = _triangle(p)
    half = jnp.zeros((p, p), v.dtype).at[rows, cols].set(v / jnp.asarray(scale, v.dtype))
    return half + jnp.triu(half, 1).T


def multipliers(y: Float[Array, " q"], where: tuple[Slot, ...]) -> tuple:
    """The multipliers in $y$, per bound: a scalar, or a `(p, p)` matrix."""
    out = []
    for s in where:
        v = y[s.start : s.start + s.size]
        out.append(to_matrix(v, s.p) if s.matrix else v[0])
    return tuple(out)


def bound_values(problem: Problem, where: tuple[Slot, ...]) -> tuple:
    """Each bound's $b_k$ (a scalar, or the matrix $\\Sigma_k$)."""
    return tuple(second_moment(problem.stages[s.k].bounds[s.j])[2] for s in where)


def _vector(values: tuple, where: tuple[Slot, ...]) -> Float[Array, " q"]:
    """Per-bound scalars or matrices as one vector in the coordinates of $y$."""
    parts = [
        to_vector(v) if s.matrix else jnp.reshape(v, (1,))
        for v, s in zip(values, where, strict=True)
    ]
    return jnp.concatenate(parts)


def penalised(problem: Problem, weights: tuple, where: tuple[Slot, ...]) -> Problem:
    """The inner problem: each bounded stage's penalty joined by its bounds' penalties
    with the multipliers `weights` (one [`stochplan_jax.Penalty`][] with a block-diagonal
    weight on the stacked outputs), and no bounds.

    **Arguments:**

    - `problem`: the problem with bounds.
    - `weights`: a multiplier per bound (see [`multipliers`][]).
    - `where`: the bounds' [`Slot`][]s.

    **Returns:**

    The [`stochplan_jax.Problem`][] whose value is $V(w)$.
    """
    stages = list(problem.stages)
    for k, stage in enumerate(stages):
        mine = [(s, w) for s, w in zip(where, weights, strict=True) if s.k == k]
        if not mine:
            continue
        Cs, betas, blocks = [], [], []
        if stage.penalty is not None:
            C, beta = stage.penalised_output()
            Cs.append(C)
            betas.append(beta)
            blocks.append(weight_matrix(stage.penalty.weight, C.shape[0]))
        for s, w in mine:
            C, beta, _ = second_moment(stage.bounds[s.j])
            Cs.append(C)
            betas.append(beta)
            blocks.append(weight_matrix(w, s.p))
        dtype = problem.x0.dtype
        W = jax.scipy.linalg.block_diag(*[b.astype(dtype) for b in blocks])
        C = jnp.concatenate([c.astype(dtype) for c in Cs])
        beta = jnp.concatenate([b.astype(dtype) for b in betas])
        stages[k] = eqx.tree_at(
            lambda st: (st.penalty, st.bounds),
            stage,
            (Penalty(W, C, beta), ()),
            is_leaf=lambda x: x is None,
        )
    return eqx.tree_at(lambda p: p.stages, problem, tuple(stages))


def _loosened(controller, factor: float = 1e5, most: float = 1e-7):
    """The search's first controller: a `PIDController`'s tolerances times `factor`, at
    most `most` (never tighter than the solve's); another controller as it is.

    **Returns:**

    `(loose, tight)`, the controllers of the two phases, or `(None, controller)` where
    the tolerances cannot be loosened.
    """
    if not isinstance(controller, dfx.PIDController):
        return None, controller

    def loosen(tol):
        tol = jnp.asarray(tol, dtype=float)
        return jnp.maximum(tol, jnp.minimum(tol * factor, most))

    rtol, atol = jnp.asarray(controller.rtol, float), jnp.asarray(controller.atol, float)
    tight = eqx.tree_at(lambda c: (c.rtol, c.atol), controller, (rtol, atol))
    loose = eqx.tree_at(lambda c: (c.rtol, c.atol), controller, (loosen(rtol), loosen(atol)))
    return loose, tight


def _graded(loose, residual):
    """The controller of a Newton step from a point whose optimality conditions hold to
    `residual`: `loose` ([`_loosened`][]'s), its tolerances raised to $10^{-4}$ where
    the residual is at least 1 (a second moment a factor $e$ or more from its bound: the
    Newton step from the point evaluated then errs by far more than such a sweep).

    **Returns:**

    `(controller, far)`: the controller, and the tolerance it was raised to (0 where it
    was not).
    """
    far = jnp.where(residual >= 1.0, _FAR, 0.0)
    far = jnp.where(far > jnp.minimum(loose.rtol, loose.atol), far, 0.0)
    tolerances = (jnp.maximum(loose.rtol, far), jnp.maximum(loose.atol, far))
    return eqx.tree_at(lambda c: (c.rtol, c.atol), loose, tolerances), far


def _derivatives(y, problem, options, formulation, where, b, hessian: bool = True):
    """$g(y)$, $\\nabla g(y)$, $\\nabla^2 g(y)$ and the sweep's result code at $y$, by
    forward differentiation of the sweep in the handful of variables: twice, or once
    without `hessian` (then the Hessian returned is None)."""

    def dual(y):
        inner = penalised(problem, multipliers(y, where), where)
        value, result = sweep_value(inner, options, formulation)
        g = value - y @ b
        return g, (g, value, result)

    if not hessian:
        grad, (g, value, result) = jax.jacfwd(dual, has_aux=True)(y)
        return g, grad, None, value, result

    def gradient(y):
        grad, aux = jax.jacfwd(dual, has_aux=True)(y)
        return grad, (grad, aux)

    hess, (grad, (g, value, result)) = jax.jacfwd(gradient, has_aux=True)(y)
    return g, grad, 0.5 * (hess + hess.T), value, result


def _project(y, where):
    """$y$ projected onto the multipliers' cone: scalars clipped at zero, matrices'
    eigenvalues clipped at zero."""
    parts = []
    for s in where:
        v = y[s.start : s.start + s.size]
        if s.matrix:
            e, U = jnp.linalg.eigh(to_matrix(v, s.p))
            v = to_vector((U * jnp.maximum(e, 0.0)[None, :]) @ U.T)
        else:
            v = jnp.maximum(v, 0.0)
        parts.append(v)
    return jnp.concatenate(parts)


def _projection_derivative(Y: Float[Array, "p p"]) -> Float[Array, "q q"]:
    """The derivative of the projection onto $\\{W \\succeq 0\\}$ at a symmetric `Y`, as a
    matrix in the coordinates of $y$: $E \\mapsto U (\\Omega \\circ U^T E U) U^T$ with
    $\\Omega_{ij} = (\\lambda_i^+ - \\lambda_j^+)/(\\lambda_i - \\lambda_j)$ (1 where both
    are positive, 0 where neither is)."""
    p = Y.shape[0]
    lam, U = jnp.linalg.eigh(Y)
    plus = jnp.maximum(lam, 0.0)
    li, lj = lam[:, None], lam[None, :]
    differ = jnp.abs(li - lj) > 1e-14 * (jnp.max(jnp.abs(lam)) + _TINY)
    ratio = (plus[:, None] - plus[None, :]) / jnp.where(differ, li - lj, 1.0)
    same = ((li > 0) & (lj > 0)).astype(Y.dtype)
    omega = jnp.where(differ, ratio, same)
    q = p * (p + 1) // 2

    def apply(e):
        E = to_matrix(e, p)
        return to_vector(U @ (omega * (U.T @ E @ U)) @ U.T)

    return jax.vmap(apply, out_axes=1)(jnp.eye(q, dtype=Y.dtype))


def _newton_target(y, s, H, b, w0, where):
    """The Newton point from $y$ with second moments `s` and their derivative `H`
    (before the step length and the projection): see the module's docstring."""
    q = y.shape[0]
    grad = s - b
    eye = jnp.eye(q, dtype=y.dtype)
    rows, rhs = [], []
    scale = jnp.ones(q, y.dtype)  # the unknowns: d log(w + w0) for scalars, dy else
    for sl in where:
        i = sl.start
        if sl.matrix:
            block = slice(i, i + sl.size)
            G = to_matrix(grad[block], sl.p)
            c = 1.0 / jnp.maximum(jnp.max(jnp.abs(jnp.diag(H)[block])), _TINY)
            Y = to_matrix(y[block], sl.p) + c * G
            D = _projection_derivative(Y)
            # a floor on the curvature: a flat direction gives a long step, not a singular one
            Hb = H[block] - 1e-9 * jnp.max(jnp.abs(H[block])) * eye[block]
            rows.append(eye[block] - D @ (eye[block] + c * Hb))
            rhs.append(to_vector(_project_matrix(Y)) - y[block])
        else:
            free = (y[i] > 0) | (grad[i] > 0)
            si = jnp.maximum(s[i], _TINY)
            scale = scale.at[i].set(y[i] + w0[i])
            row = H[i] / si
            # d log s / d log(w + w0) is at most -1e-3: a flat second moment (one that
            # the weight no longer moves) gives the longest step, not a singular system
            slope = row[i] * scale[i]
            row = row.at[i].set(jnp.where(slope > -1e-3, -1e-3 / scale[i], row[i]))
            rows.append(jnp.where(free, row, eye[i])[None, :])
            rhs.append(jnp.where(free, -jnp.log(si / b[i]), 0.0)[None])
    J = jnp.concatenate(rows) * scale[None, :]
    z = jnp.linalg.solve(J, jnp.concatenate(rhs))
    z = jnp.where(jnp.all(jnp.isfinite(z)), z, jnp.zeros_like(z))
    target = y + z
    for sl in where:
        if not sl.matrix:
            i = sl.start
            grown = (y[i] + w0[i]) * jnp.exp(jnp.clip(z[i], -50.0, np.log(_MAX_GROWTH))) - w0[i]
            target = target.at[i].set(grown)
    return target


def _project_matrix(Y):
    e, U = jnp.linalg.eigh(Y)
    return (U * jnp.maximum(e, 0.0)[None, :]) @ U.T


def _residual(y, s, H, b, where):
    """How far $y$ is from the optimality conditions, relative: $|\\log(s_k / b_k)|$ for a
    free scalar bound, the natural residual over $c \\|\\Sigma\\|$ for a matrix bound."""
    out = []
    grad = s - b
    for sl in where:
        i = sl.start
        if sl.matrix:
            block = slice(i, i + sl.size)
            c = 1.0 / jnp.maximum(jnp.max(jnp.abs(jnp.diag(H)[block])), _TINY)
            Y = to_matrix(y[block], sl.p) + c * to_matrix(grad[block], sl.p)
            F = to_vector(_project_matrix(Y)) - y[block]
            out.append(jnp.linalg.norm(F) / (c * jnp.linalg.norm(b[block])))
        else:
            free = (y[i] > 0) | (grad[i] > 0)
            out.append(jnp.where(free, jnp.abs(jnp.log(jnp.maximum(s[i], _TINY) / b[i])), 0.0))
    return jnp.max(jnp.stack(out))


class Search(eqx.Module):
    """The outcome of [`search`][]: the multipliers and what the report needs."""

    y: Float[Array, " q"]
    second_moments: Float[Array, " q"]
    bounds: Float[Array, " q"]
    iterations: Array
    newton: Array  # of the iterations, those that evaluated the Hessian (else chord steps)
    status: Array  # 1 converged, 2 unbounded, 3 stalled, 4 iterations spent, 5 failed
    first_result: RESULTS  # the sweep's code at y = 0 (a failure there is the problem's)
    residual: Array
    reference: Float[Array, " q"]  # the weight scale of each bound (see `search`)
    # per bound, for the report: the multipliers, the second moments, whether active
    weights: tuple
    moments: tuple
    active: tuple
    gap: Array
    planned: tuple  # the multipliers of the plan: `weights`, or zeros after a failure
    # the penalised problem at the multipliers, built in the program (an eager solve,
    # which needs no derivatives through it), or None
    inner: Problem | None
    # for an eager report, made in the program: each bound's b_k, and the result code
    # (see `result_of`)
    values: tuple
    result: RESULTS


@filter_jit
def search(
    problem: Problem,
    options: ODEOptions,
    formulation: str,
    where: tuple,
    checks: tuple,
    build_inner: bool = False,
) -> "Search":
    """The multiplier search, compiled: `lax.while_loop`s whose bodies are one sweep
    with its derivatives (Newton steps at loosened tolerances, then chord steps at the
    solve's; one loop of Newton steps where the tolerances cannot be loosened).

    **Arguments:**

    - `problem`: the problem with bounds; `options`: the search's [`ODEOptions`][]
      (forward-mode adjoint, `dense=False`, `throw=False`); `formulation`: the sweep's.
    - `where`: the bounds' [`Slot`][]s.
    - `checks`: `(raise, messages)`: with `raise` (under a transform with `throw=True`)
      a failed search raises the message of the bound it names (Equinox's run-time
      error), eagerly the caller raises its own (with the numbers).
    - `build_inner`: build the penalised problem at the multipliers here (eagerly: in
      the program it costs nothing; under a transform the caller builds it from the
      differentiable problem).

    **Returns:**

    A [`Search`][].
    """
    problem = jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, problem
    )
    b = _vector(bound_values(problem, where), where)
    q, dtype = b.shape[0], b.dtype
    b = b.astype(dtype)
    loose, tight = _loosened(options.stepsize_controller)
    phased = loose is not None

    def evaluate(y, controller, hessian):
        opts = eqx.tree_at(lambda o: o.stepsize_controller, options, controller)
        return _derivatives(y, problem, opts, formulation, where, b, hessian)

    def graded(c):
        return _graded(loose, c["residual"])

    def fixed(controller):
        return lambda c: (controller, jnp.zeros((), dtype))

    scalar = np.zeros(q, bool)
    for sl in where:
        if not sl.matrix:
            scalar[sl.start] = True
    # bounds the constructors would refuse (set under a transform): no search; the
    # plan's sweep reports them
    invalid = jnp.any(~jnp.isfinite(b)) | jnp.any(jnp.asarray(scalar) & ~(b > 0))
    zero = jnp.zeros((), dtype)
    init = dict(
        it=jnp.asarray(0),
        newton=jnp.asarray(0),
        y=jnp.zeros(q, dtype),
        g=zero,
        s=jnp.zeros(q, dtype),
        H=jnp.zeros((q, q), dtype),
        value0=zero,
        alpha=jnp.ones((), dtype),
        phase=jnp.asarray(0 if phased else 1),
        g_phase=jnp.asarray(0 if phased else 1),  # the phase that evaluated `g`
        g_far=zero,  # the tolerance `_graded` raised for `g`'s evaluation, or 0
        w0=jnp.ones(q, dtype),
        wref=jnp.ones(q, dtype),
        status=jnp.asarray(0),
        first_result=RESULTS.successful,
        residual=jnp.asarray(jnp.inf, dtype),
        r_hessian=jnp.asarray(jnp.inf, dtype),  # the residual where `H` was evaluated
        final=jnp.zeros(q, dtype),
        s_final=jnp.zeros(q, dtype),
    )

    def iteration(controller_of, hessian: bool, tight_phase: bool):
        """The body of one of the search's loops: a step whose sweep runs with the
        controller `controller_of(c)` returns (with the tolerance it raised, for the
        comparison of dual values), differentiated twice (a Newton step) or once (a
        chord step, the last Newton step's Hessian held); `tight_phase`: the loop at the
        solve's tolerances, in which the search ends."""

        def body(c):
            first = c["it"] == 0
            target = _newton_target(c["y"], c["s"], c["H"], b, c["w0"], where)
            step = c["y"] + c["alpha"] * (target - c["y"])
            trial = jnp.where(first, c["y"], _project(step, where))
            controller, far = controller_of(c)
            g, grad, H, value, result = evaluate(trial, controller, hessian)
            H = c["H"] if H is None else H
            s = grad + b
            ok = (result == RESULTS.successful) & jnp.isfinite(g) & jnp.all(jnp.isfinite(H))
            ok &= jnp.all(jnp.isfinite(s))
            # the dual's values are as accurate as the tolerances of the phase; the first
            # evaluation at the solve's tolerances is not compared with one at the
            # loosened ones (their difference may be the loosened tolerances' error)
            noise = jnp.maximum(1e-6, 10 * jnp.maximum(far, c["g_far"])) if phased else 1e-10
            rise = g >= c["g"] - noise * (jnp.abs(value) + jnp.abs(trial @ b))
            phase = 1 if tight_phase else 0
            accept = first | (ok & (rise | (c["g_phase"] != phase)))
            new = dict(c)
            new["it"] = c["it"] + 1
            new["first_result"] = RESULTS.where(first, result, c["first_result"])
            # the scales, from the unbounded problem: the weight at which a bound's
            # penalty is as large as the unbounded value, or (where that value is near
            # zero, a problem whose costs are all in the penalties) the weight at which
            # the second moment's slope would take it to zero, whichever is larger; and
            # the offset of the log-weight steps (a second moment the weight hardly
            # moves would make the slope's scale enormous: it is held within 1e6 of the
            # value's, or of 1/b where that is zero)
            slope_scale = s / jnp.maximum(jnp.abs(jnp.diag(H)), _TINY)
            value_scale = (jnp.abs(value) + _TINY) / jnp.maximum(b, _TINY)
            most = 1e6 * jnp.maximum(value_scale, 1.0 / jnp.maximum(b, _TINY))
            wref = jnp.maximum(value_scale, jnp.minimum(slope_scale, most))
            offset = jnp.clip(slope_scale, 1e-6 * wref, 1e6 * wref)
            new["wref"] = jnp.where(first, wref, c["wref"])
            new["w0"] = jnp.where(first, jnp.where(scalar, offset, 1.0), c["w0"])
            new["value0"] = jnp.where(first, value, c["value0"])
            for key, v in (("y", trial), ("g", g), ("s", s), ("H", H)):
                new[key] = jnp.where(accept, v, c[key])
            new["alpha"] = jnp.where(accept, 1.0, 0.25 * c["alpha"])
            new["g_phase"] = jnp.where(accept, phase, c["g_phase"])
            new["g_far"] = jnp.where(accept, far, c["g_far"])
            residual = _residual(new["y"], new["s"], new["H"], b, where)
            new["residual"] = residual
            if hessian:
                new["newton"] = c["newton"] + 1
                new["r_hessian"] = residual
            if tight_phase:
                # the last Newton step, predicted to second order: its error is about the
                # residual times the Hessian's (a held Hessian's, about the residual where
                # it was evaluated, or the loosened tolerances' error)
                held = residual * jnp.maximum(new["r_hessian"], _TIGHT_DONE)
                done = accept & (residual < _TIGHT_DONE) & (held < _TIGHT_DONE**2)
            else:
                # the Hessian is held from here where it is accurate enough for the steps
                # at the solve's tolerances: where the residual is small, or no longer
                # falls (the loosened tolerances' error)
                settled = (residual < _LOOSE_DONE) & (residual > 0.1 * c["residual"])
                new["phase"] = jnp.where(accept & ((residual < _HELD) | settled), 1, 0)
                done = jnp.asarray(False)
            last = _project(
                _newton_target(new["y"], new["s"], new["H"], b, new["w0"], where), where
            )
            last = jnp.where(residual < 1e-13, new["y"], last)
            new["final"] = jnp.where(done, last, new["y"])
            new["s_final"] = jnp.where(done, new["s"] + new["H"] @ (last - new["y"]), new["s"])
            violated = new["s"] > b * (1 + 1e-8)
            unbounded = jnp.any(scalar & violated & (new["y"] > _CAP * new["wref"]))
            status = jnp.where(done, 1, 0)
            status = jnp.where(unbounded & ~done, 2, status)
            status = jnp.where(~accept & (new["alpha"] < 1e-3), 3, status)
            status = jnp.where((status == 0) & (new["it"] >= MAX_ITERATIONS), 4, status)
            status = jnp.where(first & (~ok | invalid), 5, status)
            new["status"] = status
            return new

        return body

    if phased:
        # Newton steps at the loosened tolerances, then chord steps at the solve's
        c = jax.lax.while_loop(
            lambda c: (c["status"] == 0) & (c["phase"] == 0), iteration(graded, True, False), init
        )
        c = jax.lax.while_loop(lambda c: c["status"] == 0, iteration(fixed(tight), False, True), c)
    else:
        body = iteration(fixed(options.stepsize_controller), True, True)
        c = jax.lax.while_loop(lambda c: c["status"] == 0, body, init)
    y, s = c["final"], c["s_final"]
    weights = multipliers(y, where)
    # the plan's multipliers: a failed search's plan is the unbounded one (its result
    # says why; the report keeps where the search stopped)
    planned = tuple(jnp.where(c["status"] == 1, w, jnp.zeros_like(w)) for w in weights)
    out = Search(
        y=y,
        second_moments=s,
        bounds=b,
        iterations=c["it"],
        newton=c["newton"],
        status=c["status"],
        first_result=c["first_result"],
        residual=c["residual"],
        reference=c["wref"],
        weights=weights,
        moments=multipliers(s, where),
        active=tuple(
            jnp.trace(w) > 0 if sl.matrix else w > 0 for w, sl in zip(weights, where, strict=True)
        ),
        gap=y @ (b - s),
        planned=planned,
        inner=penalised(problem, planned, where) if build_inner else None,
        values=bound_values(problem, where),
        result=result_of(c["status"], s, b, c["first_result"], where),
    )
    raise_inside, messages = checks
    if raise_inside:
        failed = (out.status != 1) & (out.status != 5)
        # a bound named as unmeetable only where its multiplier passed the cap with the
        # bound violated; any other failure is the search's (the last message)
        bad = violated(out.second_moments, out.bounds, where, jnp)
        capped = (out.status == 2) & jnp.any(bad)
        index = jnp.where(capped, jnp.argmax(bad), len(where))
        out = eqx.branched_error_if(out, failed, index, messages)
    return out


def violated(second_moments, bounds, where: tuple, xp=np):
    """Per bound, whether its second moment exceeds it: a scalar above $b (1 + 10^{-8})$,
    a matrix $S$ with $\\lambda_{max}(S - \\Sigma) > 10^{-8} \\|\\Sigma\\|$ ($S \\preceq
    \\Sigma$ is not an entrywise relation).

    **Arguments:**

    - `second_moments`, `bounds`: in the coordinates of $y$ (see the module's docstring).
    - `where`: the bounds' [`Slot`][]s; `xp`: numpy or `jax.numpy`.

    **Returns:**

    A bool array, one per bound.
    """
    out = []
    for sl in where:
        if sl.matrix:
            block = slice(sl.start, sl.start + sl.size)
            S, B = (_as_matrix(v[block], sl.p, xp) for v in (second_moments, bounds))
            top = xp.linalg.eigvalsh(0.5 * (S - B + (S - B).T))[-1]
            out.append(top > 1e-8 * xp.max(xp.abs(xp.linalg.eigvalsh(B))))
        else:
            out.append(second_moments[sl.start] > bounds[sl.start] * (1 + 1e-8))
    return xp.stack(out)


def _as_matrix(v, p: int, xp):
    """[`to_matrix`][] in numpy or `jax.numpy`."""
    if xp is jnp:
        return to_matrix(v, p)
    rows, cols, scale = _triangle(p)
    half = np.zeros((p, p), np.asarray(v).dtype)
    half[rows, cols] = np.asarray(v) / scale
    return half + np.triu(half, 1).T


def result_of(status, second_moments, bounds, first_result: RESULTS, where) -> RESULTS:
    """The search's result code under a transform (eagerly, [`verdict`][] decides a
    failure): successful, the sweep's failure at zero multipliers, `bounds_infeasible`
    (a multiplier past the cap with its bound violated) or `bounds_not_converged`.

    **Arguments:**

    - `status`, `second_moments`, `bounds`, `first_result`: as in [`Search`][].
    - `where`: the bounds' [`Slot`][]s.

    **Returns:**

    The `RESULTS` code.
    """
    capped = (status == 2) & jnp.any(violated(second_moments, bounds, where, jnp))
    failed = RESULTS.where(capped, RESULTS.bounds_infeasible, RESULTS.bounds_not_converged)
    result = RESULTS.where(status == 1, RESULTS.successful, failed)
    return RESULTS.where(status == 5, first_result, result)


def report(
    out: Search, problem: Problem, where: tuple, value: Array, result: RESULTS | None = None
) -> BoundsReport:
    """The [`stochplan_jax.BoundsReport`][] of a search whose plan has the value `value`
    (the dual value); `result`, where given, is the search's code decided after it (by
    its floors, see [`verdict`][]), else the search's own ([`result_of`][])."""
    bounds = tuple(problem.stages[s.k].bounds[s.j] for s in where)
    methods = tuple(
        bound.bound if isinstance(bound, ChanceConstraint) else "second moment" for bound in bounds
    )
    # differentiable where the problem is traced; else as the search's program made them
    # (eager operations on a few scalars cost more than the program's sweep of them)
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(bounds))
    return BoundsReport(
        labels=tuple(f"stages[{s.k}].bounds[{s.j}]" for s in where),
        methods=methods,
        multipliers=out.weights,
        bounds=bound_values(problem, where) if traced else out.values,
        second_moments=out.moments,
        active=out.active,
        dual_value=value,
        gap=out.gap,
        iterations=out.iterations,
        result=out.result if result is None else result,
    )


def price(weights: tuple, problem: Problem, where: tuple) -> Array:
    """$\\sum_k \\langle w_k, b_k \\rangle$: what the dual subtracts from $V(w)$."""
    return sum(jnp.sum(w * b) for w, b in zip(weights, bound_values(problem, where), strict=True))


def failure_messages(problem: Problem, where: tuple) -> tuple[str, ...]:
    """The run-time message of a failed search, per bound (under a transform; eagerly
    [`failure_message`][] gives the numbers too)."""
    per_bound = tuple(
        f"stages[{s.k}].bounds[{s.j}]: the bound cannot be met: its multiplier grew "
        "without bound with the bound still violated (the dual is unbounded). Solve "
        "eagerly (outside jax.jit) for its floor, the smallest second moment any policy "
        "reaches, or pass `throw=False` to get `plan.result` instead of this error."
        for s in where
    )
    search = (
        "The bounds' multiplier search did not converge (it stalled or ran out of "
        f"iterations): {RESULTS[RESULTS.bounds_not_converged]} Solve eagerly (outside "
        "jax.jit) for the numbers, or pass `throw=False` to get `plan.result` instead "
        "of this error."
    )
    return (*per_bound, search)


def failure_message(out: Search, problem: Problem, where: tuple, floors: dict) -> str:
    """The eager error of a failed search: each violated bound named, with the smallest
    second moment any policy reaches (its [`Floor`][]) where that was computed.

    **Arguments:**

    - `out`: the failed [`Search`][]; `problem`, `where`: as for [`search`][].
    - `floors`: `{index in where: Floor or None}` of the violated scalar bounds.

    **Returns:**

    The message: "A bound cannot be met" where a computed floor is above its bound,
    else why the search stopped.
    """
    s_all, b_all = np.asarray(out.second_moments), np.asarray(out.bounds)
    bad = violated(s_all, b_all, where)
    lines, below = [], []  # every violated bound; those below their floors
    for i, sl in enumerate(where):
        k = sl.start
        if not bad[i]:
            continue
        bound = problem.stages[sl.k].bounds[sl.j]
        place = f"stages[{sl.k}].bounds[{sl.j}]"
        if sl.matrix:  # no floor is computed for a matrix bound
            lines.append(f"{place} ({describe(bound, 0.0)}): still violated")
            continue
        b = b_all[k]
        head = f"{place} ({describe(bound, second_moment(bound)[2])}): "
        f = floors.get(i)
        if f is None:
            lines.append(head + f"E|C X(t) - beta|^2 is {s_all[k]:.6g}, above the bound {b:.6g}")
        elif f.settled and f.value > b * (1 + 1e-8):
            below.append(len(lines))
            lines.append(
                head + f"the smallest E|C X(t) - beta|^2 any policy reaches under the mean "
                f"constraints is {f.value:.6g}, above the bound {b:.6g} (the limit of that "
                f"output's weight alone, grown to {f.weight:.3g})"
            )
        elif f.value > b * (1 + 1e-8):
            lines.append(
                head + f"the smallest E|C X(t) - beta|^2 reached is {f.value:.6g}, above the "
                f"bound {b:.6g}, with that output's weight alone grown to {f.weight:.3g} "
                "and still falling: it may be met only with gains beyond what the sweep "
                "resolves"
            )
        else:
            lines.append(
                head + f"alone it can be met (its smallest E|C X(t) - beta|^2 is "
                f"{f.value:.6g}, within the bound {b:.6g}), so the bounds conflict or the "
                "search did not converge"
            )
    if below:  # the bounds at fault alone: the others' state follows from the search
        return (
            "A bound cannot be met: " + "; ".join(lines[i] for i in below) + ". No policy "
            "that meets the mean "
            "constraints reaches it. Raise the bound (or, for a chance constraint, lower "
            "the probability or widen the radius), or relax the constraints. Pass "
            "`throw=False` to get `plan.result` instead of this error."
        )
    why = {
        2: "its multipliers grew without bound",
        3: "its steps stopped improving the dual (the sweep fails at larger multipliers: "
        "the penalty makes it stiff)",
        4: f"it ran out of iterations ({MAX_ITERATIONS})",
    }.get(int(out.status), "it did not converge")
    return (
        f"The bounds' multiplier search stopped after {int(out.iterations)} iterations: "
        f"{why}, its optimality conditions holding to {float(out.residual):.2g}, not "
        f"{_TIGHT_DONE:g}. " + ("; ".join(lines) + ". " if lines else "")
        + f"{RESULTS[RESULTS.bounds_not_converged]} Pass `throw=False` to get `plan.result` "
        "instead of this error."
    )


def floors_of_violated(out: Search, problem: Problem, options, formulation: str, where) -> dict:
    """The [`Floor`][] of each scalar bound that a failed search left violated.

    **Returns:**

    `{index in where: Floor or None}`.
    """
    bad = violated(np.asarray(out.second_moments), np.asarray(out.bounds), where)
    return {
        i: floor(out, problem, options, formulation, where, i)
        for i, sl in enumerate(where)
        if not sl.matrix and bad[i]
    }


def verdict(floors: dict, out: Search, where: tuple) -> RESULTS:
    """A failed search's code from the floors (see [`floors_of_violated`][]):
    `bounds_infeasible` where a computed floor is above its bound, else
    `bounds_not_converged`."""
    b_all = np.asarray(out.bounds)
    below = any(
        f is not None and f.settled and f.value > b_all[where[i].start] * (1 + 1e-8)
        for i, f in floors.items()
    )
    return RESULTS.bounds_infeasible if below else RESULTS.bounds_not_converged


def search_options(options: dict) -> ODEOptions:
    """The search's [`ODEOptions`][] from the solve's: forward-mode differentiation of
    the sweep, no dense output, failures reported (a trial point whose sweep fails is
    a rejected step)."""
    return ODEOptions(
        solver=options["solver"],
        stepsize_controller=options["stepsize_controller"],
        adjoint=dfx.ForwardMode(),
        dt0=options["dt0"],
        max_steps=options["max_steps"],
        dense=False,
        throw=False,
    )


# the weights of the floor's ladder, as powers of ten times the bound's reference weight
# (the weight at which its penalty is as large as the unbounded value)
_FLOOR_DECADES = np.arange(-2.0, 13.0)
# the floor counts as reached where the last decade of weights lowered the second moment
# by at most this fraction (its error is then about a tenth of it)
_FLOOR_SETTLED = 1e-3


class Floor(NamedTuple):
    """The smallest second moment of one scalar bound's output that any policy meeting
    the mean constraints reaches: see [`floor`][]."""

    value: float  # the second moment at the largest weight whose sweep solved
    weight: float  # that weight
    settled: bool  # whether the last decade of weights left it unchanged (a limit)


@filter_jit
def _floor_ladder(
    problem: Problem, options: ODEOptions, formulation: str, where: tuple, index, weights
):
    """$E|C X - \\beta|^2$ of bound `index` under the plan that penalises it alone with
    each of `weights` (the other bounds' weights zero), and whether each sweep solved."""
    problem = jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, problem
    )
    start = where[index].start
    q = sum(s.size for s in where)

    def one(carry, w):
        def value(y):
            inner = penalised(problem, multipliers(y, where), where)
            return sweep_value(inner, options, formulation)

        y = jnp.zeros(q, weights.dtype).at[start].set(w)
        grad, result = jax.jacfwd(value, has_aux=True)(y)
        s = grad[start]
        return carry, (s, (result == RESULTS.successful) & jnp.isfinite(s))

    return jax.lax.scan(one, None, weights)[1]


def floor(out: "Search", problem: Problem, options: ODEOptions, formulation: str, where, index):
    """The smallest $E|C X(t_{k+1}) - \\beta|^2$ of scalar bound `index` that any policy
    meeting the mean constraints reaches: the limit, as its weight $W$ grows, of the second
    moment under the plan that penalises that output alone, $W |C X - \\beta|^2$ beside
    the running cost (no other bound). Every policy's second moment is at least this
    limit, and the plans at large $W$ approach it; a bound below it cannot be met.

    **Arguments:**

    - `out`: the failed [`Search`][] (for the bound's reference weight).
    - `problem`, `options`, `formulation`, `where`: as for [`search`][].
    - `index`: the bound's index in `where`.

    **Returns:**

    A [`Floor`][], or None where no sweep of the ladder solved.
    """
    sl = where[index]
    reference = float(np.asarray(out.reference)[sl.start])
    weights = jnp.asarray(reference * 10.0**_FLOOR_DECADES, problem.x0.dtype)
    s, ok = (
        np.asarray(v) for v in _floor_ladder(problem, options, formulation, where, index, weights)
    )
    solved = np.flatnonzero(ok)
    if solved.size == 0:
        return None
    last = int(solved[-1])
    value = float(s[last])
    settled = last > 0 and bool(ok[last - 1]) and s[last - 1] - value <= _FLOOR_SETTLED * value
    return Floor(value, float(weights[last]), settled)
