"""The iteration: iterative stochastic LQ with hard mean waypoints (notes §10), and
the [`stochplan_jax.NonlinearPlan`][] it returns."""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._checks import check_finite, check_type, checked_count, flag, is_nonnegative_real
from .._custom_types import ArrayLike, Scalar, as_float_array
from .._dense_buffer import FIRST_LENGTH, GROWTH, traced_buffer
from .._errors import SolveError
from .._jit import filter_jit
from .._ode_options import ODEOptions, solve_arguments
from .._solution import RESULTS, Plan
from .._sweep import check_formulation, solve
from ._linearise import NOISE, Linearised, deviation_problem, noise_terms, refreshed
from ._merit import merit
from ._model import NonlinearProblem
from ._nominal import Nominal, forward, knots


class History(eqx.Module):
    """What each iteration did; entry 0 is the first nominal.

    **Fields:**

    - `value`: the merit of each accepted nominal: the expected cost of the linearised
      model around it under its plan's feedback (no feed-forward), plus an exact
      penalty on its waypoint residuals.
    - `residual`: the largest waypoint residual $|C_k \\bar x(t_k) - \\alpha_k|$ of the
      nominal.
    - `step`: the largest change of the nominal control at a knot.
    - `scale`: the feed-forward's scale $\\epsilon$ the line search accepted.
    - `damping`: the Levenberg–Marquardt damping $\\mu$ on $R$.
    """

    value: Float[Array, " I"]
    residual: Float[Array, " I"]
    step: Float[Array, " I"]
    scale: Float[Array, " I"]
    damping: Float[Array, " I"]

    def __str__(self) -> str:
        rows = ["iteration  value                  residual   step       scale  damping"]
        columns = [np.asarray(getattr(self, f)) for f in _FIELDS]
        for i, (value, residual, step, scale, damping) in enumerate(zip(*columns, strict=True)):
            rows.append(
                f"{i:9d}  {value:21.14e}  {residual:9.2e}  {step:9.2e}  {scale:5.3f}  "
                f"{damping:7.1e}"
            )
        return "\n".join(rows)


_FIELDS = ("value", "residual", "step", "scale", "damping")


class NonlinearPlan(eqx.Module):
    """The converged plan of a [`stochplan_jax.NonlinearProblem`][].

    The control is $u = \\bar u(t) + v(t, X - \\bar x(t))$, with $v$ the deviation
    plan's affine policy around the nominal (its multiplier held from each segment
    start, as in the linear library).

    **Fields:**

    - `problem`: the problem solved.
    - `nominal`: the converged [`stochplan_jax.Nominal`][] trajectory (noise-free, on
      the waypoints).
    - `deviation`: the deviation problem's [`stochplan_jax.Plan`][] around it (its
      `problem` is the deviation problem); None where the first forward pass failed
      (`result` says why, and `value` is NaN).
    - `value`: its value: the expected cost of the linearised model under the plan's
      policy.
    - `iterations`: the iterations taken.
    - `result`: `RESULTS.successful`, `max_iterations`, `line_search_failed`, or a
      failure of a sweep or a forward pass (`non_finite_drift`, `singular_gramian`, ...).
    - `history`: a [`stochplan_jax.History`][] (print it for a table).
    - `formulation`: `"stagewise"` or `"precommitted"`.
    - `shift`: per stage, the shift of its constraint's target that the nominal was
      aimed at ($C_k \\bar x(t_k) = \\alpha_k + $ `shift[k]`; None where the stage has
      no constraint or no shift): see [`stochplan_jax.correct_mean`][]. `problem` keeps
      the targets $\\alpha_k$ themselves.
    - `options`: the ODE options of its sweeps and forward passes.
    """

    problem: NonlinearProblem
    nominal: Nominal
    deviation: Plan | None
    value: Scalar
    iterations: int = eqx.field(static=True)
    result: RESULTS
    history: History
    formulation: str = eqx.field(static=True)
    shift: tuple[Float[Array, " p"] | None, ...]
    options: ODEOptions = eqx.field(static=True)

    def multiplier(self, k: int, x: ArrayLike):
        """The multiplier held from the start of stage `k` (a segment start), from the
        realised state `x` there."""
        xbar = self.nominal.state(self.problem, k)(self.nominal.times(self.problem, k)[0])
        return self.deviation.multiplier(k, as_float_array(x, "x") - xbar)

    def control(self, k: int, t: ArrayLike, x: ArrayLike, lam: ArrayLike | None = None):
        """The control $u(t, x, \\lambda_k)$ on stage `k`.

        **Arguments:**

        - `k`: the stage index.
        - `t`: a time in the stage.
        - `x`: the state, `(n,)`.
        - `lam`: the held multiplier ([`stochplan_jax.NonlinearPlan.multiplier`][] at
          the segment's start), where a constraint lies ahead.

        **Returns:**

        The control, `(m,)`.
        """
        xbar = self.nominal.state(self.problem, k)(t)
        ubar = self.nominal.control(self.problem, k)(t)
        return ubar + self.deviation.control(k, t, as_float_array(x, "x") - xbar, lam)


def _residual(problem: NonlinearProblem, nominal: Nominal) -> Array:
    res = [jnp.zeros(())]
    for k, stage in enumerate(problem.stages):
        if stage.constraint is not None:
            c = stage.constraint
            res.append(jnp.max(jnp.abs(c.C @ nominal.xs[k, -1] - c.alpha)))
    return jnp.max(jnp.stack(res))


def solve_nonlinear(
    problem: NonlinearProblem,
    *,
    knots_per_stage: int = 33,
    nominal: Nominal | ArrayLike | None = None,
    shift: tuple | list | None = None,
    formulation: str = "stagewise",
    max_iterations: int = 50,
    tolerance: float = 1e-8,
    damping: float = 0.0,
    solver: dfx.AbstractSolver = ODEOptions.solver,
    stepsize_controller: dfx.AbstractStepSizeController = ODEOptions.stepsize_controller,
    dt0: float | None = ODEOptions.dt0,
    max_steps: int | None = ODEOptions.max_steps,
    throw: bool = ODEOptions.throw,
) -> NonlinearPlan:
    """Plan for a nonlinear SDE by successive linearisation (iterative stochastic LQ
    with hard mean waypoints, notes §10).

    Each iteration solves the deviation problem around the nominal
    ([`stochplan_jax.solve`][] on a linear problem whose coefficients are the model's
    derivatives at the knots), then runs the forward pass: the noise-free nonlinear
    closed loop under that plan's policy, its feed-forward scaled by $\\epsilon$. The
    merit of a nominal is the expected cost of the linearised model around it under its
    own plan's feedback (without the feed-forward), plus an exact penalty on its
    waypoint residuals; a step is accepted when the merit falls below the largest of
    the last five accepted merits by at least 1e-4 $\\epsilon$ times the fall the model
    predicts (a non-monotone Armijo rule). Otherwise $\\epsilon$ is
    halved, and after twelve halvings the damping $\\mu$ on $Q$ and $R$ is raised
    tenfold (Levenberg–Marquardt), lowered again after each accepted step. The
    iteration has converged when the nominal control changes by at most `tolerance`
    (relative to its size) at every knot and the waypoint residuals of the nominal are
    below `tolerance` (relative to the targets). The iteration is Gauss–Newton (iLQG:
    the dynamics' second derivatives are left out of the model), so it converges
    linearly: on the unicycle of `tests/test_nonlinear.py` the step falls by about 0.6
    per iteration, 39 iterations to 1e-8.

    The nominal is noise-free: it sits on the waypoints, and the nonlinear SDE's mean
    differs from it at second order in the noise (notes §10).

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `knots_per_stage`: the knots on each stage (at least 3) at which the nominal and
      the deviation problem's coefficients are sampled.
    - `nominal`: a warm start: a [`stochplan_jax.Nominal`][] (e.g. `plan.nominal` of a nearby
      problem, with the same knots), or the nominal control at the knots, shape
      `(N, K, m)`; default zero control. The first nominal state is the open loop of
      that control from $x_0$.
    - `shift`: per stage, a shift of its constraint's target, `(p_k,)` or None: the
      nominal is aimed at $\\alpha_k + $ `shift[k]` instead of $\\alpha_k$ (what
      [`stochplan_jax.correct_mean`][] sets, so that the nonlinear SDE's *mean* meets
      $\\alpha_k$). Default: no shift.
    - `formulation`: `"stagewise"` or `"precommitted"`, as for `solve`.
    - `max_iterations`: the most iterations. 0: none: the plan of the deviation
      problem around the first nominal itself (e.g. the linearisation at a steady state
      as a [`stochplan_jax.NonlinearPlan`][], to simulate on the nonlinear SDE beside
      the iterated plan), with `result` successful.
    - `tolerance`: the convergence tolerance (see above).
    - `damping`: the initial damping $\\mu \\ge 0$.
    - `solver`, `stepsize_controller`, `dt0`, `max_steps`: the ODE options of every
      sweep and forward pass, as for `solve`.
    - `throw`: raise a failure (a `SolveError` naming its cause); with False it is
      reported in `plan.result`.

    **Returns:**

    A [`stochplan_jax.NonlinearPlan`][].
    """
    check_type(
        problem,
        NonlinearProblem,
        "problem",
        "a stochplan_jax.NonlinearProblem",
        " (a linear Problem is solved by `solve`)",
    )
    check_formulation(formulation)
    shift = checked_shift(problem, shift)
    original, problem = problem, aimed(problem, shift)
    count = checked_count(knots_per_stage, "knots_per_stage", minimum=3)
    iterations = checked_count(max_iterations, "max_iterations", minimum=0)
    throw = flag(throw, "throw")
    for name, value in (("tolerance", tolerance), ("damping", damping)):
        if not is_nonnegative_real(value) or (name == "tolerance" and not value > 0):
            raise ValueError(
                f"`{name}` must be a finite real number "
                + ("> 0" if name == "tolerance" else ">= 0")
                + f"; got {value!r}."
            )
    options = ODEOptions(
        solver=solver,
        stepsize_controller=stepsize_controller,
        dt0=dt0,
        max_steps=max_steps,
        throw=False,
    )
    # the sweeps' options are the forward passes' (a failure is a result code: the
    # line search reads it)
    sweep = solve_arguments(options, formulation=formulation)
    # what the plan records of how it was solved (its last fields, in order)
    settings = (formulation, shift, options)
    dtype = problem.x0.dtype
    nominal = _first_nominal(problem, nominal, count, dtype)
    nominal, code = forward(problem, nominal, None, None, jnp.asarray(1.0, dtype), options)
    _raise_if(code, "the first nominal's forward pass (the open loop of its control)", throw)
    if code != RESULTS.successful:  # no deviation problem around a failed trajectory
        nan = jnp.full((1,), jnp.nan, dtype)
        history = History(nan, nan, nan, nan, nan)
        value = jnp.asarray(jnp.nan, dtype)
        return NonlinearPlan(original, nominal, None, value, 0, code, history, *settings)
    mu = float(damping)
    buffer = _Buffer(max_steps)
    deviation, plan, parts = _deviation(problem, nominal, mu, sweep, options, buffer)
    _raise_if(plan.result, "the deviation problem around the first nominal", throw)
    weight = _penalty_weight(plan, problem.x0.shape[0], 0.0)
    phi = _phi(parts, weight)
    rows = [(phi, _residual(problem, nominal), jnp.inf, 1.0, mu)]
    parts_seen = [parts]
    result = plan.result
    done = 0
    while result == RESULTS.successful and done < iterations:
        done += 1
        # the fall the model promises for the full step (the exact penalty's weight
        # raised until it is positive where the residuals are not zero)
        predicted = float(phi - plan.value)
        residual = float(rows[-1][1])
        if predicted <= 0 and residual > 0:
            weight = weight + 2 * (-predicted + 1e-8 * (1 + abs(float(phi)))) / residual
            phi = _phi(parts, weight)
            predicted = float(phi - plan.value)
        accepted = None
        eps = 1.0
        for _ in range(_HALVINGS):
            trial = _trial(problem, nominal, deviation, plan, eps, mu, sweep, options, buffer)
            if trial is not None:
                new, trial_deviation, trial_plan, trial_parts, change, new_residual = trial
                phi_new = _phi(trial_parts, weight)
                slack = 1e-12 * (1 + abs(float(phi)))
                # non-monotone (Grippo, Lampariello and Lucidi): against the largest
                # merit of the last few accepted nominals, so that rounding in the
                # merit near the fixed point does not stall the iteration
                reference = max([float(phi), *(_phi(p, weight) for p in parts_seen[-_MEMORY:])])
                armijo = phi_new <= reference - _ARMIJO * eps * max(predicted, 0.0) + slack
                # near the fixed point with noise the merit is not quite what the
                # iteration lowers (the fixed point is stationary up to O(sigma^2),
                # notes §10): a step that contracts, and does not raise the residuals,
                # is taken as the fixed-point iteration's
                contracts = change <= _CONTRACTION * float(rows[-1][2]) and new_residual <= max(
                    residual, tolerance * _target_scale(problem)
                )
                if armijo or contracts:
                    accepted = new, trial_deviation, trial_plan, trial_parts, change, new_residual
                    break
            eps /= 2
        if accepted is None:
            if mu >= _MAX_DAMPING:
                result = RESULTS.line_search_failed
                break
            mu = max(10 * mu, _MIN_DAMPING)
            deviation, plan, parts = _deviation(
                problem, nominal, mu, sweep, options, buffer, deviation
            )
            result = plan.result
            phi = _phi(parts, weight)
            continue
        nominal, deviation, plan, parts, step, residual = accepted
        parts_seen.append(parts)
        phi = _phi(parts, weight)
        rows.append((phi, residual, step, eps, mu))
        weight = _penalty_weight(plan, problem.x0.shape[0], weight)
        size = 1 + float(jnp.max(jnp.abs(nominal.us)))
        if step <= tolerance * size and residual <= tolerance * _target_scale(problem):
            break
        if mu > 0:
            mu = 0.0 if mu <= _MIN_DAMPING else mu / 10
            deviation, plan, parts = _deviation(
                problem, nominal, mu, sweep, options, buffer, deviation
            )
            result = plan.result
        phi = _phi(parts, weight)  # the penalty's weight may have risen
    else:
        if result == RESULTS.successful and iterations > 0:
            result = RESULTS.max_iterations
    if result == RESULTS.successful and mu > 0:  # the value without the damping
        final = _deviation(problem, nominal, 0.0, sweep, options, buffer, deviation)
        if final[1].result == RESULTS.successful:
            deviation, plan, _ = final
    _raise_if(result, "the nonlinear iteration", throw)
    history = History(*(jnp.asarray([float(r[i]) for r in rows]) for i in range(5)))
    return NonlinearPlan(original, nominal, plan, plan.value, done, result, history, *settings)


def checked_shift(problem: NonlinearProblem, shift) -> tuple:
    """`shift` as one entry per stage, each None or a finite `(p_k,)` array on a
    constrained stage, or an error naming the stage.

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `shift`: the `shift` argument of `solve_nonlinear` (None: no shift).

    **Returns:**

    The shifts, a tuple of one entry per stage.
    """
    N = len(problem.stages)
    if shift is None:
        return (None,) * N
    if not isinstance(shift, (tuple, list)) or len(shift) != N:
        raise ValueError(
            f"`shift` must list one entry per stage ({N}), each None or a target shift; "
            f"got {type(shift).__name__}"
            + (f" of length {len(shift)}." if isinstance(shift, (tuple, list)) else ".")
        )
    out = []
    for k, (stage, entry) in enumerate(zip(problem.stages, shift, strict=True)):
        if entry is None:
            out.append(None)
            continue
        if stage.constraint is None:
            raise ValueError(
                f"`shift[{k}]` must be None: stage {k} has no constraint whose target it "
                "would shift."
            )
        value = as_float_array(entry, f"shift[{k}]").astype(problem.x0.dtype)
        p = stage.constraint.alpha.shape
        if value.shape != p:
            raise ValueError(
                f"`shift[{k}]` must have the shape of stage {k}'s target, {p}; got {value.shape}."
            )
        check_finite(value, f"shift[{k}]")
        out.append(value)
    return tuple(out)


def aimed(problem: NonlinearProblem, shift: tuple) -> NonlinearProblem:
    """The problem whose constraints' targets are $\\alpha_k + $ `shift[k]`.

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `shift`: the checked shifts ([`checked_shift`][]).

    **Returns:**

    The problem with shifted targets (itself where no stage is shifted).
    """
    stages = list(problem.stages)
    for k, entry in enumerate(shift):
        if entry is not None:
            alpha = stages[k].constraint.alpha + entry
            stages[k] = eqx.tree_at(lambda s: s.constraint.alpha, stages[k], alpha)
    return eqx.tree_at(lambda p: p.stages, problem, tuple(stages))


# the line search: halvings of the feed-forward's scale, the fraction of the predicted
# fall the merit must achieve (Armijo), and the Levenberg–Marquardt damping's range
_HALVINGS = 12
_MEMORY = 5
_ARMIJO = 1e-4
_MIN_DAMPING = 1e-6
_MAX_DAMPING = 1e8
# a step is a contraction when the control changes by at most this fraction of the
# previous step's change
_CONTRACTION = 0.95


def _target_scale(problem: NonlinearProblem) -> float:
    """1 + the largest target's magnitude: the scale of the residuals' tolerance."""
    return 1 + max(
        [float(jnp.max(jnp.abs(s.constraint.alpha))) for s in problem.stages if s.constraint]
        or [0.0]
    )


def _phi(parts, weight: float) -> float:
    """The merit from its parts `(expected cost, residual)` and the penalty's weight."""
    return float(parts[0]) + weight * float(parts[1])


def _penalty_weight(plan: Plan, n: int, weight: float) -> float:
    """The exact penalty's weight: at least four times the largest multiplier of the
    deviation plan at the nominal (each segment's $\\Lambda_k \\hat e_{n+1}$), and
    never lowered."""
    held = [
        float(jnp.max(jnp.abs(sol.multiplier_map[:, n])))
        for sol in plan.stages
        if sol.segment_start and sol.multiplier_map is not None
    ]
    return max([weight, *(4 * h for h in held)])


def _first_nominal(problem, nominal, count: int, dtype) -> Nominal:
    N, n, m = len(problem.stages), problem.x0.shape[0], problem.m
    if isinstance(nominal, Nominal):
        if nominal.us.shape != (N, nominal.s.shape[0], m):
            raise ValueError(
                f"`nominal` must hold the control of {N} stages of m = {m} controls; got "
                f"its `us` of shape {nominal.us.shape}."
            )
        return nominal
    s = knots(count, dtype)
    if nominal is None:
        us = jnp.zeros((N, count, m), dtype)
    else:
        us = as_float_array(nominal, "nominal").astype(dtype)
        if us.shape != (N, count, m):
            raise ValueError(
                f"`nominal` must be the control at the knots, shape ({N}, {count}, {m}) "
                f"(stages, knots_per_stage, m); got {us.shape}."
            )
    zeros = jnp.zeros((N, count, n), dtype)  # the first forward pass makes them
    return Nominal(s, zeros, us, zeros)


@filter_jit
def _linearised(problem, nominal, template, mu, sweep: dict, options, length: int):
    """The deviation problem around `nominal` (made from `template`, [`refreshed`][]),
    its plan and its merit, as one program: the first nominal's, each line-search
    trial's and each change of the damping's (one program for all, so that the sweep
    and the merit are compiled once). The plan's dense buffers hold `length` steps per
    stage ([`traced_buffer`][]).

    **Returns:**

    `(deviation, plan, merit_parts, residual)`: the last the nominal's largest waypoint
    residual.
    """
    deviation = refreshed(template, problem, nominal, mu)
    with traced_buffer(length):
        plan = solve(deviation, **sweep)
    parts = merit(problem, nominal, deviation, plan, options)
    return deviation, plan, parts, _residual(problem, nominal)


class _Buffer:
    """The dense buffer's length of the iteration's sweeps, in steps per stage: short
    (a deviation problem's stage takes a few dozen steps), grown fourfold, up to
    `max_steps`, where a sweep fills it (its plan's result `max_steps_reached`), and
    kept for the rest of the iteration."""

    def __init__(self, max_steps: int | None):
        self.max_steps = max_steps
        self.length = FIRST_LENGTH if max_steps is None else min(FIRST_LENGTH, max_steps)

    def grows(self, plan: Plan) -> bool:
        """Whether `plan` filled the buffer and a longer one may hold it (then it is
        grown: solve again)."""
        full = plan.result == RESULTS.max_steps_reached
        if not full or self.max_steps is None or self.length >= self.max_steps:
            return False
        self.length = min(GROWTH * self.length, self.max_steps)
        return True


def _deviation(problem, nominal, mu: float, sweep, options, buffer: _Buffer, template=None):
    """The deviation problem around `nominal` with the damping `mu`, its plan and its
    merit ([`_linearised`][]); the deviation problem made from `template`, one around
    an earlier nominal, where it carries the noise terms the nominal needs, else built
    and checked ([`deviation_problem`][]).

    **Returns:**

    `(deviation, plan, merit_parts)`.
    """
    if template is None or not _has_noise_terms(template, problem, nominal):
        template = deviation_problem(problem, nominal, mu)
    mu_ = jnp.asarray(mu, problem.x0.dtype)
    while True:
        deviation, plan, parts, _ = _linearised(
            problem, nominal, template, mu_, sweep, options, buffer.length
        )
        if not buffer.grows(plan):
            return deviation, plan, parts


def _has_noise_terms(deviation, problem, nominal) -> bool:
    """Whether `deviation` carries every noise term the deviation problem around
    `nominal` needs (one that it carries and the nominal does not need costs time, not
    accuracy)."""
    for k, stage in enumerate(deviation.stages):
        missing = [name for name in NOISE if not isinstance(getattr(stage, name), Linearised)]
        if problem.stages[k].diffusion is None or not missing:
            continue
        if any(name in missing for name in noise_terms(problem, nominal, k)):
            return False
    return True


def _trial(problem, nominal, deviation, plan, eps: float, mu: float, sweep, options, buffer):
    """One trial of the line search: the forward pass with the feed-forward scaled by
    `eps`, then the deviation problem around the new nominal, its plan and its merit
    ([`_linearised`][], from `deviation` where it carries the noise terms the new
    nominal needs). None where the forward pass or the sweep failed.

    **Returns:**

    `(nominal, deviation, plan, merit_parts, change, residual)`, the last two floats:
    the largest change of the control, and the new nominal's largest residual.
    """
    dtype = problem.x0.dtype
    new, code = forward(problem, nominal, deviation, plan, jnp.asarray(eps, dtype), options)
    if code != RESULTS.successful:
        return None
    template = deviation if _has_noise_terms(deviation, problem, new) else None
    mu_ = jnp.asarray(mu, dtype)
    if template is None:
        template = deviation_problem(problem, new, mu)
    while True:
        trial, trial_plan, parts, residual = _linearised(
            problem, new, template, mu_, sweep, options, buffer.length
        )
        if not buffer.grows(trial_plan):
            break
    if trial_plan.result != RESULTS.successful:
        return None
    change = float(jnp.max(jnp.abs(new.us - nominal.us)))
    return new, trial, trial_plan, parts, change, float(residual)


def _raise_if(code, what: str, throw: bool) -> None:
    if throw and code != RESULTS.successful:
        raise SolveError(f"{what} failed: {RESULTS[code]} Pass `throw=False` to get `plan.result`.")
