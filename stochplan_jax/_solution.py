"""The result of a solve: the plan, its stage solutions and the result codes."""

import operator
from typing import SupportsIndex

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._augmented import coefficients, hat
from ._checks import as_index, checked_value
from ._checks import checked_time as checked_time_in
from ._custom_types import ArrayLike, Scalar, is_concrete, real_array
from ._plan_grid import PlanGrid, StageGrid, plan_grid
from ._problem import Problem


class RESULTS(dfx.RESULTS):
    """Result codes of [`stochplan_jax.solve`][] and [`stochplan_jax.moments`][]."""

    singular_gramian = (
        "The Gramian W(t_k) of a constrained stage is singular: the constrained output "
        "cannot be steered to its waypoint over that stage. Likely causes: the pair "
        "(A, B) is not controllable on the stage, the constraint C has dependent rows, "
        "or the stage is too short to resolve at the chosen tolerances."
    )
    invalid_problem = (
        "The problem's values break a condition its constructors check (finite leaves, "
        "strictly increasing times, penalty weights >= 0, R positive definite and "
        "condition (2.3) without H): values set under jax.jit, jax.grad or jax.vmap, or "
        "with eqx.tree_at, are checked when the problem is solved. Solve with "
        "throw=True for the field and the stage."
    )
    control_weight_indefinite = (
        "The control weight plus the control-noise term, M(P(t)) = R + Lambda(P(t)) with "
        "Lambda_jl = tr(H_j^T P(t) H_l), lost positive definiteness on a stage: the "
        "problem has no regular solution there (an indefinite or singular R that the "
        "control-dependent noise H does not make positive)."
    )
    cost_not_convex = (
        "The running cost breaks condition (2.3) inside a stage: R(t) is not positive "
        "definite, or [[Q, S], [S^T, R]](t) not positive semidefinite, at a time before "
        "the stage's end (where the constructor checked it). Q, S or R depend on time "
        "and lose convexity there; keep R(t) positive definite on the whole stage."
    )
    non_finite = (
        "A value, gain, multiplier or moment came out infinite or NaN although the "
        "problem's values are finite: they are beyond what float64 can carry. Likely "
        "causes: a target (alpha, beta), x0 or weight so large that its square "
        "overflows (above about 1e154), or a coefficient so small that its inverse does. "
        "Scale the problem: choose units that bring the state, the control and the "
        "targets near 1."
    )
    bounds_infeasible = (
        "A second-moment bound or chance constraint cannot be met: eagerly, its floor "
        "(the smallest second moment any policy meeting the mean constraints reaches, "
        "the limit of that output's weight alone) is above it; under a transform, its "
        "multiplier grew without bound while the second moment stayed above it. Solve "
        "eagerly with throw=True for the stage, the bound and the floor."
    )
    bounds_not_converged = (
        "The search for the bounds' multipliers stopped before their optimality "
        "conditions held (its iterations ran out, or its steps stopped improving the "
        "dual). Likely causes: bounds so tight that the multipliers make the sweep stiff; "
        "loose ODE tolerances that blur the second moments."
    )
    stiff = (
        "A stage's equation is too stiff for the solver: when it reached max_steps it "
        "had covered less than a thousandth of the stage, so no feasible number of steps "
        "would finish it. Likely causes: a control weight R tiny against what B does (the "
        "control nearly free), dynamics A or noise far faster than the stage is long, or "
        "a penalty weight far larger than the other costs. Choose units that bring these "
        "near 1, or pass an implicit solver (diffrax.Kvaerno5())."
    )
    max_iterations = (
        "The nonlinear iteration reached max_iterations without converging: the last "
        "step and the waypoint residuals are in the plan's history. Raise "
        "max_iterations, loosen the tolerance, or warm-start from a closer nominal."
    )
    line_search_failed = (
        "The nonlinear iteration found no step that lowers the merit, even with the "
        "feed-forward scaled down and the damping raised: the linearisation does not "
        "describe the model near the nominal (a drift or cost that is not smooth "
        "there), or the iteration has converged as far as the tolerances allow."
    )
    non_finite_drift = (
        "The nonlinear model's drift returned infinity or NaN along a forward pass (the "
        "noise-free closed loop from x0): the drift is not defined, or overflows, at a "
        "state the trajectory reached (a logarithm or square root of a quantity that "
        "went negative, a division by a state that reached zero). Check the drift "
        "there, or warm-start from a nominal that stays where it is defined."
    )


def overflowed(result: RESULTS, y, rate) -> Array:
    """Whether an ODE solve that ended in max_steps ran into an overflow.

    Past a state whose rate is not finite, an adaptive step-size controller rejects
    every step, so diffrax reports `max_steps_reached`: this tells that case (a value
    beyond float64) from a solve that needed more steps.

    **Arguments:**

    - `result`: the solve's result code.
    - `y`: a pytree, the solve's last accepted state (`SaveAt(t1=True)` holds it after a
      failure too).
    - `rate`: a pytree, the vector field at `y`.

    **Returns:**

    A bool array: the solve reached max_steps where `y` or `rate` is not finite.
    """
    leaves = jax.tree_util.tree_leaves((y, rate))
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    return (result == RESULTS.max_steps_reached) & ~finite


# a solve that reached max_steps having covered less than this fraction of its interval
# is stiff: it would need over a thousand times max_steps
_STALLED = 1e-3


def classify_failure(result: RESULTS, y, rate, covered) -> RESULTS:
    """The cause of a solve that ended in max_steps: an overflow ([`overflowed`][],
    `RESULTS.non_finite`), a stiff equation (`RESULTS.stiff`: under a thousandth of the
    interval covered), or too few steps (kept as `max_steps_reached`).

    **Arguments:**

    - `result`: the solve's result code.
    - `y`, `rate`: as in [`overflowed`][].
    - `covered`: the fraction of the solve's interval covered, in [0, 1].

    **Returns:**

    The result code, with max_steps replaced by its cause.
    """
    blown = overflowed(result, y, rate)
    stalled = (result == RESULTS.max_steps_reached) & ~blown & (covered < _STALLED)
    result = RESULTS.where(blown, RESULTS.non_finite, result)
    return RESULTS.where(stalled, RESULTS.stiff, result)


def pack_riccati(Ph, Nh=None, W=None, V=None) -> Float[Array, " size"]:
    """$(\\hat P, \\hat N, W, V)$ as one flat vector (the ODE state of the sweep).

    `V` is the Gramian's scale, see [`StageSolution`][].
    """
    parts = [Ph.ravel()] + ([] if Nh is None else [Nh.ravel(), W.ravel(), V])
    return jnp.concatenate(parts)


def unpack_riccati(y: Float[Array, " size"], n1: int, p: int):
    """Invert [`pack_riccati`][]: `(Phat, Nhat, W, V)`, the last three None if `p = 0`."""
    Ph = y[: n1 * n1].reshape(n1, n1)
    if p == 0:
        return Ph, None, None, None
    a, b = n1 * (n1 + p), n1 * (n1 + p) + p * p
    return Ph, y[n1 * n1 : a].reshape(n1, p), y[a:b].reshape(p, p), y[b:]


class StageSolution(eqx.Module):
    """The backward sweep on one stage $[t_k, t_{k+1}]$.

    **Fields:**

    - `t0`, `t1`: the stage's start and end times.
    - `terminal`: $\\hat P_k(t_{k+1})$, after the jump (next cost-to-go plus penalty).
    - `Phat0`: $\\hat P_k(t_k)$, shape `(n+1, n+1)`.
    - `Nhat0`: $\\hat N_k(t_k)$, `(n+1, p)`, or None without a constraint.
    - `W0`: $W_k(t_k)$, `(p, p)`, or None.
    - `W_scale`: $V_k(t_k) = \\int |N_{:,i}|^2 \\mathrm{tr}(B M^{-1} B^T) dt$, with
      $M = R + \\Lambda(P)$, `(p,)`: an
      upper bound of $W_{ii}$ reached when $N_{:,i}$ lies in the range of $B$; the
      Gramian is singular when $D W D$, $D = \\mathrm{diag}(V)^{-1/2}$, is. Or None.
    - `Jhat`: at a segment start, the cost-to-go matrix,
      $J_k(x) = \\hat x^T \\hat J_k \\hat x$; None inside a segment.
    - `multiplier_map`: at the start of a constrained segment,
      $\\Lambda_k = W_k(t_k)^{-1} \\hat N_k(t_k)^T$, so that
      $\\lambda = \\Lambda_k \\hat x(t_k)$; otherwise None.
    - `riccati`: the diffrax solution of $(\\hat P, \\hat N, W)$ with dense output, or None
      if solved with `dense=False`. Its time is the stage's normalised time
      $s = (t - t_k) / (t_{k+1} - t_k)$; the methods below take $t$.
    - `result`: a [`stochplan_jax.RESULTS`][] code for this stage.
    - `num_steps`: the number of accepted ODE steps.
    - `segment_start`: whether a multiplier is computed at $t_k$: true for the first
      stage and for every stage that follows a constrained waypoint. A stage that
      follows an unconstrained boundary continues the previous stage's multiplier, and
      its $\\hat N$, $W$ continue the previous stage's too.
    - `row_scale`: the powers of two $D$, `(p,)`, that bring each row of the constraints'
      $C$ to a norm in $[1, 2)$, or None. The sweep integrates $\\hat N D$, $D W D$ and
      $D^2 V$, so that its tolerances see a constraint of any scale alike (the
      constraint $E\\{D C X\\} = D \\alpha$ is the same one); the fields above, and
      `riccati` as the methods below read it, are the unscaled ones.
    - `grid`: with `solve(problem, ts=...)`, the stage's values and gains at every time
      of `ts` clipped into the stage (a [`stochplan_jax.StageGrid`][], see `_plan_grid.py`); else
      None. [`stochplan_jax.Plan.on_grid`][] reads each time from its own stage.
    """

    # `n1` is n + 1, the size of the augmented state (x, 1). It is a dimension name of
    # its own: jaxtyping evaluates a symbolic "n+1" only once `n` is bound by an earlier
    # argument or field, and none binds it here.
    t0: Scalar
    t1: Scalar
    terminal: Float[Array, "n1 n1"]
    Phat0: Float[Array, "n1 n1"]
    Nhat0: Float[Array, "n1 p"] | None
    W0: Float[Array, "p p"] | None
    W_scale: Float[Array, " p"] | None
    Jhat: Float[Array, "n1 n1"] | None
    multiplier_map: Float[Array, "p n1"] | None
    riccati: dfx.Solution | None
    result: RESULTS
    num_steps: Int[Array, ""]
    segment_start: bool = eqx.field(static=True)
    row_scale: Float[Array, " p"] | None = None
    grid: StageGrid | None = None

    def _dense(self, t: ArrayLike):
        """`(Phat, Nhat, W, V)` at the absolute time `t`, unchecked (see [`_dense_at`][])."""
        return self._dense_at(jnp.asarray(t) - self.t0)

    def _dense_at(self, offset: ArrayLike):
        """`(Phat, Nhat, W, V)` at `offset` $= t - t_k$ into the stage, unchecked: for the
        library's own traced callers, whose programs carry no run-time check (the public
        methods check `t`).

        The library's programs carry a time within a stage as this offset, never as
        $t_k + \\tau$: at a large $t_k$ (a Unix-time origin, say) the sum keeps only a
        few digits of $\\tau$, and reading it back as $(t - t_k)/L$ would quantise the
        stage's time.
        """
        check_dense(self)
        p = 0 if self.Nhat0 is None else self.Nhat0.shape[1]
        s = jnp.asarray(offset) / (self.t1 - self.t0)  # the sweep's normalised time
        values = unpack_riccati(self.riccati.evaluate(s), self.Phat0.shape[0], p)
        return unscaled(values, self.row_scale)

    def _at(self, t: ArrayLike):
        """[`_dense`][] at a time checked to lie in the stage."""
        check_dense(self)  # first: a plan without a dense solution says so, whatever `t`
        return self._dense(checked_time(t, self.t0, self.t1, "the stage"))

    def Phat(self, t: ArrayLike) -> Float[Array, "n1 n1"]:
        """$\\hat P_k(t) = [[P, p], [p^T, \\rho]]$ at time `t` in the stage."""
        return self._at(t)[0]

    def Nhat(self, t: ArrayLike) -> Float[Array, "n1 p"] | None:
        """$\\hat N_k(t) = [N; m^T]$ at time `t`, or None without a constraint."""
        return None if self.Nhat0 is None else self._at(t)[1]

    def W(self, t: ArrayLike) -> Float[Array, "p p"] | None:
        """The Gramian $W_k(t)$, or None without a constraint."""
        return None if self.W0 is None else self._at(t)[2]

    def P(self, t: ArrayLike) -> Float[Array, "n n"]:
        """The Riccati solution $P_k(t)$ of (2.6)."""
        return self.Phat(t)[:-1, :-1]

    def p(self, t: ArrayLike) -> Float[Array, " n"]:
        """The linear term $p_k(t)$ of (2.6)."""
        return self.Phat(t)[:-1, -1]

    def rho(self, t: ArrayLike) -> Scalar:
        """The constant term $\\rho_k(t)$ of (2.6)."""
        return self.Phat(t)[-1, -1]

    def N(self, t: ArrayLike) -> Float[Array, "n p"] | None:
        """The closed-loop adjoint $N_k(t)$ of (2.6), or None."""
        Nh = self.Nhat(t)
        return None if Nh is None else Nh[:-1]

    def m(self, t: ArrayLike) -> Float[Array, " p"] | None:
        """The term $m_k(t)$ of (2.6), or None."""
        Nh = self.Nhat(t)
        return None if Nh is None else Nh[-1]


def unscaled(values: tuple, D: Float[Array, " p"] | None) -> tuple:
    """`(Phat, Nhat, W, V)` of the sweep's scaled rows (see `StageSolution.row_scale`)
    as those of the constraints given: $\\hat N D^{-1}$, $D^{-1} W D^{-1}$, $D^{-2} V$
    (exact: `D` holds powers of two)."""
    Ph, Nh, W, V = values
    if Nh is None or D is None:
        return values
    # one factor at a time: D_i D_j alone may overflow where W / (D_i D_j) does not
    return Ph, Nh / D[None, :], W / D[:, None] / D[None, :], V / D / D


def stage_gains(sol: StageSolution, c, offset: ArrayLike):
    """The gains $(K, L)$ of [`Plan.gains`][] from a stage solution and its coefficients,
    at `offset` $= t - t_k$ into the stage (`c`: the coefficients at $t$)."""
    Ph, Nh, _, _ = sol._dense_at(offset)  # unchecked: the callers check `t`, or trace it
    ito = c.ito_terms(Ph[:-1, :-1])
    _, K = c.feedback_gain(Ph, ito)
    L = None if Nh is None else c.multiplier_gain(Nh, ito)[1]
    return K, L


def checked_time(t: ArrayLike, t0, t1, where: str) -> Scalar:
    """`t` as a scalar time in `[t0, t1]`, or an error naming `t`.

    A concrete `t` is checked now (a `ValueError`); a traced one (under `jax.jit`,
    `jax.vmap` or `jax.grad`) at run time, with `eqx.error_if`, so a time outside the
    interval, or NaN, raises instead of extrapolating the dense solution.

    **Arguments:**

    - `t`: the time given.
    - `t0`, `t1`: the interval's ends.
    - `where`: the interval's name in the message, e.g. `"stage 1"`.

    **Returns:**

    `t` as a floating scalar array.
    """
    t = real_array(t, "t")
    if t.shape != ():
        raise ValueError(
            f"`t` must be a scalar time; got shape {t.shape} (evaluate a grid with `jax.vmap`)."
        )
    return checked_time_in(t, t0, t1, where)


def checked_vector(x: ArrayLike, size: int, name: str, what: str) -> Float[Array, " size"]:
    """`x` as a finite real vector of shape `(size,)`, or an error naming `name`.

    **Arguments:**

    - `x`: the vector given.
    - `size`: its length.
    - `name`, `what`: its name and what it is, for the message (`"x"`, `"a state"`).

    **Returns:**

    `x` as a JAX array; a traced `x` is checked for finiteness at run time
    (`eqx.error_if`).
    """
    x = real_array(x, name)
    if x.shape != (size,):
        raise ValueError(f"`{name}` must be {what} of shape ({size},); got {x.shape}.")
    return checked_value(x, lambda xp, v: ~xp.isfinite(v), f"`{name}` must be finite")


class BoundsReport(eqx.Module):
    """What [`stochplan_jax.solve`][] found for a problem's bounds: `plan.bounds`.

    The entries follow the bounds in the order of the stages, then of each stage's
    `bounds` (`labels` names them, e.g. `"stages[1].bounds[0]"`). A scalar bound has a
    scalar multiplier $w \\ge 0$ and second moment $E|C X - \\beta|^2$; a matrix bound a
    `(p, p)` multiplier $W \\succeq 0$ and the matrix $E\\{(CX - \\beta)(CX - \\beta)^T\\}$.

    **Fields:**

    - `labels`: each bound's place, `"stages[k].bounds[j]"`.
    - `methods`: `"second moment"`, or the chance constraint's `"markov"`, `"cantelli"`
      or `"gaussian"` (an approximation, not a guarantee).
    - `multipliers`: $w^*$ (or $W^*$) per bound.
    - `bounds`: the second-moment bound $b$ (or $\\Sigma$) each stands for.
    - `second_moments`: $E|C X - \\beta|^2$ (or the matrix) under the plan's policy.
    - `active`: whether the bound holds with equality (its multiplier is positive).
    - `dual_value`: $g(w^*) = V(w^*) - \\sum_k \\langle w_k^*, b_k \\rangle$, which is
      `plan.value`.
    - `gap`: the policy's expected cost minus `dual_value`,
      $\\sum_k \\langle w_k^*, b_k - E|\\cdot|^2 \\rangle$ (complementary slackness: zero
      to the tolerances at an optimum).
    - `iterations`: the multiplier search's Newton iterations (each one sweep with its
      first and second derivatives in the multipliers).
    - `result`: `RESULTS.successful`, or why the search failed
      (`RESULTS.bounds_infeasible`, `RESULTS.bounds_not_converged`).
    """

    labels: tuple[str, ...] = eqx.field(static=True)
    methods: tuple[str, ...] = eqx.field(static=True)
    multipliers: tuple[Float[Array, "..."], ...]
    bounds: tuple[Float[Array, "..."], ...]
    second_moments: tuple[Float[Array, "..."], ...]
    active: tuple[Bool[Array, ""], ...]
    dual_value: Scalar
    gap: Scalar
    iterations: Int[Array, ""]
    result: RESULTS

    def slackness(self) -> tuple[Float[Array, ""], ...]:
        """Each bound's complementary slackness $\\langle w_k, E|\\cdot|^2 - b_k\\rangle$.

        **Returns:**

        A scalar per bound: zero at an optimum (up to the tolerances).
        """
        return tuple(
            jnp.sum(w * (s - b))
            for w, s, b in zip(self.multipliers, self.second_moments, self.bounds, strict=True)
        )


class Plan(eqx.Module):
    """The optimal stagewise plan returned by [`stochplan_jax.solve`][].

    **Fields:**

    - `problem`: the [`stochplan_jax.Problem`][] solved.
    - `stages`: a tuple of [`stochplan_jax.StageSolution`][], one per stage.
    - `value`: $J_0(x_0)$, the optimal expected cost.
    - `result`: `RESULTS.successful`, or the code of the first failure in the backward
      sweep, i.e. of the latest failing stage (earlier stages then inherit non-finite
      values); `stages[k].result` has each stage's own code.
    - `formulation`: `"stagewise"`: each waypoint constraint holds conditionally on the
      state at the previous constrained waypoint (the paper's dynamic programme), or
      `"precommitted"`: each holds for the unconditional mean from $(t_0, x_0)$, with all
      multipliers fixed at $t_0$ (only stage 0 starts a segment; stage $k$ holds the first
      $p_k$ entries of $\\lambda$).
    - `ts`: the times given as `solve(problem, ts=...)`, at which every stage saved its
      values and gains (see [`stochplan_jax.Plan.on_grid`][]), or None.
    - `bounds`: for a problem with second-moment bounds or chance constraints, the
      [`stochplan_jax.BoundsReport`][] of their multipliers; None without bounds, and
      for a problem refused with `throw=False` (`RESULTS.invalid_problem`) before any
      search. The
      stage solutions are then those of the problem with the multiplier penalties
      added, so the policy (and `cost_to_go`, which includes those penalties) is the
      penalised one, and `value` is the dual value
      $V(w^*) - \\sum_k \\langle w_k^*, b_k \\rangle$: the policy's expected cost
      (what [`stochplan_jax.moments`][] gives) minus `bounds.gap`.
    """

    problem: Problem
    stages: tuple[StageSolution, ...]
    value: Scalar
    result: RESULTS
    formulation: str = eqx.field(static=True, default="stagewise")
    ts: Float[Array, " T"] | None = None
    bounds: BoundsReport | None = None

    def on_grid(self) -> PlanGrid:
        """The plan at the times given as `solve(problem, ts=...)`: $\\hat P$, $\\hat N$,
        $W$ and the gains $K$, $L$ of $u = -K \\hat x - L \\lambda$ at each time, read
        from the stage that holds it ($t_k \\le t < t_{k+1}$; the last stage holds
        $t_N$). The sweep saved them as it passed those times, so this works for a plan
        solved with `dense=False` (no dense solution held, under `jax.jit` too).

        **Returns:**

        A [`stochplan_jax.PlanGrid`][].
        """
        if self.ts is None:
            raise ValueError(
                "This plan was solved without a grid: call `solve(problem, ts=times)` to "
                "save its values and gains at `times` (or evaluate `plan.gains(k, t)` of a "
                "dense plan)."
            )
        return plan_grid(self.stages, self.ts)

    def _stage(self, k: SupportsIndex) -> StageSolution:
        index = as_index(k)
        if index is None or not 0 <= index < len(self.stages):
            raise ValueError(f"`k` must be a stage index in 0..{len(self.stages) - 1}; got {k!r}.")
        return self.stages[index]

    def _state(self, x: ArrayLike, name: str = "x") -> Float[Array, " n"]:
        return checked_vector(x, self.problem.n, name, "a state")

    def _multiplier_arg(self, sol: StageSolution, k: SupportsIndex, lam) -> Float[Array, " p"]:
        if lam is None:
            raise ValueError(
                f"stage {k} works towards a constraint: pass the held multiplier `lam` "
                "(from `plan.multiplier` at the segment's start)."
            )
        return checked_vector(lam, sol.W0.shape[0], "lam", f"the multiplier on stage {k}")

    def cost_to_go(self, k: SupportsIndex, x: ArrayLike, lam: ArrayLike | None = None) -> Scalar:
        """$J_k$: the optimal expected cost from state `x` at $t_k$ onward.

        At a segment start (see `StageSolution.segment_start`) this is
        $J_k(x) = \\hat x^T \\hat J_k \\hat x$. Inside a constrained segment the cost
        also depends on the held multiplier: $\\hat x^T \\hat P \\hat x + \\lambda^T W \\lambda$
        (the Lagrangian term drops out of the expected cost).

        **Arguments:**

        - `k`: the stage index, `0 <= k < N`.
        - `x`: the state at $t_k$, shape `(n,)`.
        - `lam`: the held multiplier, needed inside a constrained segment only.

        **Returns:**

        The scalar expected cost-to-go.
        """
        sol = self._stage(k)
        xh = hat(self._state(x))
        if self.formulation == "precommitted" and not sol.segment_start:
            raise ValueError(
                f"a precommitted plan has a cost-to-go from t0 only (stage 0); got stage {k}. "
                "Its multipliers are fixed at t0 for the mean from (t0, x0), so the "
                "problem from a later (t_k, x) is a different one: solve it afresh."
            )
        if sol.segment_start:
            return xh @ sol.Jhat @ xh
        value = xh @ sol.Phat0 @ xh
        if sol.W0 is not None:
            lam = self._multiplier_arg(sol, k, lam)
            value = value + lam @ sol.W0 @ lam
        return value

    def multiplier(self, k: SupportsIndex, x: ArrayLike) -> Float[Array, " p"] | None:
        """$\\lambda = W_k(t_k)^{-1} \\hat N_k(t_k)^T \\hat x(t_k)$ from the realised state.

        **Arguments:**

        - `k`: the index of a stage that starts a segment (`stages[k].segment_start`).
        - `x`: the realised state $X(t_k)$, shape `(n,)`.

        **Returns:**

        The multiplier, shape `(p,)`, held until the next constrained waypoint; None if
        no constraint follows before the next re-planning point.
        """
        sol = self._stage(k)
        if self.formulation == "precommitted" and not sol.segment_start:
            raise ValueError(
                f"a precommitted plan computes its multiplier at t0 only (stage 0); got "
                f"stage {k}. Stage {k} holds the first p_k entries of "
                "`plan.multiplier(0, x0)`."
            )
        if not sol.segment_start:
            raise ValueError(
                f"stage {k} follows a boundary without a constraint: it keeps the "
                "multiplier computed at the previous constrained waypoint."
            )
        Lam = sol.multiplier_map
        return None if Lam is None else Lam @ hat(self._state(x))

    def gains(
        self, k: SupportsIndex, t: ArrayLike
    ) -> tuple[Float[Array, "m n1"], Float[Array, "m p"] | None]:
        """The feedback gains at time `t` of stage `k`: $u = -K \\hat x - L \\lambda_k$.

        **Returns:**

        `(K, L)` with $K = M^{-1}(\\hat B^T \\hat P + \\hat S^T + \\hat\\Gamma^T)$ and
        $L = M^{-1} \\hat B^T \\hat N$ (None without a constraint), where
        $M = R + \\Lambda(P)$ and $\\hat\\Gamma$ come from the control-dependent noise
        `H` ($M = R$ and $\\hat\\Gamma = 0$ without it; see `docs/problem.md`).
        """
        sol = self._stage(k)
        t = checked_time(t, sol.t0, sol.t1, f"stage {k}")
        c = coefficients(self.problem.stages[operator.index(k)], t)
        return stage_gains(sol, c, t - sol.t0)

    def control(
        self, k: SupportsIndex, t: ArrayLike, x: ArrayLike, lam: ArrayLike | None = None
    ) -> Float[Array, " m"]:
        """The optimal control $u(t, x, \\lambda_k)$ on stage `k`.

        **Arguments:**

        - `k`: the stage index.
        - `t`: a time in $[t_k, t_{k+1}]$.
        - `x`: the current state, `(n,)`.
        - `lam`: the held multiplier from [`stochplan_jax.Plan.multiplier`][] (required
          when a constraint lies ahead in the segment).

        **Returns:**

        The control, shape `(m,)`.
        """
        K, L = self.gains(k, t)
        u = -K @ hat(self._state(x))
        if L is not None:
            u = u - L @ self._multiplier_arg(self._stage(k), k, lam)
        return u


def check_plan(plan: Plan, what: str, throw: bool = True) -> Plan:
    """Refuse a plan that did not solve, before its policy is used.

    A plan solved with `throw=False` may carry a failure in `plan.result` (a singular
    Gramian, a failed ODE solve). With concrete values this raises a `ValueError` now;
    under `jax.jit`, `jax.vmap` or `jax.grad` the check is threaded onto the plan's
    leaves with `plan.result.error_if`, so it raises when the computation runs instead of
    being skipped.

    **Arguments:**

    - `plan`: the [`stochplan_jax.Plan`][].
    - `what`: what the caller cannot do with a failed plan, completing "`plan` did not
      solve, so ...", e.g. `"its policy has no moments"`.
    - `throw`: False to let a failed plan through, for a caller that reports
      `plan.result` as its own result code (so that under `jax.vmap` one failed
      element does not raise for the batch); only the type is checked then.

    **Returns:**

    `plan`, unchanged; use the returned plan, so that a traced check is not dropped.
    """
    if not isinstance(plan, Plan):
        raise ValueError(
            f"`plan` must be a Plan from `sp.solve(problem)`; got {type(plan).__name__}."
            + (" Solve the problem first." if isinstance(plan, Problem) else "")
        )
    if not throw:
        return plan
    failed = plan.result != RESULTS.successful
    if is_concrete(failed):
        if bool(failed):
            raise ValueError(f"`plan` did not solve, so {what}: {RESULTS[plan.result]}")
        return plan
    return plan.result.error_if(plan, failed)


def check_dense(solution: "Plan | StageSolution") -> None:
    """Refuse a plan (or stage solution) solved with `dense=False` where `P(t)` is needed.

    **Arguments:**

    - `solution`: a [`stochplan_jax.Plan`][] or one of its stage solutions.
    """
    stages = solution.stages if isinstance(solution, Plan) else (solution,)
    if any(sol.riccati is None for sol in stages):
        raise ValueError(
            "This plan has no dense solution: call `solve(problem, dense=True)` "
            "(the default) to evaluate P(t), N(t), W(t), the policy or the moments."
        )
