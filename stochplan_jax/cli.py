"""The `stochplan` command line: `demo` (the main job), `solve`, `compare` and `route`."""

import argparse
import decimal
import functools
import math
import os
import re
import signal
import sys
import textwrap

import numpy as np

# Nothing here imports JAX at import time: `stochplan --help` answers at once, and each
# command imports the numerical modules when its work starts.

# `--method NAME`: the command line maps names to the library's method objects
METHODS = ("exact", "brute", "dp", "beam")
# the most sequences `--method brute` solves without `--force`: `Brute().max_sequences`
# (`_routes/_search.py`), named here so that `--help` needs no JAX
BRUTE_SEQUENCES = 10**6
# the library's `FORMULATIONS` (`_sweep.py`), named here so that parsing needs no JAX
FORMULATIONS = ("stagewise", "precommitted")
# `EulerMaruyama`'s `NORMALS` (`_monte_carlo/_engine/euler.py`), named here for the same reason
NORMALS = ("float32", "float64")
# the Monte Carlo step of every command that simulates (`solve --paths`, `route --paths`).
# Euler-Maruyama's weak bias is about proportional to it: at 1e-3 the robot's estimates
# at 1e4 paths are within 3 standard errors of the exact moments, at 1e-2 a waypoint mean
# is 4.4 off (docs/monte-carlo.md); each run checks this and names a smaller step if not
DT = 1e-3
# the defaults of `--knots` and `--max-iterations`: `solve_nonlinear`'s
# `knots_per_stage` and `max_iterations` (`_nonlinear/_iteration.py`)
KNOTS, MAX_ITERATIONS = 33, 50
# `stochplan demo --help`: what each example is (`demo.DEMOS` holds the same names)
DEMOS = {
    "robot": "the mobile robot of the paper's Sec. 4: a planar double integrator with "
    "velocity noise, steered through two waypoints in a corridor (4 states, 2 controls)",
    "gates": "the mobile robot through a gate at each waypoint: a Markov chance constraint "
    "P(|(x, y) - c| < r) >= 0.9 at t = 3 and 6, solved precommitted; the multipliers, the "
    "second moments against their bounds, and the Monte Carlo probability of each gate",
    "investment": "the home investment of the paper's Sec. 3: principal P and home value "
    "V with one shared market noise; the cash value V - P meets targets at 10, 20, 30 years",
    "chemostat": "a chemostat (our model, named in the paper's Sec. 1): biomass and "
    "substrate steered by the dilution rate, the biomass lowered by 1 g/L at 12 h and "
    "returned at 24 h; then, on the nonlinear Monod model by Monte Carlo, the linearised "
    "plan against the nonlinear one before and after correct_mean (--nonlinear-paths)",
    "portfolio": "the mean-variance portfolio of Zhou & Li (2000) in a 3-stock market: "
    "control-dependent noise, the efficient frontier against its closed form, the "
    "probability of reaching the target, and the plan with the shortfall constraint "
    "P(x(3) <= 0.9) <= 5% (Cantelli) beside the frontier",
    "unicycle": "a unicycle with slip proportional to its speed (ours, nonlinear): "
    "solve_nonlinear through three position waypoints, its mean put on them by "
    "correct_mean, both plans simulated on the nonlinear SDE (no exact moments)",
}


def _fmt(x) -> str:
    if x is None:
        return "-"
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    return "[" + ", ".join("-" if np.isnan(v) else f"{v:.6g}" for v in arr) + "]"


_READINGS = {
    "stagewise": "each waypoint constraint holds given the state at the previous waypoint",
    "precommitted": "each waypoint constraint holds for the mean from (t0, x0)",
}


def _named(x, names) -> str:
    """A vector with its components named (`x=-1, vx=0`), or plain without names."""
    if names is None or x is None:
        return _fmt(x)
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    return "[" + ", ".join(f"{n}={v:.6g}" for n, v in zip(names, arr, strict=True)) + "]"


def summary(result: dict, problem) -> str:
    """A short human-readable summary of a result dict from `result_dict`.

    The state vectors are printed with the result's `state_names`, when it has them.
    """
    s0 = problem.stages[0]
    names = result.get("state_names")
    lines = [
        f"problem      {result['name']}  (n={problem.n}, m={s0.m}, d={s0.d}, "
        f"{len(problem.stages)} stage{'s' if len(problem.stages) > 1 else ''})",
        f"formulation  {result['formulation']} ({_READINGS[result['formulation']]})",
        f"value        J_0(x0) = {result['value']:.10g}",
        f"expected     cost of the policy (exact moments) = {result['expected_cost']:.10g}"
        f"  (relative difference {result['relative_identity_error']:.1e})",
    ]
    lines += _control_lines(result.get("controls"), result.get("control_names"))
    lines += _bound_lines(result.get("bounds"))
    for k, st in enumerate(result["stages"]):
        var = st["output_variance"]
        std = None if var is None else np.sqrt(np.clip(np.diag(np.asarray(var)), 0, None))
        lines += [
            "",
            f"stage {k + 1}, ending at t = {st['t']:.6g}",
            f"  E{{X(t)}}               {_named(st['mean'], names)}",
            f"  constraint residual    {_fmt(st['constraint_residual'])}",
            f"  constrained output std {_fmt(std)}",
            f"  expected running cost  {st['running_cost']:.6g}   penalty {st['penalty_cost']:.6g}",
        ]
    return "\n".join(lines)


def _bound_lines(bounds: dict | None, width: int = 13) -> list[str]:
    """The summary's lines on the bounds and chance constraints, from a `bounds_dict`
    (its first line's label `width` characters wide, as the summary's others)."""
    if bounds is None:
        return []
    lines = [
        f"{'bounds':<{width}}{len(bounds['entries'])}, met by multipliers found in "
        f"{bounds['iterations']} Newton iterations (dual value {bounds['dual_value']:.10g}, "
        f"gap {bounds['gap']:.2g})",
    ]
    for entry in bounds["entries"]:
        state = "active" if entry["active"] else "inactive"
        lines.append(
            f"  {entry['where']} ({entry['method']}: {entry['guarantee']}): E|C X - beta|^2 "
            f"= {_fmt(entry['second_moment'])}, bound {_fmt(entry['bound'])}, multiplier "
            f"{_fmt(entry['multiplier'])} ({state})"
        )
    return lines


def _control_lines(controls: dict | None, names) -> list[str]:
    """The summary's lines on the controls, from a `controls_dict`."""
    if controls is None:
        return []
    lines = [
        f"control      u(t0, x0) = {_named(controls['u_t0'], names)}  (the plan's control "
        "at the start)",
        f"  largest |E{{u(t)}}| per component (the mean control, from the exact moments on "
        f"{controls['points_per_stage']} times per stage):",
    ]
    width = max(len(n) for n in names) if names else 0
    for j, big in enumerate(controls["largest_mean"]):
        label = names[j] if names else f"u_{j + 1}"
        lines.append(f"    {label:<{max(width, 3)}}  {big['value']:.6g} at t = {big['t']:.6g}")
    return lines


# the mean control is evaluated on this many times per stage, both ends included
CONTROL_POINTS = 41


def control_grid(problem) -> tuple[np.ndarray, np.ndarray]:
    """`CONTROL_POINTS` times on each stage, from its start to its end, and their stages."""
    ts, stage_of, start = [], [], float(problem.t0)
    for k, stage in enumerate(problem.stages):
        ts.append(np.linspace(start, float(stage.t1), CONTROL_POINTS))
        stage_of.append(np.full(CONTROL_POINTS, k))
        start = float(stage.t1)
    return np.concatenate(ts), np.concatenate(stage_of)


def _mean_controls(plan, mean, groups):
    """$u(t_0, x_0)$ and, per stage, $E\\{u(t)\\}$ at the times `groups[k][0]`.

    The policy is affine in the state and the held multiplier, so its mean is the
    control at the mean state $E\\{X(t)\\}$ (`groups[k][1]`) and the mean multiplier,
    which is the multiplier of the mean state at the segment's start (held as the
    engine holds it: the first $p_k$ entries on a stage inside a segment).
    """
    import jax

    problem, lam, u0, out = plan.problem, None, None, []
    for k, (sol, (t, x)) in enumerate(zip(plan.stages, groups, strict=True)):
        p = 0 if sol.W0 is None else sol.W0.shape[0]
        if sol.segment_start:
            lam = plan.multiplier(k, mean[k])
        held = None if lam is None or p == 0 else lam[:p]
        lam = held if not sol.segment_start else lam
        if k == 0:  # E{X(t0)} = x0: the control at the start itself
            u0 = plan.control(0, problem.t0, problem.x0, held)
        out.append(jax.vmap(lambda t, x, k=k, held=held: plan.control(k, t, x, held))(t, x))
    return u0, tuple(out)


@functools.cache
def _jitted_mean_controls():
    import equinox as eqx

    return eqx.filter_jit(_mean_controls)


def controls_dict(plan, mom, stage_of: np.ndarray) -> dict:
    """The `"controls"` block of the result JSON: $u(t_0, x_0)$ and the mean control.

    **Arguments:**

    - `plan`: the [`stochplan_jax.Plan`][].
    - `mom`: its [`stochplan_jax.Moments`][] on the grid of `control_grid`.
    - `stage_of`: the stage of each time of that grid.

    **Returns:**

    `{"u_t0", "points_per_stage", "mean": {"t", "stage", "u"}, "largest_mean"}`, the
    last one entry `{"t", "value"}` per control component: where $|E\\{u_j(t)\\}|$ is
    largest on the grid (at a waypoint the control may jump: both sides are on it).
    """
    ts, ts_mean = np.asarray(mom.ts), np.asarray(mom.ts_mean)
    groups = tuple((ts[stage_of == k], ts_mean[stage_of == k]) for k in range(len(plan.stages)))
    u0, per_stage = _jitted_mean_controls()(plan, mom.mean, groups)
    u = np.concatenate([np.asarray(v) for v in per_stage])
    where = np.argmax(np.abs(u), axis=0)
    return {
        "u_t0": np.asarray(u0).tolist(),
        "points_per_stage": CONTROL_POINTS,
        "mean": {"t": ts.tolist(), "stage": stage_of.tolist(), "u": u.tolist()},
        "largest_mean": [{"t": float(ts[i]), "value": float(u[i, j])} for j, i in enumerate(where)],
    }


def _se(x) -> str:
    return "n/a" if x is None else f"{x:.2g}"


def monte_carlo_summary(mc: dict, result: dict) -> str:
    """The Monte Carlo lines of the summary, against the exact moments in `result`."""
    z = mc.get("cost_z")
    names = result.get("state_names")
    lines = [
        "",
        _monte_carlo_header(mc),
        f"  cost         {mc['cost_mean']:.6g} +- {_se(mc['cost_stderr'])} "
        f"(exact {result['expected_cost']:.6g}" + (f", z = {z:+.2f})" if z is not None else ")"),
        "  (z: Monte Carlo minus exact, in standard errors; includes the O(dt) bias of the steps)"
        if "null_values" not in mc
        else f"  (no standard errors or z: {mc['null_values']})",
    ]
    for k, (st, ex) in enumerate(zip(mc["stages"], result["stages"], strict=True)):
        se = st["mean_stderr"]
        if se is None:
            zs = None
        else:
            se = np.asarray(se, dtype=float)
            ok = np.isfinite(se) & (se > 0)
            diff = np.asarray(st["mean"]) - np.asarray(ex["mean"])
            zs = np.where(ok, diff / np.where(ok, se, 1.0), np.nan)
        lines.append(
            f"  stage {k + 1}      E{{X}} {_named(st['mean'], names)}  z {_fmt(zs)}  "
            f"({st['steps']} steps of {st['step_size']:.3g})"
        )
    promised = {e["where"]: e for e in (result.get("bounds") or {}).get("entries", [])}
    for entry in mc.get("chance", []):
        bound = promised.get(entry["where"], {})
        one_sided = bound.get("method") == "cantelli"
        event = "C X > beta - radius" if one_sided else "|C X - beta| < radius"
        lines.append(
            f"  {entry['where']}  P({event}) {entry['probability']:.4f} +- "
            f"{_se(entry['stderr'])} (promised >= {bound.get('probability', float('nan')):g}, "
            f"{bound.get('method', '?')})"
        )
    lines += check_lines(mc.get("check"))
    return "\n".join(lines)


def _monte_carlo_header(mc: dict) -> str:
    """The first line of a Monte Carlo summary: the paths, engine, step and seed."""
    return (
        f"Monte Carlo  {mc['paths']} paths, {mc['engine']}, dt = {mc['dt']:g}, seed {mc['seed']}"
        + (", antithetic" if mc["antithetic"] else "")
        + (
            f"  (resumed {mc['resumed_chunks']} of {mc['chunks']} chunks)"
            if mc["resumed_chunks"]
            else ""
        )
    )


def check_lines(check: dict | None) -> list[str]:
    """The verdict of a Monte Carlo check (`_monte_carlo._check.check_dict`), wrapped.

    A flagged difference is printed as a warning, after a blank line.
    """
    if check is None:
        return []
    if not check["flagged"]:
        return textwrap.wrap(
            check["message"], 88, initial_indent="  check        ", subsequent_indent=" " * 15
        )
    return ["", *textwrap.wrap("warning: " + check["message"], 88, subsequent_indent="  ")]


def _solve_command(args) -> int:

    from ._io import monte_carlo_dict, result_dict
    from ._moments import moments
    from ._monte_carlo._check import check_dict, check_monte_carlo
    from ._problem import Problem
    from ._sweep import solve

    # -- everything that can be refused is refused before the solve
    _check_outputs(args)
    if args.antithetic and args.paths is None:
        raise ValueError("`--antithetic` pairs Monte Carlo paths: give `--paths` too.")
    if args.paths is None:
        # without --paths these were ignored without a word, even --dt -3
        for dest, flag in _MONTE_CARLO_OPTIONS.items():
            if getattr(args, dest) != _SOLVE_DEFAULTS[dest]:
                raise ValueError(
                    f"`{flag}` sets the Monte Carlo run, which `--paths` starts: give "
                    f"`--paths` too, or leave `{flag}` out."
                )
    name, problem, labels = _problem_arg(args.file)
    if not isinstance(problem, Problem):  # a model file's NonlinearProblem
        return _solve_nonlinear_command(name, problem, args)
    _refuse_nonlinear_options(args)
    if args.paths is not None:
        _plan_monte_carlo(problem, args)
    _check_plan_memory(problem, args.formulation, args.max_steps)
    # -- the work
    plan = solve(problem, formulation=args.formulation, max_steps=args.max_steps)
    mom = moments(plan, max_steps=args.max_steps)
    result = result_dict(name, plan, mom, labels)
    # the mean control needs the mean state on a grid: a second propagation (on a grid
    # its rounding differs, so the moments reported at the waypoints stay the plain ones)
    ts, stage_of = control_grid(problem)
    on_grid = moments(plan, ts, max_steps=args.max_steps)
    result["controls"] = controls_dict(plan, on_grid, stage_of)
    _say(summary(result, problem))
    if args.paths is not None:
        mc = _simulated(plan, args)
        result["monte_carlo"] = monte_carlo_dict(mc, args.seed, args.dt, exact=mom)
        result["monte_carlo"]["check"] = check_dict(check_monte_carlo(mc, mom, warn=False))
        _say(monte_carlo_summary(result["monte_carlo"], result))
    _write(result, args)
    return 0


def _refuse_nonlinear_options(args) -> None:
    """Refuse the options of a nonlinear model on a linear problem."""
    for dest, flag in _NONLINEAR_OPTIONS.items():
        if getattr(args, dest) not in (None, False):
            raise ValueError(
                f"`{flag}` applies to a nonlinear model (a model file `FILE.py:NAME` whose "
                "NAME is a NonlinearProblem); the problem given is linear: leave "
                f"`{flag}` out."
            )


def _solve_nonlinear_command(name: str, problem, args) -> int:
    """`stochplan solve model.py:NAME` for a NonlinearProblem: the iteration, its
    history, and with `--paths` the Monte Carlo of the nonlinear SDE itself."""
    import jax

    from ._monte_carlo._engine.euler import EulerMaruyama
    from ._monte_carlo._mean import correct_mean
    from ._monte_carlo._nonlinear import simulated_plan
    from ._nonlinear._iteration import solve_nonlinear

    if args.paths is not None:  # what needs no plan, refused before the solve
        _check_step_and_pairs(args)
    iterations = MAX_ITERATIONS if args.max_iterations is None else args.max_iterations
    # -- the work
    plan = solve_nonlinear(
        problem,
        knots_per_stage=KNOTS if args.knots is None else args.knots,
        formulation=args.formulation,
        max_iterations=iterations,
        max_steps=args.max_steps,
        throw=False,  # the history is printed first, then the failure in the CLI's words
    )
    result = nonlinear_result_dict(name, plan)
    _say(nonlinear_summary(result, plan))
    _raise_unless_converged(plan, iterations)
    if args.paths is None:
        _write(result, args)
        return 0
    _plan_monte_carlo(simulated_plan(plan).problem, args)
    key = jax.random.key(args.seed)
    engine = EulerMaruyama(normals=args.normals)
    if args.correct_mean:
        # paths independent of the Monte Carlo below, which then checks the correction
        correction = correct_mean(
            plan,
            jax.random.fold_in(key, 1),
            n_paths=args.paths,
            dt=args.dt,
            engine=engine,
            chunk=args.chunk,
            options={"max_iterations": iterations, "max_steps": args.max_steps, "throw": False},
        )
        result["mean_correction"] = correction_dict(correction, args)
        _say(correction_summary(result["mean_correction"]))
        _raise_unless_converged(correction.plan, iterations, "`--correct-mean`: a re-solve")
        plan = correction.plan
    mc = _simulated(plan, args)
    result["monte_carlo"] = nonlinear_monte_carlo_dict(mc, plan, args)
    _say(nonlinear_monte_carlo_summary(result["monte_carlo"], float(plan.value)))
    _write(result, args)
    return 0


def _check_step_and_pairs(args) -> None:
    """The checks of `--dt` and `--antithetic` that need no plan (the rest, by
    `_plan_monte_carlo`, need the simulated plan's stages)."""
    from ._monte_carlo._checks import check_dt

    try:
        check_dt(args.dt)
    except ValueError as e:
        raise ValueError(_flag_names(str(e))) from None
    if args.antithetic and args.paths % 2:
        raise ValueError(f"`--paths` must be even with `--antithetic`; got {args.paths}.")


def _raise_unless_converged(plan, iterations: int, what: str = "the nonlinear iteration") -> None:
    """A plan that did not converge, in the command line's words (after its history)."""
    from ._solution import RESULTS

    if plan.result == RESULTS.successful:
        return
    if plan.result == RESULTS.max_iterations:
        raise ValueError(
            f"{what} reached `--max-iterations` {iterations} without converging (the last "
            "steps and residuals are in the history above); pass a larger "
            "`--max-iterations`."
        )
    raise ValueError(f"{what} failed after {plan.iterations} iterations: {RESULTS[plan.result]}")


def _result_name(code) -> str:
    """A `RESULTS` item's name (`"successful"`, `"max_iterations"`)."""
    from ._solution import RESULTS

    # equinox keeps an enumeration's items by name in `_name_to_item`
    return next(k for k, item in RESULTS._name_to_item.items() if bool(item == code))


def _plan_dict(plan) -> dict:
    """A nonlinear plan's part of the result JSON (see `nonlinear_result_dict`)."""
    problem, nominal = plan.problem, plan.nominal
    history = {f: np.asarray(getattr(plan.history, f)).tolist() for f in _HISTORY}
    history["step"][0] = None  # the first nominal: no step made it (the table's inf)
    stages = []
    for k, stage in enumerate(problem.stages):
        x = np.asarray(nominal.xs[k, -1])
        entry = {"t": float(stage.t1), "nominal_state": x.tolist()}
        if stage.constraint is not None:
            C, alpha = np.asarray(stage.constraint.C), np.asarray(stage.constraint.alpha)
            entry["target"] = alpha.tolist()
            entry["nominal_residual"] = (C @ x - alpha).tolist()
        stages.append(entry)
    return {
        "formulation": plan.formulation,
        "value": float(plan.value),
        "iterations": plan.iterations,
        "result": _result_name(plan.result),
        "history": history,
        "shift": [None if v is None else np.asarray(v).tolist() for v in plan.shift],
        "nominal": {
            "knots_per_stage": int(nominal.s.shape[0]),
            "t": [np.asarray(nominal.times(problem, k)).tolist() for k in range(len(stages))],
            "x": np.asarray(nominal.xs).tolist(),
            "u": np.asarray(nominal.us).tolist(),
        },
        "stages": stages,
    }


# the columns of `History`
_HISTORY = ("value", "residual", "step", "scale", "damping")


def nonlinear_result_dict(name: str, plan) -> dict:
    """The result JSON of `stochplan solve model.py:NAME` for a nonlinear model.

    **Arguments:**

    - `name`: the problem's name (the argument `model.py:NAME`).
    - `plan`: a [`stochplan_jax.NonlinearPlan`][].

    **Returns:**

    A JSON-serialisable dict: `"kind": "nonlinear"`, the formulation, the value (the
    expected cost of the model linearised around the nominal, under the plan), the
    iterations, `"result"` (a `RESULTS` name), `t0`, `x0`, `"controls"` ($u(t_0, x_0)$),
    `"history"` (the arrays of [`stochplan_jax.History`][], `step` null at entry 0),
    `"shift"` (per stage, the shift of the target the nominal was aimed at, or null),
    `"nominal"` (the knots' times `t` per stage, the state `x` and the control `u` at
    them, `(N, K, n)` and `(N, K, m)`) and `"stages"` (each stage's end time, nominal
    state there and, with a constraint, its target and the nominal's residual).
    """
    problem = plan.problem
    out = {
        "name": name,
        "kind": "nonlinear",
        "t0": float(problem.t0),
        "x0": np.asarray(problem.x0).tolist(),
        **_plan_dict(plan),
    }
    out["controls"] = None if np.isnan(out["value"]) else {"u_t0": _nonlinear_u0(plan)}
    return out


def _nonlinear_u0(plan) -> list:
    """$u(t_0, x_0)$: the nominal control plus the deviation policy's, with the
    multiplier held from $t_0$ (its first $p_0$ entries, as the engines hold it)."""
    problem = plan.problem
    sol = plan.deviation.stages[0]
    lam = plan.multiplier(0, problem.x0)
    p = 0 if sol.W0 is None else sol.W0.shape[0]
    held = None if lam is None or p == 0 else lam[:p]
    return np.asarray(plan.control(0, problem.t0, problem.x0, held)).tolist()


def nonlinear_summary(result: dict, plan) -> str:
    """A short human-readable summary of a `nonlinear_result_dict`: the value, the
    iterations, the history table (`str(plan.history)`) and the nominal at each
    waypoint."""
    problem = plan.problem
    stages = len(problem.stages)
    lines = [
        f"problem      {result['name']}  (nonlinear model, n={problem.x0.shape[0]}, "
        f"m={problem.m}, d={problem.d}, {stages} stage{'s' if stages > 1 else ''})",
        f"formulation  {result['formulation']} ({_READINGS[result['formulation']]})",
        f"value        J_0(x0) = {result['value']:.10g}  (the expected cost of the model "
        "linearised around the nominal, under the plan)",
        f"iterations   {result['iterations']}, {result['result']}",
    ]
    if result["controls"] is not None:
        lines.append(
            f"control      u(t0, x0) = {_fmt(result['controls']['u_t0'])}  (the plan's "
            "control at the start)"
        )
    lines += ["", "iteration history (value: the merit of each nominal; entry 0: the first)"]
    lines += [f"  {row}" for row in str(plan.history).splitlines()]
    lines += _largest_nominal_control(result["nominal"])
    for k, st in enumerate(result["stages"]):
        lines += ["", f"stage {k + 1}, ending at t = {st['t']:.6g}"]
        lines.append(f"  nominal x(t)           {_fmt(st['nominal_state'])}")
        if "target" in st:
            lines.append(
                f"  nominal residual       {_fmt(st['nominal_residual'])}  (C x - alpha of "
                "the noise-free nominal; the SDE's mean misses at second order in the noise)"
            )
    return "\n".join(lines)


def _largest_nominal_control(nominal: dict) -> list[str]:
    """Where the nominal control is largest, per component, on the knots."""
    u = np.asarray(nominal["u"], dtype=float)
    t = np.asarray(nominal["t"], dtype=float)
    flat_u, flat_t = u.reshape(-1, u.shape[-1]), t.reshape(-1)
    lines = ["", "largest |u(t)| of the nominal per component, on its knots:"]
    for j in range(u.shape[-1]):
        i = int(np.argmax(np.abs(flat_u[:, j])))
        lines.append(f"  u_{j + 1}  {flat_u[i, j]:.6g} at t = {flat_t[i]:.6g}")
    return lines


def correction_dict(correction, args) -> dict:
    """The `"mean_correction"` block: each round's misses of the mean on the nonlinear
    SDE and the corrected plan (`_plan_dict`)."""
    rounds = [
        {
            "miss": [np.asarray(m).tolist() for m in miss],
            "stderr": [np.asarray(e).tolist() for e in se],
        }
        for miss, se in zip(correction.miss, correction.stderr, strict=True)
    ]
    return {
        "paths": args.paths,
        "dt": args.dt,
        "key": f"jax.random.fold_in(jax.random.key({args.seed}), 1)",
        "tolerance_stderr": 0.5,  # `correct_mean`'s default
        "stages": list(correction.stages),
        "rounds": rounds,
        "converged": correction.converged,
        "plan": _plan_dict(correction.plan),
    }


def correction_summary(block: dict) -> str:
    """The lines of `--correct-mean`: the misses before and after, per round."""
    lines = [
        "",
        f"mean correction  the targets shifted until the nonlinear SDE's mean meets them: "
        f"{block['paths']} paths per round, dt = {block['dt']:g}, on paths independent of "
        "any Monte Carlo below",
    ]
    last = len(block["rounds"]) - 1
    for i, r in enumerate(block["rounds"]):
        label = " (before)" if i == 0 else " (after)" if i == last else ""
        cells = []
        for k, miss, se in zip(block["stages"], r["miss"], r["stderr"], strict=True):
            z = [m / s if s else math.nan for m, s in zip(miss, se, strict=True)]
            cells.append(f"stage {k + 1} miss {_fmt(miss)} ({_fmt(z)} SE)")
        lines.append(f"  round {i}{label:<9} " + "; ".join(cells))
    plan = block["plan"]
    verdict = (
        f"every miss within {block['tolerance_stderr']:g} standard errors"
        if block["converged"]
        else f"warning: not every miss is within {block['tolerance_stderr']:g} standard errors"
    )
    shift = "; ".join(
        f"stage {k + 1} {_fmt(v)}" for k, v in enumerate(plan["shift"]) if v is not None
    )
    lines += [
        f"  {verdict} after {last} re-solve{'s' if last != 1 else ''}",
        f"  corrected plan: value {plan['value']:.10g}, {plan['iterations']} iterations, "
        f"target shift {shift or 'none'}",
    ]
    return "\n".join(lines)


def nonlinear_monte_carlo_dict(mc, plan, args) -> dict:
    """The `"monte_carlo"` block of a nonlinear plan: `monte_carlo_dict` without exact
    moments, each constrained stage's output mean, its standard error and target."""
    from ._io import monte_carlo_dict

    out = monte_carlo_dict(mc, args.seed, args.dt)
    out["plan"] = "corrected (--correct-mean)" if args.correct_mean else "solved"
    spread = "null_values" not in out
    for k, (entry, stage) in enumerate(zip(out["stages"], plan.problem.stages, strict=True)):
        if stage.constraint is not None:
            entry["target"] = np.asarray(stage.constraint.alpha).tolist()
            entry["output_mean"] = np.asarray(mc.output_mean[k]).tolist()
            se = np.asarray(mc.output_mean_stderr[k]).tolist()
            entry["output_mean_stderr"] = se if spread else None
    return out


def nonlinear_monte_carlo_summary(mc: dict, value: float) -> str:
    """The Monte Carlo lines of a nonlinear plan: the estimates alone (a nonlinear plan
    has no exact moments), each waypoint's mean against its target."""
    note = (
        "the nonlinear SDE itself under the plan's control. A nonlinear plan has no exact "
        "moments, so the comparison with them (z-scores, the step-bias check) does not "
        "apply: these are the Monte Carlo estimates alone."
    )
    lines = ["", _monte_carlo_header(mc)]
    lines += textwrap.wrap(note, 88, initial_indent="  (", subsequent_indent="   ")
    lines[-1] += ")"
    lines.append(
        f"  cost         {mc['cost_mean']:.6g} +- {_se(mc['cost_stderr'])}  (the plan's value "
        f"{value:.6g} is the linearised model's expected cost)"
    )
    if "null_values" in mc:
        lines.append(f"  (no standard errors: {mc['null_values']})")
    for k, st in enumerate(mc["stages"]):
        lines.append(
            f"  stage {k + 1}      E{{X}} {_fmt(st['mean'])} +- {_fmt(st['mean_stderr'])}  "
            f"({st['steps']} steps of {st['step_size']:.3g})"
        )
        if "target" in st:
            miss, se = np.asarray(st["constraint_residual"]), st["output_mean_stderr"]
            z = None if se is None else np.where(np.asarray(se) > 0, miss / np.asarray(se), np.nan)
            lines.append(
                f"    waypoint   E{{C X}} {_fmt(st['output_mean'])} +- {_fmt(se)}, target "
                f"{_fmt(st['target'])}: miss {_fmt(miss)} = {_fmt(z)} SE"
            )
    return "\n".join(lines)


def _check_outputs(args) -> None:
    """`--out` and `--checkpoint` writable, before any work."""
    from ._model_file import model_path
    from ._output import check_writable

    if args.out is not None:
        check_writable(args.out, "--out")
    if getattr(args, "checkpoint", None) is not None:
        check_writable(args.checkpoint, "--checkpoint", regular=True)
    # a model file `model.py:NAME` is the file `model.py`
    problem_file = model_path(getattr(args, "file", None))
    same = {
        "the problem file": problem_file,
        "`--checkpoint`": getattr(args, "checkpoint", None),
    }
    for what, other in same.items():  # one file for two roles: the result would destroy it
        if args.out is not None and other is not None and _same_file(args.out, other):
            raise ValueError(f"`--out` {args.out} is {what}; give another file.")
    checkpoint = getattr(args, "checkpoint", None)
    if checkpoint is not None and problem_file is not None and _same_file(checkpoint, problem_file):
        raise ValueError(f"`--checkpoint` {checkpoint} is the problem file; give another file.")


def _same_file(a, b) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def _write(data: dict, args) -> None:
    """Write `--out`; if that fails, say where the finished result still is."""
    from ._io import write_json_atomic
    from ._output import WriteError

    if args.out is None:
        return
    try:
        write_json_atomic(data, args.out)
    except OSError as e:
        keep = "the summary above is the result"
        if getattr(args, "checkpoint", None) is not None:
            keep = (
                f"the checkpoint {args.checkpoint} holds the finished run: rerun the same "
                "command with another `--out` to write it without simulating again"
            )
        raise WriteError(e.errno, f"{e.strerror}; {keep}.") from None
    _say(f"\nwrote {args.out}")


# a run of more paths needs `--force` (at the measured rate, 1e8 robot paths of 6000
# steps take hours on a CPU)
MAX_PATHS = 10**8
# a Monte Carlo whose compilation alone is estimated to take longer needs `--force`: the
# compiled program grows with the stages (1000 stages: about 13 minutes on 2 cores)
MAX_COMPILE_SECONDS = 600.0
# path-steps per second per device of the EulerMaruyama engine, float64, as measured on
# one core of the 2-core CPU sandbox (benchmarks/README.md); GPUs are faster
_RATE = 2.5e7


def _simulated(plan, args):
    """`monte_carlo` of a plan (linear or nonlinear) with the command's options: the
    paths of `key(--seed)`, a progress bar.

    **Arguments:**

    - `plan`: the plan solved.
    - `args`: the parsed command line.

    **Returns:**

    The `MonteCarlo`.
    """
    import jax

    from ._monte_carlo._engine.euler import EulerMaruyama
    from ._monte_carlo._run import monte_carlo

    return monte_carlo(
        plan,
        jax.random.key(args.seed),
        n_paths=args.paths,
        dt=args.dt,
        chunk=args.chunk,
        antithetic=args.antithetic,
        engine=EulerMaruyama(normals=args.normals),
        checkpoint=args.checkpoint,
        restart=args.restart,
        progress=True,
    )


def _plan_monte_carlo(problem, args) -> None:
    """Check the Monte Carlo options against the problem and print the planned work."""
    from ._monte_carlo._layout import BLOCK, compile_estimate
    from ._monte_carlo._run import check_run

    try:
        steps, lay = check_run(
            problem, n_paths=args.paths, dt=args.dt, chunk=args.chunk, antithetic=args.antithetic
        )
    except ValueError as e:  # in the command line's words
        raise ValueError(_flag_names(str(e))) from None
    import jax

    work = args.paths * sum(steps)
    seconds = work / (_RATE * len(jax.devices()))
    compiling = compile_estimate(len(problem.stages))[0]
    chunk = lay.chunk_blocks * BLOCK
    _say(
        f"planned      {args.paths} paths in {lay.n_chunks} chunk"
        f"{'s' if lay.n_chunks > 1 else ''} of {chunk} paths, {sum(steps)} steps per path "
        f"({work:.3g} path-steps): about {_duration(seconds)} at {_RATE:.2g} path-steps/s "
        f"per device on {len(jax.devices())} {jax.devices()[0].platform} device"
        f"{'s' if len(jax.devices()) > 1 else ''}, after about {_duration(compiling)} of "
        f"compilation ({len(problem.stages)} stages, on a 2-core CPU)",
        flush=True,
    )
    if compiling > MAX_COMPILE_SECONDS and not args.force:
        raise ValueError(
            f"compiling the Monte Carlo of {len(problem.stages)} stages would take about "
            f"{_duration(compiling)} on a 2-core CPU (the compiled program grows with the "
            "stages); pass `--force` to run it anyway, or simulate fewer stages."
        )
    if args.paths > MAX_PATHS and not args.force:
        raise ValueError(
            f"`--paths` {args.paths} is more than {MAX_PATHS:.0e} (about "
            f"{_duration(seconds)} of work); pass `--force` to run it anyway."
        )


# the options of `stochplan solve` that only a Monte Carlo run (`--paths`) reads, and
# their defaults
_MONTE_CARLO_OPTIONS = {
    "dt": "--dt",
    "seed": "--seed",
    "chunk": "--chunk",
    "normals": "--normals",
    "checkpoint": "--checkpoint",
    "restart": "--restart",
    "force": "--force",
    "correct_mean": "--correct-mean",
}
_SOLVE_DEFAULTS = {
    "dt": DT,
    "seed": 0,
    "chunk": None,
    "normals": "float32",
    "checkpoint": None,
    "restart": False,
    "force": False,
    "correct_mean": False,
}
# the options of `stochplan solve` for a nonlinear model only (None: not given)
_NONLINEAR_OPTIONS = {
    "max_iterations": "--max-iterations",
    "knots": "--knots",
    "correct_mean": "--correct-mean",
}

# the library's argument names and the flags that set them
_FLAGS = {
    "n_paths": "--paths",
    "dt": "--dt",
    "chunk": "--chunk",
    "antithetic": "--antithetic",
    "checkpoint": "--checkpoint",
    "restart": "--restart",
    "max_steps": "--max-steps",
    "cutoff": "--cutoff",
    "max_iterations": "--max-iterations",
    "knots_per_stage": "--knots",
}


def _flag_names(message: str, flags=None) -> str:
    """A library message with its argument names as flags: `dt=0.1` becomes `--dt 0.1`.

    Only names whose flag is in `flags` (a command's options; None: every command's)
    are changed: a command without the flag keeps the library's name.
    """
    names = "|".join(k for k, v in _FLAGS.items() if flags is None or v in flags)

    def flag(m):
        value = m.group(2)
        if value in (None, "True"):
            return f"`{_FLAGS[m.group(1)]}`"
        return f"`{_FLAGS[m.group(1)]} {value}`"

    return re.sub(rf"`({names})(?:=([^`]*))?`", flag, message) if names else message


def _duration(seconds: float) -> str:
    for unit, size in (("days", 86400), ("hours", 3600), ("min", 60)):
        if seconds >= 2 * size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.2g} s"


def _check_plan_memory(problem, formulation: str, max_steps: int) -> None:
    """Refuse a problem whose plan cannot fit in memory, with the plan's size.

    The plan's arrays are sized from `jax.eval_shape` (no work), only where a rough
    bound says that they might not fit. Its dense solutions are sized by the steps the
    sweep takes (see `_dense_buffer.py`), so this is the least the plan can need: its
    size with the first, shortest buffer.
    """
    import jax

    from ._dense_buffer import FIRST_LENGTH
    from ._monte_carlo._layout import available_bytes
    from ._sweep import solve

    available = available_bytes(jax.devices()[0])
    p = sum(s.p for s in problem.stages)
    steps = min(FIRST_LENGTH, max_steps)
    rough = 8 * 16 * steps * len(problem.stages) * (problem.n + p + 1) ** 2
    if available is None or rough < 0.05 * available:
        return
    try:  # under eval_shape (a transform) the buffer holds `max_steps` = `steps` steps
        shapes = jax.eval_shape(
            lambda q: solve(q, formulation=formulation, max_steps=steps), problem
        )
    except Exception:  # a problem that cannot be traced abstractly: the solve says why
        return
    need = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes) if hasattr(x, "dtype"))
    if need > 0.5 * available:
        raise ValueError(
            f"the problem is too large for memory: its plan (n = {problem.n}, "
            f"{len(problem.stages)} stage{'s' if len(problem.stages) > 1 else ''}, dense "
            f"solutions of at least {steps} steps per stage) needs at least "
            f"{need / 2**30:.3g} GiB, but only {available / 2**30:.2f} GiB is available; "
            "solve a smaller problem."
        )


def compare_table(name: str, rows: list[dict], cutoff: float) -> str:
    """The `stochplan compare` table from [`stochplan_jax.compare_policies`][] rows."""
    stages = len(rows[0]["waypoint_variance"])
    head = ["policy", "value", "expected cost", "energy E int u^2 dt", "max residual"]
    head += [f"Var C X(t_{k + 1})" for k in range(stages)]
    lines = [f"problem {name}: three policies, exact moments", ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in rows:
        cells = [
            r["policy"] + (f" (cutoff {cutoff:g})" if r["policy"] == "replanning" else ""),
            "-" if r["value"] is None else f"{r['value']:.8g}",
            f"{r['expected_cost']:.8g}",
            f"{r['energy']:.6g}",
            f"{r['max_residual']:.1e}",
        ]
        cells += [_fmt(v) for v in r["waypoint_variance"]]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "value: J_0(x0), the optimal expected cost from x0 (- for re-planning, which has "
        "none); expected cost: the policy's expected total cost, from its exact moments; "
        "energy: the expected control energy E int |u|^2 dt; max residual: the largest "
        "miss of a waypoint constraint in mean, max_k |E{C_k X(t_k)} - alpha_k|; "
        "Var C X(t_k): the variance of each constrained output at waypoint k.",
        "",
        "stagewise: each constraint holds given the state at the previous waypoint (the "
        "paper's DP); precommitted: each holds for the mean from (t0, x0), the printed "
        "problem's optimum; replanning: the stagewise multiplier re-solved from the "
        "current state at every instant, not optimal under noise (its cost grows as the "
        "cutoff shrinks).",
    ]
    return "\n".join(lines)


def _compare_command(args) -> int:
    from ._compare import compare_policies
    from ._policies import Replanning
    from ._problem import Problem

    _check_outputs(args)
    name, problem, _ = _problem_arg(args.file)
    if not isinstance(problem, Problem):
        raise ValueError(
            f"`compare` takes a linear problem; `{name}` is a NonlinearProblem: solve it "
            f"with `stochplan solve {name}`."
        )
    rows = compare_policies(problem, replanning=Replanning(cutoff=args.cutoff))
    _say(compare_table(name, rows, args.cutoff))
    _write({"name": name, "replanning_cutoff": args.cutoff, "policies": rows}, args)
    return 0


def route_summary(result: dict) -> str:
    """A short human-readable summary of a `route_result_dict`."""
    lines = [
        f"route problem  {result['name']}  (stagewise formulation)",
        f"method         {result['method']}"
        + (f" (beam width {result['beam_width']})" if result["beam_width"] else ""),
        f"route          {result['route']}  (candidate index per stage)",
        *(
            f"  waypoint {k + 1}   t = {w['t']:g}: candidate {w['candidate']}, "
            f"C x = {_fmt(w['target'])}"
            for k, w in enumerate(result.get("waypoints", []))
        ),
        f"value          J_0(x0; route) = {result['value']:.10g}",
        f"sequences      {result['sequences_evaluated']} evaluated of "
        f"{result['sequences_total']} admissible; {result['sweeps']} single-stage sweeps",
        "partial routes kept by the pruning, per stage (routes from that stage to the end "
        f"that could still be optimal): {result['survivors']} of {result['tails_total']}",
    ]
    # a route with bounds: the chosen sequence's, as `solve` prints a problem's
    lines += _bound_lines(result.get("bounds"), width=15)
    lines += _infeasible_lines(result.get("infeasible"))
    mc = result.get("reselection")
    if mc is not None:
        (ol, ol_se), (fb, fb_se), (df, df_se) = (
            mc["open_loop_mc"],
            mc["feedback_mc"],
            mc["difference"],
        )
        lines += [
            "",
            f"Monte Carlo    {mc['paths']} paths, Euler-Maruyama dt = {mc['dt']:g}, same normals",
            f"  open-loop route      {ol:.6g} +- {ol_se:.2g}  (exact {mc['open_loop_value']:.6g})",
            f"  feedback reselection {fb:.6g} +- {fb_se:.2g}",
            f"  difference           {df:+.4g} +- {df_se:.2g}  ({100 * mc['switched']:.1f}% of "
            "paths switched route)",
        ]
        lines += check_lines(mc.get("check"))
    return "\n".join(lines)


# the infeasible sequences that the route summary lists (the JSON lists them all)
INFEASIBLE_LISTED = 10


def _infeasible_lines(infeasible: list | None) -> list[str]:
    """The route summary's lines on the sequences left out for a bound below its floor:
    the first `INFEASIBLE_LISTED` of them, wrapped between sequences."""
    if infeasible is None:
        return []
    if not infeasible:
        return ["infeasible     none: every admissible sequence can meet the bounds"]
    count = len(infeasible)
    lines = [
        f"infeasible     {count} sequence{'s' if count > 1 else ''} left out, a bound below "
        "its floor (the least second moment",
        "               any policy meeting the sequence's mean constraints reaches):",
    ]
    words = [str(list(seq)) for seq in infeasible[:INFEASIBLE_LISTED]]
    words = [w + "," for w in words[:-1]] + words[-1:]
    if count > INFEASIBLE_LISTED:
        words.append(f'and {count - INFEASIBLE_LISTED} more (all in the JSON\'s "infeasible")')
    lines.append(" " * 14)
    for word in words:
        if len(lines[-1]) + 1 + len(word) > 88:
            lines.append(" " * 14)
        lines[-1] += " " + word
    return lines


# the library's route methods, as `--method` names them
_METHOD_FLAGS = (
    (re.compile(r"method=Exact\(\)"), "--method exact"),
    (re.compile(r"method=DP\(\)"), "--method dp"),
    (re.compile(r"method=Beam\(width=(\d+)\)"), r"--method beam --beam-width \1"),
    (re.compile(r"method=Brute\(\)"), "--method brute"),
)


def _method_flags(message: str) -> str:
    """A route search's message with its methods as flags: `method=Brute()` becomes
    `--method brute`."""
    for pattern, flag in _METHOD_FLAGS:
        message = pattern.sub(flag, message)
    return message


def _reselection_flags(message: str) -> str:
    """The refusal of re-selection on a route with bounds, in the command line's words."""
    message = message.replace("`route`: feedback re-selection", "`--paths`: feedback re-selection")
    return re.sub(
        r"Simulate the chosen route's plan instead: (`[^`]*`)\.",
        r"Leave out `--paths`; the chosen route's plan can be simulated in Python instead: \1.",
        message,
    )


def route_check(mc, engine: str) -> dict:
    """The check of a route's Monte Carlo: the open-loop cost against its exact value.

    **Arguments:**

    - `mc`: a [`stochplan_jax.RouteMonteCarlo`][].
    - `engine`: the engine's name, for the message.

    **Returns:**

    The `"check"` block: `flagged`, `threshold`, `cost_z`, `step` (the largest step of
    the grid), `suggested_dt`, `heavy_tailed` and `message`, as for
    [`stochplan_jax.check_monte_carlo`][].
    """
    from ._monte_carlo._check import THRESHOLD, verdict

    mean, se, exact = (
        float(x) for x in (mc.open_loop_mean, mc.open_loop_stderr, mc.open_loop_value)
    )
    z = (mean - exact) / se if math.isfinite(se) and se > 0 else math.nan
    relative = abs(mean - exact) / abs(exact) if exact != 0 else math.nan
    step = float(np.max(np.diff(np.asarray(mc.times))))
    found = verdict(
        [("open-loop route cost", z, relative)],
        step=step,
        n_paths=mc.n_paths,
        threshold=THRESHOLD,
        engine=engine,
    )
    return {
        "flagged": bool(found.exceeding),
        "threshold": THRESHOLD,
        "cost_z": z if math.isfinite(z) else None,
        "step": step,
        "suggested_dt": found.suggested_dt,
        "heavy_tailed": list(found.heavy_tailed),
        "message": found.message,
    }


def _route_command(args) -> int:
    import jax

    from ._monte_carlo._engine.euler import EulerMaruyama
    from ._routes._feedback import check_reselection, reselect_route
    from ._routes._files import read_route_file, route_result_dict
    from ._routes._search import DP, Beam, Brute, Exact, search_route

    # -- everything that can be refused is refused before the search
    if args.method == "beam" and args.beam_width is None:
        raise ValueError("`--method beam` needs `--beam-width K` (a positive integer).")
    if args.method != "beam" and args.beam_width is not None:
        raise ValueError(
            f"`--beam-width` applies to `--method beam` only; got --method {args.method}."
        )
    if args.method == "beam":
        method = Beam(width=args.beam_width)
    elif args.method == "brute":
        method = Brute(max_sequences=None) if args.force else Brute()
    else:
        method = {"exact": Exact, "dp": DP}[args.method]()
    _check_outputs(args)
    name, route = read_route_file(args.file)
    _check_brute(route, method)
    if args.paths is not None:  # the re-selection's steps and memory, before the search
        try:
            check_reselection(route, args.dt)
        except ValueError as e:  # a route with bounds: the library's advice is Python's
            raise ValueError(_reselection_flags(str(e))) from None
    # -- the work
    try:
        result = search_route(route, method=method)
    except ValueError as e:  # a route with bounds refused, or none feasible: in flags
        raise ValueError(_method_flags(str(e))) from None
    mc = None
    if args.paths is not None:
        if isinstance(result.method, Brute):
            result_for_mc = search_route(route)  # re-selection needs every stage's tails
        else:
            result_for_mc = result
        mc = reselect_route(
            route,
            result_for_mc,
            jax.random.key(args.seed),
            n_paths=args.paths,
            dt=args.dt,
            engine=EulerMaruyama(normals=args.normals),
        )
    out = route_result_dict(name, result, mc, route)
    if mc is not None:
        out["reselection"]["check"] = route_check(mc, f"EulerMaruyama(normals={args.normals!r})")
    _say(route_summary(out))
    _write(out, args)
    return 0


def _check_brute(route, method) -> None:
    """Refuse `--method brute` on more sequences than `Brute()` solves, in flags (the
    library's message names `Brute(max_sequences=None)`)."""
    from ._routes._search import Brute

    limit = method.max_sequences if isinstance(method, Brute) else None
    if limit is None:  # another method, or `--force`
        return
    count = route.count_sequences()
    if count > limit:
        raise ValueError(
            f"`--method brute`: the route has {count:,} admissible sequences, more than "
            f"{limit:,}; brute force solves every one. Use `--method exact` (the same "
            "optimum, by a pruned backward search) or `--method beam --beam-width K`, or "
            "pass `--force` to solve them all anyway."
        )


def _demo_command(args) -> int:
    from ._io import result_dict
    from ._output import check_directory
    from .demo import run_demo

    check_directory(args.outdir, "--outdir")
    result = run_demo(
        args.example,
        n_paths=args.paths,
        seed=args.seed,
        outdir=args.outdir,
        log=_flush_print,
        normals=args.normals,
        dt=args.dt,
        nonlinear_paths=args.nonlinear_paths,
    )
    example = result.example
    _say("")
    if result.moments is not None:  # a linear plan: the summary of `solve`, exact moments
        # the plan's means are of the model's state: the chemostat's deviations are named so
        names = {"state_names": example.state_names}
        result_summary = result_dict(example.title, result.plan, result.moments, names)
        _say(summary(result_summary, example.problem))
        _say("\nexact moments against Monte Carlo")
    _say(result.table)
    for path in result.figures or (result.figure,):
        _say(f"\nwrote {path}")
    return 0


_DT_HELP = (
    f"the Monte Carlo step (default {DT:g}, the same for `solve`, `route` and `demo`). "
    "The Euler scheme's bias is about proportional to it; the run warns when an estimate is more "
    "than 4 standard errors from its exact value, and names a smaller step"
)


def _add_normals(parser) -> None:
    """The `--normals` option of every command that runs a Monte Carlo."""
    parser.add_argument(
        "--normals",
        choices=NORMALS,
        default="float32",
        help="precision the Monte Carlo's standard normals are drawn in (default float32, "
        "about twice as fast; float64: the generator of earlier versions)",
    )


def _flush_print(line: str) -> None:
    _say(line, flush=True)


def _printable(text: str) -> str:
    """`text` with terminal control characters (and other unprintable ones) escaped."""
    return "".join(c if c.isprintable() or c in "\n\t" else repr(c)[1:-1] for c in text)


def _say(text: str, file=None, flush: bool = False) -> None:
    """Print `text`, escaped: a name from a file cannot drive the terminal."""
    print(_printable(str(text)), file=file or sys.stdout, flush=flush)


def _problem_arg(file):
    """`(name, problem, labels)` of a `solve` or `compare` argument: the robot for None,
    a model file's problem for `FILE.py:NAME`, else a problem file's."""
    from . import examples
    from ._io import read_problem
    from ._model_file import load_model, model_spec

    if file is None:
        robot = examples.example("robot")
        names = {"state_names": robot.state_labels, "control_names": robot.control_labels}
        return "robot (built-in example, paper Sec. 4)", robot.problem, names
    spec = model_spec(file)
    if spec is not None:  # `model.py:NAME`: the file is run (see `_model_file.py`)
        return _one_line(file), load_model(*spec), {}
    name, problem, labels = read_problem(file)
    # a name from the file is printed on one line: a newline in it cannot forge another
    labels = {k: [_one_line(x) for x in v] if isinstance(v, list) else v for k, v in labels.items()}
    return _one_line(name), problem, labels


def _one_line(text):
    """`text` with its line breaks escaped (a non-string is returned as it is)."""
    if not isinstance(text, str):
        return text
    return text.replace("\r", "\\r").replace("\n", "\\n")


def _clean_message(text: str, flags=None) -> str:
    """The library's own words from an error raised inside jit (no JAX stack frames),
    with advice for a command-line user.

    **Arguments:**

    - `text`: `str` of the error.
    - `flags`: the options of the command that failed (`_options`): the advice names
      only these; None for every command's.
    """
    marker = "EquinoxRuntimeError: "  # as `_errors.library_message`, without importing JAX
    if marker in text:
        text = text.rsplit(marker, 1)[1]
    text = text.split("\n\n-------------------")[0].strip()
    if "RESOURCE_EXHAUSTED" in text:  # XLA's allocation failed: its line has the size
        line = next(x for x in text.splitlines() if "RESOURCE_EXHAUSTED" in x)
        return f"out of memory: {line.split('RESOURCE_EXHAUSTED:', 1)[-1].strip()}"
    if "maximum number of solver steps" in text:
        first = text.split("\n")[0].replace(" Try increasing `max_steps`.", "")
        text = f"{first} {_max_steps_advice(flags)}"
    # the library's remedy for a failed solve (`throw=False`) is for its callers; a
    # command-line user edits the file, in the way that fits the cause
    text, failed = _LIBRARY_ADVICE.subn("", text)
    cause = next((c for c in _FILE_ADVICE if c in text), None) if failed else None
    if cause is not None:
        text = f"{text} {_FILE_ADVICE[cause]}"
    return _flag_names(text, flags)


# the library's remedy for a failure found while a solve or the moments run: it marks
# the messages of those failures
_LIBRARY_ADVICE = re.compile(r"\s*Pass `throw=False` to get `[\w.]+` instead of this error\.")
# per cause, named by the library's words for it (`_sweep.py`, `RESULTS`), what to change
# in the problem file; a cause not listed (an overflow: its message says how to scale the
# problem) keeps the library's words alone; `stages[k]` is the stage the message names
_FILE_ADVICE = {
    "Gramian": "In the problem file: check that `dynamics.B` moves the outputs that "
    "`stages[k].constraint.C` constrains, give the stage more time (`stages[k].t`), or "
    "replace the constraint by a penalty (`stages[k].penalty`).",
    "condition (2.3)": "In the problem file: keep the running cost convex on the whole "
    "stage: `cost.R` (or the stage's own `stages[k].cost.R`) positive definite and "
    "`[[Q, S], [S^T, R]]` positive semidefinite at every time.",
    "R + Lambda(P(t))": "In the problem file: make the control weight `cost.R` (or the "
    "stage's own `stages[k].cost.R`) less negative, positive definite if need be, or give "
    "the control noise `dynamics.H` (or `stages[k].dynamics.H`) full rank in the controls, "
    "so that R + Lambda(P) stays positive definite.",
}


def _max_steps_advice(flags) -> str:
    """The likely causes of a stage that needs too many solver steps, and the remedies
    that the command has flags for (`compare` has `--cutoff`, no `--max-steps`)."""
    has = lambda flag: flags is None or flag in flags  # noqa: E731
    words = []
    if has("--max-steps"):
        words.append("A stage needed more than `--max-steps` steps (4096 unless given).")
    words.append(
        "Likely causes: a second moment that diverges under the noise (the noise "
        "`dynamics.G`, `H` or `G0` too strong for the feedback to hold the covariance), or "
        "a stiff stage (dynamics `A` much faster than the stage is long)"
        + (
            ", or a re-planning `--cutoff` so small that the moments are carried almost to "
            "each waypoint, where the re-planning gain grows without bound."
            if has("--cutoff")
            else "."
        )
    )
    remedies = [f"pass a larger `{f}`" for f in ("--max-steps", "--cutoff") if has(f)]
    words.append("Check those" + "".join(f", or {r}" for r in remedies) + ".")
    return " ".join(words)


# the largest count a flag takes: the path counter (and every loop counter) is an int64
_MOST = (2**62, "2**62")


def _integer(low: int, most: tuple[int, str] = _MOST):
    """An argparse type: an integer from `low` to `most` (the number and its text).

    Read exactly, never through a float: `10000`, `1_000` or `1e4` (an integer written
    with an exponent), never `2.7` or `1e400`, and a 17-digit count is not rounded.
    """

    def parse(text: str) -> int:
        try:
            number = decimal.Decimal(text.strip())
        except decimal.InvalidOperation:
            number = None
        # the bounds first: an exponent of a billion is refused, never expanded
        ok = number is not None and number.is_finite() and low <= number <= most[0]
        if not ok or decimal.Decimal(int(number)) != number:
            above = number is not None and number.is_finite() and number > most[0]
            bounds = f"from {low} to {most[1]}" if above else f">= {low}"
            raise argparse.ArgumentTypeError(f"must be an integer {bounds}; got {text!r}.")
        return int(number)

    return parse


# a seed: `jax.random.key` takes an int64
_SEED = _integer(0, (2**63 - 1, "2**63 - 1"))


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose error for a bad value names the flag once.

    A type's message "must be ..." is put after its flag: "`--paths` must be an integer
    >= 1; got '2.7'." (argparse would write "argument --paths: must be ...").
    """

    def error(self, message: str):
        message = re.sub(r"^argument (\S+): must be ", r"`\1` must be ", message)
        super().error(message)


def _one_cpu_device_per_core() -> None:
    """Ask JAX for one CPU device per core, if it has not started its backends yet.

    `monte_carlo` spreads its chunks over the devices, and a single XLA CPU device does
    not keep two cores busy (measured 1.6x with 2 devices on 2 cores; see
    benchmarks/README.md). Nothing changes for GPUs or for `solve`, and nothing happens
    when the user has set the device count (`XLA_FLAGS` or `JAX_NUM_CPU_DEVICES`) or JAX
    is already running (or too old to have the `jax_num_cpu_devices` option).
    """
    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    count = getattr(jax.config, "jax_num_cpu_devices", None)
    if "xla_force_host_platform_device_count" in flags or count is None or count > 0:
        return
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # the backends are running: the device count is fixed
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the `stochplan` command line.

    **Arguments:**

    - `argv`: the arguments (default: `sys.argv[1:]`).

    **Returns:**

    The exit status: 0 on success, 2 on bad input, 1 when a file cannot be written (or
    on an internal error), 130 when interrupted (Ctrl-C) and 143 when terminated
    (SIGTERM). No error prints a traceback:
    each is one message naming the user's input.
    """
    parser = _Parser(
        prog="stochplan", description="Stochastic trajectory planning (stochplan_jax)."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p_solve = sub.add_parser(
        "solve",
        help="solve a problem file, or a Python model file FILE.py:NAME (which it runs), "
        "and print a summary",
        description=textwrap.fill(
            "Solve a problem and print a summary. FILE is a problem file (.json or .toml: "
            "data, nothing in it is run), or FILE.py:NAME, a model file: a Python file "
            "that this command RUNS (as `python FILE.py` would, but with __name__ not "
            "'__main__'; run only files you trust), whose module-level NAME is a "
            "NonlinearProblem (solved by successive linearisation, solve_nonlinear; "
            "--paths then simulates the nonlinear SDE itself) or a linear Problem, or a "
            "function of no arguments returning one.",
            80,
        ),
    )
    p_solve.add_argument(
        "file",
        nargs="?",
        default=None,
        help="problem file (.json or .toml), or FILE.py:NAME, a Python model file that is "
        "RUN (see above); default: the built-in robot example",
    )
    p_solve.add_argument("--out", default=None, help="write the result as JSON here")
    p_solve.add_argument(
        "--formulation",
        choices=FORMULATIONS,
        default="stagewise",
        help="stagewise (default; the paper's dynamic programme: each constraint holds "
        "given the state at the previous waypoint) or precommitted (each holds for the "
        "mean from (t0, x0): the printed problem's exact optimum)",
    )
    mc = p_solve.add_argument_group("Monte Carlo (optional)")
    mc.add_argument("--paths", type=_integer(1), default=None, help="simulate this many paths")
    mc.add_argument("--dt", type=float, default=DT, help=_DT_HELP)
    mc.add_argument(
        "--seed", type=_SEED, default=_SOLVE_DEFAULTS["seed"], help="random seed (default 0)"
    )
    mc.add_argument(
        "--chunk", type=_integer(1), default=None, help="paths per chunk (memory bound)"
    )
    mc.add_argument("--antithetic", action="store_true", help="use antithetic pairs")
    _add_normals(mc)
    mc.add_argument(
        "--checkpoint", default=None, help="save progress here after each chunk; resume from it"
    )
    mc.add_argument(
        "--restart",
        action="store_true",
        help="ignore an existing --checkpoint (corrupt or of another run) and start afresh",
    )
    mc.add_argument(
        "--force",
        action="store_true",
        help=f"allow more than {MAX_PATHS:.0e} paths, or a Monte Carlo estimated to compile "
        f"for more than {MAX_COMPILE_SECONDS / 60:.0f} minutes",
    )
    p_solve.add_argument(
        "--max-steps",
        type=_integer(1),
        default=4096,
        help="the most ODE steps per stage of the solve and the moments (default 4096)",
    )
    nl = p_solve.add_argument_group("nonlinear models (FILE.py:NAME holding a NonlinearProblem)")
    nl.add_argument(
        "--max-iterations",
        type=_integer(0),
        default=None,
        help=f"the most iterations of the successive linearisation (default {MAX_ITERATIONS}; "
        "0: the plan of the first linearisation)",
    )
    nl.add_argument(
        "--knots",
        type=_integer(3),
        default=None,
        help=f"knots per stage of the nominal trajectory (default {KNOTS})",
    )
    nl.add_argument(
        "--correct-mean",
        action="store_true",
        help="with --paths: shift the targets until the nonlinear SDE's mean meets them "
        "(Monte Carlo rounds of --paths paths at --dt), print the misses before and after, "
        "then simulate the corrected plan on independent paths",
    )
    p_cmp = sub.add_parser(
        "compare", help="the stagewise, precommitted and re-planning policies side by side"
    )
    p_cmp.add_argument("file", nargs="?", default=None, help="problem file; default: robot")
    p_cmp.add_argument(
        "--cutoff",
        type=float,
        default=1e-2,
        help="the re-planning policy's cutoff delta, a fraction of each stage (default 1e-2)",
    )
    p_cmp.add_argument("--out", default=None, help="write the comparison as JSON here")
    p_demo = sub.add_parser(
        "demo",
        help="solve a paper example, check it by Monte Carlo, write its figure",
        description=textwrap.fill(
            "Solve a worked example, check its exact moments by Monte Carlo, print the "
            f"comparison and write its figure (PNG), at --dt {DT:g} unless given (the "
            "default of every command that simulates); the comparison warns when an "
            "estimate is more than 4 standard errors from its exact value, and names a "
            "smaller step.",
            80,
        ),
        epilog="examples:\n"
        + "\n".join(
            textwrap.fill(f"{k}: {v}", 88, initial_indent="  ", subsequent_indent="    ")
            for k, v in DEMOS.items()
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p_demo.add_argument(
        "example", nargs="?", default="robot", choices=DEMOS, help="which (default: robot)"
    )
    p_demo.add_argument(
        "--paths", type=_integer(2), default=10_000, help="Monte Carlo paths (default 10000)"
    )
    p_demo.add_argument(
        "--force", action="store_true", help=f"allow more than {MAX_PATHS:.0e} paths"
    )
    p_demo.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    p_demo.add_argument("--dt", type=float, default=DT, help=_DT_HELP)
    p_demo.add_argument("--outdir", default="stochplan-demo", help="where to write PNGs")
    p_demo.add_argument(
        "--nonlinear-paths",
        type=_integer(0),
        default=None,
        help="chemostat: the paths of each run of its nonlinear comparison (default the "
        "smaller of --paths and 4000; 0: the linearised demo alone)",
    )
    _add_normals(p_demo)
    p_route = sub.add_parser(
        "route", help="the optimal route through a layered graph of candidate waypoints"
    )
    p_route.add_argument("file", help="route file (.json or .toml)")
    p_route.add_argument("--out", default=None, help="write the result as JSON here")
    p_route.add_argument(
        "--method",
        choices=METHODS,
        default="exact",
        help="exact (pruned backward search, default), brute (every sequence), dp (square "
        "C_k only) or beam (needs --beam-width)",
    )
    p_route.add_argument("--beam-width", type=_integer(1), default=None, help="the beam's width K")
    p_route.add_argument(
        "--paths", type=_integer(2), default=None, help="also compare feedback re-selection by MC"
    )
    p_route.add_argument(
        "--force",
        action="store_true",
        help=f"allow more than {MAX_PATHS:.0e} paths, and `--method brute` on more than "
        f"{BRUTE_SEQUENCES:.0e} sequences",
    )
    p_route.add_argument("--dt", type=float, default=DT, help=_DT_HELP)
    p_route.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    _add_normals(p_route)
    args = parser.parse_args(argv)
    flags = _options(sub.choices[args.command])  # an error's advice names only these
    if argv is None:  # the command itself: a `kill` ends it like Ctrl-C
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return _run(args)
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt as e:
        kept = ""
        if getattr(args, "checkpoint", None) is not None:
            kept = f"; the checkpoint {args.checkpoint} keeps the finished chunks: rerun to resume"
        how = "terminated" if isinstance(e, _Terminated) else "interrupted"
        _say(f"\nstochplan: {how}{kept}.", file=sys.stderr)
        status = 143 if isinstance(e, _Terminated) else 130
        if argv is None:  # the command itself: XLA may be compiling still, and the
            sys.stdout.flush()  # interpreter's shutdown beside its threads can crash
            sys.stderr.flush()  # (SIGSEGV); every file written is complete
            os._exit(status)
        return status
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        _say(f"stochplan: error: {_clean_message(str(e), flags)}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # an optional extra not installed: its message says which
        _say(f"stochplan: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a full disk, a permission: the message names the user's path
        message = e.strerror or str(e)
        if e.filename is not None:
            message = f"{e.filename}: {message}"
        _say(f"stochplan: error: {message}", file=sys.stderr)
        return 1
    except Exception as e:  # never a traceback; STOCHPLAN_TRACEBACK=1 shows it
        if os.environ.get("STOCHPLAN_TRACEBACK"):
            raise
        _say(
            f"stochplan: internal error: {type(e).__name__}: {_clean_message(str(e), flags)} "
            "(set STOCHPLAN_TRACEBACK=1 for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


def _options(parser: argparse.ArgumentParser) -> frozenset[str]:
    """The option strings (`--dt`, `-h`, ...) that `parser` takes."""
    return frozenset(s for action in parser._actions for s in action.option_strings)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, to end it like Ctrl-C."""


def _terminate(signum, frame):
    raise _Terminated


def _run(args) -> int:
    """The command, once parsed. JAX starts here, with float64."""
    if getattr(args, "paths", None) is not None and args.paths > MAX_PATHS and not args.force:
        if args.command != "solve":  # `solve` prints its planned work first
            raise ValueError(
                f"`--paths` {args.paths} is more than {MAX_PATHS:.0e}; pass `--force`."
            )
    # an entry point chooses the precision (the library never does): the examples need
    # float64
    import jax

    jax.config.update("jax_enable_x64", True)
    _one_cpu_device_per_core()
    commands = {
        "compare": _compare_command,
        "demo": _demo_command,
        "route": _route_command,
        "solve": _solve_command,
    }
    return commands[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
