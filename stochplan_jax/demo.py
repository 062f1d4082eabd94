"""The main job: solve a worked example, check it by Monte Carlo, write its figure.

`stochplan demo [robot|gates|investment|chemostat|portfolio|unicycle]` is this module's
[`stochplan_jax.demo.run_demo`][]; notebooks may call it too. The portfolio's demo adds
an efficient frontier ([`stochplan_jax.demo.frontier`][]): one plan and one Monte Carlo
run per target, against the closed form, and the plan with a shortfall constraint
([`stochplan_jax.demo.shortfall`][]). The gates demo is the robot with a chance
constraint at each waypoint ([`stochplan_jax.examples.robot_gates`][]), solved in the
precommitted formulation, with the table of [`stochplan_jax.demo.gates_table`][].
The chemostat's demo adds its nonlinear model: the linearised and the nonlinear plans
simulated on the nonlinear SDE ([`stochplan_jax.demo.nonlinear_chemostat`][]); the
unicycle's is nonlinear alone ([`stochplan_jax.demo.nonlinear_unicycle`][]): its plan
before and after the mean correction, with no exact moments to compare.
"""

import dataclasses
import math
import textwrap
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from . import examples
from ._moments import Moments, moments
from ._monte_carlo import check_n_paths
from ._monte_carlo._engine.base import AbstractEngine
from ._monte_carlo._engine.euler import EulerMaruyama
from ._monte_carlo._mean import MeanCorrection, correct_mean
from ._monte_carlo._results import SavedPaths
from ._monte_carlo._run import MonteCarlo, monte_carlo
from ._nonlinear._iteration import NonlinearPlan, solve_nonlinear
from ._nonlinear._model import NonlinearProblem
from ._solution import RESULTS, Plan
from ._sweep import solve

DEMOS = ("robot", "gates", "investment", "chemostat", "portfolio", "unicycle")
# full paths kept for the figure: the investment's and the chemostat's mean-path panels
# average them (the chemostat's grid has 24,000 steps, so fewer); the portfolio's
# histogram of terminal wealth takes as many as a run may save (one block)
_SAVED = {"robot": 100, "gates": 100, "investment": 1000, "chemostat": 200, "portfolio": 1024}
# the shortfall constraint of the portfolio's demo: P(x(T) <= level) <= epsilon
SHORTFALL = {"level": 0.9, "epsilon": 0.05}
# the portfolio's frontier: the targets of E x(T) (the example's default z among them)
PORTFOLIO_TARGETS = (1.2, 1.3, 1.4, 1.5, 1.6)


class Frontier(eqx.Module):
    """The portfolio's efficient frontier: closed form, solver and Monte Carlo per target.

    Every field is a numpy array over the targets `z`, `(K,)`, unless said otherwise.

    **Fields:**

    - `z`: the targets of $E\\{x(T)\\}$.
    - `exact`: the closed-form minimal $\\mathrm{Var}\\,x(T)$
      ([`stochplan_jax.examples.portfolio_frontier`][]); `kappa`: the market's $\\kappa$.
    - `value`: the solver's `plan.value` (the same variance, from the backward sweep).
    - `mc_mean`, `mc_mean_se`, `mc_var`, `mc_var_se`: the Monte Carlo mean and variance
      of $x(T)$ with their standard errors.
    - `hit`, `hit_se`: the Monte Carlo probability that the discounted wealth reached the
      discounted target by $T$ ([`stochplan_jax.examples.portfolio_target_hit`][]);
      `hit_exact`: its continuous-time value
      ([`stochplan_jax.examples.portfolio_hit_probability`][], the same for every `z`).
    - `z_mid`: the intermediate targets $E\\{x(T/2)\\}$ of the two-waypoint plans (the
      geometric midpoint $\\sqrt{x_0 z}$); `mid_value`: their `plan.value`; `mid_exact`:
      the composed closed form; `best_mid_exact`: the variance with the best $z_{mid}$.
    - `n_paths`, `dt`: the Monte Carlo runs' paths and step.
    """

    z: np.ndarray
    exact: np.ndarray
    value: np.ndarray
    mc_mean: np.ndarray
    mc_mean_se: np.ndarray
    mc_var: np.ndarray
    mc_var_se: np.ndarray
    hit: np.ndarray
    hit_se: np.ndarray
    z_mid: np.ndarray
    mid_value: np.ndarray
    mid_exact: np.ndarray
    best_mid_exact: np.ndarray
    kappa: float = eqx.field(static=True)
    hit_exact: float = eqx.field(static=True)
    n_paths: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)


class Demo(eqx.Module):
    """What [`stochplan_jax.demo.run_demo`][] computed.

    **Fields:**

    - `example`: the [`stochplan_jax.examples.Example`][].
    - `plan`, `moments`, `monte_carlo`: its plan, exact moments on a time grid, and the
      Monte Carlo run (with saved paths). The unicycle's: its corrected
      [`stochplan_jax.NonlinearPlan`][], None (a nonlinear model has no exact moments)
      and that plan's run on the nonlinear SDE.
    - `table`: the printed comparison of exact and Monte Carlo numbers.
    - `figure`: the path of the PNG written.
    - `frontier`: the portfolio's [`stochplan_jax.demo.Frontier`][] (None for the
      other examples).
    - `shortfall`: the portfolio's [`stochplan_jax.demo.Shortfall`][] (None for the
      other examples).
    - `nonlinear`: the chemostat's and the unicycle's
      [`stochplan_jax.demo.NonlinearDemo`][]: their plans on the nonlinear SDE (None
      for the other examples, or without the chemostat's comparison).
    - `figures`: every PNG written, `figure` first (the chemostat's comparison adds
      its own).
    """

    example: examples.Example
    plan: Plan | NonlinearPlan
    moments: Moments | None
    monte_carlo: MonteCarlo
    table: str = eqx.field(static=True)
    figure: str = eqx.field(static=True)
    frontier: Frontier | None = None
    shortfall: "Shortfall | None" = None
    nonlinear: "NonlinearDemo | None" = None
    figures: tuple[str, ...] = eqx.field(static=True, default=())


def _row(label: str, exact: float, mc: float | None = None, se: float | None = None) -> str:
    if mc is None:
        return f"  {label:<34} {exact:>14.6g}"
    # no z against a standard error of zero or NaN (too few paths to estimate it)
    usable = se is not None and math.isfinite(se) and se > 0
    z = f"{(mc - exact) / se:>+6.2f}" if usable else f"{'n/a':>6}"
    return f"  {label:<34} {exact:>14.6g} {mc:>14.6g} +- {se:<10.2g} {z}"


def comparison_table(example, plan: Plan, mom: Moments, mc: MonteCarlo) -> str:
    """The demo's table: exact numbers against Monte Carlo, with standard errors.

    **Arguments:**

    - `example`: the [`stochplan_jax.examples.Example`][].
    - `plan`, `mom`, `mc`: its plan, exact moments and Monte Carlo run.

    **Returns:**

    The table as text: the value, the expected cost, and per waypoint each constrained
    output's residual $E\\{C X\\} - \\alpha$ and variance. The z column is (Monte Carlo
    minus exact) in standard errors; it includes the Euler scheme's O(dt) bias. It reads
    n/a where the standard error is zero or not a number (too few paths to estimate it).
    Below it, the verdict of [`stochplan_jax.check_monte_carlo`][] (which also scores
    the state's moments at the waypoints): a warning that names the likely cause and a
    smaller step where some $|z|$ exceeds 4.
    """
    from ._monte_carlo._check import check_monte_carlo

    head = f"  {'':<34} {'exact':>14} {'Monte Carlo':>14}    {'std. error':<10} {'z':>6}"
    lines = [
        head,
        _row("value J_0(x0)", float(plan.value)),
        _row("expected cost", float(mom.expected_cost), float(mc.cost_mean), float(mc.cost_stderr)),
    ]
    for k, stage in enumerate(example.problem.stages):
        if stage.constraint is None:
            continue
        lines.append(f"  waypoint {k + 1} at t = {float(stage.t1):g} {example.time_unit}")
        alpha = np.asarray(stage.constraint.alpha)
        res, var = np.asarray(mom.residuals[k]), np.diag(np.asarray(mom.output_variance[k]))
        mc_mean, mc_mean_se = np.asarray(mc.output_mean[k]), np.asarray(mc.output_mean_stderr[k])
        mc_var, mc_var_se = (
            np.diag(np.asarray(mc.output_cov[k])),
            np.asarray(mc.output_var_stderr[k]),
        )
        for i in range(alpha.shape[0]):
            name = f"output {i + 1}" if alpha.shape[0] > 1 else "output"
            lines.append(
                _row(
                    f"  {name} residual E{{CX}} - alpha",
                    res[i],
                    mc_mean[i] - alpha[i],
                    mc_mean_se[i],
                )
            )
            lines.append(_row(f"  {name} variance", var[i], mc_var[i], mc_var_se[i]))
    check = check_monte_carlo(mc, mom, warn=False)
    verdict = ("warning: " if check.flagged else "check: ") + check.message
    lines += ["", *textwrap.wrap(verdict, 88, subsequent_indent="  ")]
    if example.note:
        lines += ["", *textwrap.wrap("Note: " + example.note, 88)]
    return "\n".join(lines)


def _market(market: dict) -> dict:
    """The market of [`stochplan_jax.examples.portfolio`][] with its defaults filled in."""
    return {**examples.PORTFOLIO_MARKET, **market}


def frontier(
    targets=PORTFOLIO_TARGETS,
    *,
    n_paths: int = 10_000,
    seed: int = 0,
    dt: float = 1e-3,
    progress: bool = False,
    normals: str = "float32",
    **market,
) -> Frontier:
    """The portfolio's efficient frontier: solve and simulate one plan per target.

    For each target $z$ of $E\\{x(T)\\}$: the plan of
    [`stochplan_jax.examples.portfolio`][] (its `plan.value` is the minimal
    $\\mathrm{Var}\\,x(T)$), a Monte Carlo run with the hitting functional of
    [`stochplan_jax.examples.portfolio_target_hit`][] (key `fold_in(key(seed), k)` for
    target $k$: independent runs), and the two-waypoint plan with
    $E\\{x(T/2)\\} = \\sqrt{x_0 z}$. The plans share one shape, so each program compiles
    once.

    **Arguments:**

    - `targets`: the targets $z$.
    - `n_paths`, `seed`, `dt`: the Monte Carlo runs.
    - `progress`: show the runs' progress bars.
    - `normals`: the precision of the runs' normals, as for
      [`stochplan_jax.EulerMaruyama`][].
    - `market`: keyword arguments `r`, `b`, `sigma`, `T`, `x0` of the builder.

    **Returns:**

    The [`stochplan_jax.demo.Frontier`][].
    """
    engine = EulerMaruyama(normals=normals)
    full = _market(market)
    z = np.asarray(targets, dtype=float)
    exact, kappa = examples.portfolio_frontier(z, **full)
    hit = examples.portfolio_target_hit(z, full["r"], full["T"])
    rows = []
    for k, zk in enumerate(z):
        plan = solve(examples.portfolio(z=float(zk), **full))
        key = jax.random.fold_in(jax.random.key(seed), k)
        mc = monte_carlo(
            plan,
            key,
            n_paths=n_paths,
            dt=dt,
            functionals={"hit": hit},
            engine=engine,
            progress=progress,
        )
        mean, mean_se = mc.functionals["hit"]
        rows.append(
            (
                float(plan.value),
                float(mc.output_mean[0][0]),
                float(mc.output_mean_stderr[0][0]),
                float(mc.output_cov[0][0, 0]),
                float(mc.output_var_stderr[0][0]),
                float(mean[k]),
                float(mean_se[k]),
            )
        )
    cols = [np.array(c) for c in zip(*rows, strict=True)]
    z_mid = np.sqrt(full["x0"] * z)
    mid_value = [
        float(solve(examples.portfolio(z=float(a), z_mid=float(b), **full), dense=False).value)
        for a, b in zip(z, z_mid, strict=True)
    ]
    best = examples.portfolio_frontier(z, **full, z_mid=examples.portfolio_best_mid(z, **full))
    return Frontier(
        z,
        exact,
        *cols,
        z_mid=z_mid,
        mid_value=np.array(mid_value),
        mid_exact=examples.portfolio_frontier(z, **full, z_mid=z_mid)[0],
        best_mid_exact=best[0],
        kappa=kappa,
        hit_exact=examples.portfolio_hit_probability(kappa, full["T"]),
        n_paths=n_paths,
        dt=dt,
    )


class Shortfall(eqx.Module):
    """The portfolio's plan with a shortfall constraint, beside the frontier.

    The constraint $P(x(T) \\le \\text{level}) \\le \\epsilon$ on the terminal wealth
    ([`stochplan_jax.examples.portfolio_shortfall`][], a Cantelli chance constraint):
    its plan at the largest admissible target less $10^{-3}$, solved precommitted, and
    per frontier target what the constraint says of that target's efficient plan.

    **Fields:**

    - `level`, `epsilon`: the constraint.
    - `z`: the shortfall plan's target; `z_max`: the largest target the constraint
      admits ([`stochplan_jax.examples.portfolio_shortfall_target`][]).
    - `value`: its `plan.value`, $\\mathrm{Var}\\,x(T)$; `bound`: Cantelli's bound on it,
      $\\frac{\\epsilon}{1 - \\epsilon}(z - \\text{level})^2$; `second_moment`: the exact
      moments' $\\mathrm{Var}\\,x(T)$ (`bound_moments`); `multiplier`: its multiplier.
    - `exact`: the exact $P(x(T) \\le \\text{level})$
      ([`stochplan_jax.examples.portfolio_shortfall_probability`][]); `mc`, `mc_se`:
      its Monte Carlo estimate and standard error.
    - `z_targets`: the frontier's targets; `cantelli`: Cantelli's bound on
      $P(x(T) \\le \\text{level})$ for each target's efficient plan,
      $\\mathrm{Var} / (\\mathrm{Var} + (z - \\text{level})^2)$; `target_exact`: the
      exact probability there (arrays over the targets).
    - `n_paths`, `dt`: the Monte Carlo run.
    """

    level: float = eqx.field(static=True)
    epsilon: float = eqx.field(static=True)
    z: float
    z_max: float
    value: float
    bound: float
    second_moment: float
    multiplier: float
    exact: float
    mc: float
    mc_se: float
    z_targets: np.ndarray
    cantelli: np.ndarray
    target_exact: np.ndarray
    n_paths: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)


def shortfall(
    targets=PORTFOLIO_TARGETS,
    *,
    level: float = SHORTFALL["level"],
    epsilon: float = SHORTFALL["epsilon"],
    n_paths: int = 10_000,
    seed: int = 0,
    dt: float = 1e-3,
    progress: bool = False,
    normals: str = "float32",
    **market,
) -> Shortfall:
    """The portfolio with the shortfall constraint $P(x(T) \\le \\text{level}) \\le
    \\epsilon$: its plan, exact moments and Monte Carlo run, and the frontier's targets.

    The plan is [`stochplan_jax.examples.portfolio_shortfall`][] (default target),
    solved with `formulation="precommitted"`; its Monte Carlo run (key `key(seed)`)
    estimates the constraint's event $x(T) > \\text{level}$ by itself (the run's
    functional `"stages[0].bounds[0]"`), so the shortfall probability is one minus it.

    **Arguments:**

    - `targets`: the frontier's targets $z$, for the per-target columns.
    - `level`, `epsilon`: the constraint.
    - `n_paths`, `seed`, `dt`, `progress`, `normals`: the Monte Carlo run, as for
      [`stochplan_jax.demo.frontier`][].
    - `market`: keyword arguments `r`, `b`, `sigma`, `T`, `x0` of the builder.

    **Returns:**

    The [`stochplan_jax.demo.Shortfall`][].
    """
    engine = EulerMaruyama(normals=normals)
    full = _market(market)
    problem = examples.portfolio_shortfall(level, epsilon, **full)
    z = float(problem.stages[0].constraint.alpha[0])
    plan = solve(problem, formulation="precommitted")
    mom = moments(plan)
    mc = monte_carlo(
        plan, jax.random.key(seed), n_paths=n_paths, dt=dt, engine=engine, progress=progress
    )
    good, good_se = mc.functionals["stages[0].bounds[0]"]
    zs = np.asarray(targets, dtype=float)
    var = examples.portfolio_frontier(zs, **full)[0]
    return Shortfall(
        level=float(level),
        epsilon=float(epsilon),
        z=z,
        z_max=examples.portfolio_shortfall_target(level, epsilon, **full),
        value=float(plan.value),
        bound=float(plan.bounds.bounds[0]),
        second_moment=float(mom.bound_moments[0]),
        multiplier=float(plan.bounds.multipliers[0]),
        exact=float(examples.portfolio_shortfall_probability(level, z, **full)),
        mc=1.0 - float(good),
        mc_se=float(good_se),
        z_targets=zs,
        cantelli=var / (var + (zs - level) ** 2),
        target_exact=examples.portfolio_shortfall_probability(level, zs, **full),
        n_paths=n_paths,
        dt=dt,
    )


def shortfall_table(short: Shortfall, market: dict | None = None) -> str:
    """The portfolio demo's shortfall table, beside the frontier's.

    **Arguments:**

    - `short`: the [`stochplan_jax.demo.Shortfall`][].
    - `market`: the market it was computed for (default: the example's).

    **Returns:**

    The table as text: per frontier target, Cantelli's bound on $P(x(T) \\le
    \\text{level})$ for its efficient plan and the exact probability, and whether the
    constraint admits it; then the shortfall plan's row: its target, variance against
    Cantelli's bound, multiplier, and $P(x(T) \\le \\text{level})$ exact and by Monte
    Carlo against $\\epsilon$.
    """
    full = _market(market or {})
    lv, eps, T = short.level, short.epsilon, full["T"]
    lines = [
        f"shortfall constraint P(x(T) <= {lv:g}) <= {eps:g} at T = {T:g} years (Cantelli: "
        f"Var x(T) <= {eps:g}/{1 - eps:g} (z - {lv:g})^2)",
        f"  {'z':>5} {'Cantelli: P <=':>15} {'exact P':>10} {'admitted':>9}",
    ]
    for z, bound, exact in zip(short.z_targets, short.cantelli, short.target_exact, strict=True):
        admitted = "yes" if bound <= eps else "no"
        lines.append(f"  {z:>5.3g} {bound:>15.4g} {exact:>10.4g} {admitted:>9}")
    lines += [
        f"the constraint admits the targets z <= z_max = {short.z_max:.6g}; the objective is "
        "Var x(T) itself,",
        "so the bound is inactive (multiplier 0) or infeasible: it selects targets, it does "
        "not move a plan",
        "",
        f"the shortfall plan (precommitted), z = z_max - 0.001; Monte Carlo {short.n_paths} "
        f"paths, dt = {short.dt:g}",
        f"  {'z':>8} {'Var x(T)':>11} {'bound':>11} {'moments':>11} {'multiplier':>10}"
        f" {'exact P':>9} {'MC P':>9} {'+- SE':>8} {'epsilon':>8}",
        f"  {short.z:>8.6g} {short.value:>11.6g} {short.bound:>11.6g}"
        f" {short.second_moment:>11.6g} {short.multiplier:>10.3g} {short.exact:>9.4g}"
        f" {short.mc:>9.4g} {short.mc_se:>8.2g} {eps:>8.3g}",
        "P: P(x(T) <= level) under the plan, exact (the log-normal law of x(T)) and by Monte "
        "Carlo;",
        "Cantelli's guarantee is conservative: the plan's probability is below epsilon",
    ]
    return "\n".join(lines)


def gates_table(example, plan: Plan, mom: Moments, mc: MonteCarlo) -> str:
    """The chance constraints of a plan: what each promises, its bound, and Monte Carlo.

    **Arguments:**

    - `example`: the [`stochplan_jax.examples.Example`][] (for its time unit).
    - `plan`, `mom`, `mc`: its plan (with `plan.bounds`), exact moments and Monte Carlo
      run (whose functionals hold each chance constraint's event).

    **Returns:**

    The table as text, a row per [`stochplan_jax.ChanceConstraint`][]: the waypoint and
    its time, the centre (its components), the radius, the promised probability, the
    second-moment bound it stands for, the exact second moment ($E|C X - \\beta|^2$ from
    `mom.bound_moments`), the multiplier, and the Monte Carlo probability of the promised
    event with its standard error. Below it, whether each Monte Carlo probability is at least the
    promised one less its standard error.
    """
    from ._bounds import ChanceConstraint

    report = plan.bounds
    lines = [
        "chance constraints: P(|C X(t_k) - c| < r) >= p, met by E|C X(t_k) - c|^2 <= bound",
        f"  {'k':>2} {'t':>5} {'centre':>13} {'radius':>7} {'promised':>8}"
        f" {'bound':>9} {'E|.|^2':>9} {'multiplier':>10} {'MC P':>8} {'+- SE':>7}",
    ]
    verdicts = []
    index = 0
    for k, stage in enumerate(plan.problem.stages):
        for j, bound in enumerate(stage.bounds):
            i, index = index, index + 1
            if not isinstance(bound, ChanceConstraint):
                continue
            label = f"stages[{k}].bounds[{j}]"
            estimate, se = (float(v) for v in mc.functionals[label])
            p = float(bound.probability)
            centre = " ".join(f"{v:>6g}" for v in np.asarray(bound.beta))
            lines.append(
                f"  {k + 1:>2} {float(stage.t1):>5g} {centre:>13} {float(bound.radius):>7.4g}"
                f" {p:>8.4g} {float(report.bounds[i]):>9.4g}"
                f" {float(mom.bound_moments[i]):>9.4g} {float(report.multipliers[i]):>10.4g}"
                f" {estimate:>8.4f} {se:>7.4f}"
            )
            met = estimate >= p - se
            verdicts.append(
                f"waypoint {k + 1} at t = {float(stage.t1):g} {example.time_unit} ({bound.bound}): "
                f"Monte Carlo {estimate:.4f} +- {se:.4f} {'>=' if met else '<'} promised {p:g} "
                "- SE: " + ("met" if met else "NOT met")
            )
    notes = [
        "bound: (1 - p) r^2 (Markov); E|.|^2: the exact moments'; MC P: the run's "
        "probability of |C X - c| < r",
    ]
    return "\n".join(lines + notes + [""] + verdicts)


def _z_score(estimate: float, exact: float, se: float) -> float:
    return (estimate - exact) / se if se > 0 else float("nan")


def frontier_table(front: Frontier, market: dict | None = None) -> str:
    """The portfolio demo's frontier tables: closed form, solver and Monte Carlo per target.

    **Arguments:**

    - `front`: the [`stochplan_jax.demo.Frontier`][].
    - `market`: the market it was computed for (default: the example's).

    **Returns:**

    The tables as text. Per target: the closed-form variance, `plan.value` and their
    relative difference; the Monte Carlo variance and mean of $x(T)$ with standard
    errors and scores (Monte Carlo minus the closed form or the target, in standard
    errors), and the Monte Carlo hitting probability. Then the two-waypoint plans
    against the composed closed form.
    """
    full = _market(market or {})
    lines = [
        f"efficient frontier: min Var x(T) subject to E x(T) = z (T = {full['T']:g} years, "
        f"x0 = {full['x0']:g}, kappa = {front.kappa:.6g})",
        f"  {'z':>5} {'closed form':>15} {'plan.value':>15} {'rel. diff':>10}",
    ]
    for z, exact, value in zip(front.z, front.exact, front.value, strict=True):
        rel = abs(value - exact) / exact
        lines.append(f"  {z:>5.3g} {exact:>15.10g} {value:>15.10g} {rel:>10.1e}")
    lines += [
        "",
        f"Monte Carlo: {front.n_paths} paths per target, Euler-Maruyama, dt = {front.dt:g}; "
        "score = (MC - exact) / SE",
        f"  {'z':>5} {'Var x(T)':>10} {'+- SE':>8} {'score':>6} {'E x(T)':>9} {'+- SE':>8}"
        f" {'score':>6} {'P(hit)':>7} {'+- SE':>7}",
    ]
    for k, z in enumerate(front.z):
        lines.append(
            f"  {z:>5.3g} {front.mc_var[k]:>10.5g} {front.mc_var_se[k]:>8.2g}"
            f" {_z_score(front.mc_var[k], front.exact[k], front.mc_var_se[k]):>+6.2f}"
            f" {front.mc_mean[k]:>9.6g} {front.mc_mean_se[k]:>8.2g}"
            f" {_z_score(front.mc_mean[k], z, front.mc_mean_se[k]):>+6.2f}"
            f" {front.hit[k]:>7.4f} {front.hit_se[k]:>7.4f}"
        )
    lines += [
        "P(hit): the discounted wealth reaches the discounted target by T (on the grid);",
        f"exact in continuous time {front.hit_exact:.4f} for every z; Li & Zhou's universal "
        "lower bound 0.8072",
        "",
        "two waypoints (stagewise): E x(T/2) = z_mid = sqrt(x0 z), then E x(T) = z",
        f"  {'z':>5} {'z_mid':>8} {'plan.value':>15} {'composed':>15} {'rel. diff':>10}"
        f" {'one target':>11} {'best z_mid':>11}",
    ]
    for k, z in enumerate(front.z):
        value, exact = front.mid_value[k], front.mid_exact[k]
        lines.append(
            f"  {z:>5.3g} {front.z_mid[k]:>8.5g} {value:>15.10g} {exact:>15.10g}"
            f" {abs(value - exact) / exact:>10.1e} {front.exact[k]:>11.6g}"
            f" {front.best_mid_exact[k]:>11.6g}"
        )
    ratio = 1 + np.exp(-front.kappa * full["T"] / 2)
    lines += [
        "composed: the closed form on each half; best z_mid: the least variance over z_mid,",
        f"(1 + e^(-kappa T/2)) = {ratio:.4f} times one target's",
    ]
    return "\n".join(lines)


# the nonlinear examples' demos: the paths of each plan's run unless given (the
# chemostat's comparison and correction simulate 24 h at the demo's step, five runs or
# more: see `nonlinear_runs`), the saved paths kept for the figures, and the most points
# of their time grid kept
NONLINEAR_PATHS = 4000
_NONLINEAR_SAVED = 200
_FIGURE_POINTS = 480
# the iterations allowed to the nonlinear solves (the chemostat converges in 44, the
# unicycle in 39: the iteration is Gauss-Newton, linear)
_MAX_ITERATIONS = 100


class NonlinearDemo(eqx.Module):
    """A nonlinear example's plans simulated on the nonlinear SDE itself.

    **Fields:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `plans`: `{label: plan}`, each a [`stochplan_jax.NonlinearPlan`][]: `"nonlinear"`
      (by [`stochplan_jax.solve_nonlinear`][], its nominal on the waypoints),
      `"corrected"` (the plan of [`stochplan_jax.correct_mean`][], its mean on them)
      and, for the chemostat, `"linearised"` (the plan of the deviation problem at the
      steady state, `max_iterations=0`).
    - `runs`: `{label: MonteCarlo}`, one [`stochplan_jax.MonteCarlo`][] per plan, all
      on the same paths (key `key(seed)`: common random numbers); the runs of the
      figure's plans keep saved paths on a coarser time grid.
    - `correction`: the [`stochplan_jax.MeanCorrection`][], on paths of its own (key
      `key(seed + 1)`), so that the corrected plan's miss in `runs` is an independent
      check.
    - `n_paths`, `dt`, `seed`: the runs.
    - `engine`: the engine's name.
    """

    problem: NonlinearProblem
    plans: dict[str, NonlinearPlan]
    runs: dict[str, MonteCarlo]
    correction: MeanCorrection
    n_paths: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    seed: int = eqx.field(static=True)
    engine: str = eqx.field(static=True)


def _coarse_paths(mc: MonteCarlo) -> MonteCarlo:
    """The run with its saved paths on every `stride`-th step (a divisor of the steps,
    at most `_FIGURE_POINTS` points kept): a figure's resolution, not the run's."""
    if mc.paths is None:
        return mc
    steps = mc.paths.u.shape[1]
    stride = max(1, steps // _FIGURE_POINTS)
    while steps % stride:
        stride -= 1
    paths = mc.paths
    coarse = SavedPaths(paths.t[::stride], paths.x[:, ::stride], paths.u[:, ::stride])
    return eqx.tree_at(lambda m: m.paths, mc, coarse)


def nonlinear_runs(
    problem: NonlinearProblem,
    plans: dict[str, NonlinearPlan],
    *,
    n_paths: int,
    seed: int,
    dt: float,
    engine: AbstractEngine,
    saved: tuple[str, ...] = (),
    progress: bool = False,
    log: Callable[[str], None] = print,
) -> NonlinearDemo:
    """Correct a nonlinear plan's mean, then simulate every plan on the same paths.

    [`stochplan_jax.correct_mean`][] shifts the targets of `plans["nonlinear"]` on
    `n_paths` paths of key `key(seed + 1)`; then each plan, the corrected one included,
    is simulated on the nonlinear SDE on the `n_paths` paths of key `key(seed)`.

    **Arguments:**

    - `problem`: the [`stochplan_jax.NonlinearProblem`][].
    - `plans`: `{label: NonlinearPlan}` with a `"nonlinear"` plan to correct.
    - `n_paths`, `seed`, `dt`, `engine`, `progress`: the runs.
    - `saved`: the labels whose runs keep saved paths (for the figures), the corrected
      plan's `"corrected"` among them if wanted.
    - `log`: called with each progress line.

    **Returns:**

    The [`stochplan_jax.demo.NonlinearDemo`][].
    """
    log(f"  correct_mean: the targets shifted by Monte Carlo, {n_paths} paths, seed {seed + 1} ...")
    correction = correct_mean(
        plans["nonlinear"],
        jax.random.key(seed + 1),
        n_paths=n_paths,
        dt=dt,
        engine=engine,
        options={"max_iterations": _MAX_ITERATIONS},
    )
    plans = {**plans, "corrected": correction.plan}
    runs = {}
    for label, plan in plans.items():
        log(f"  Monte Carlo of the {label} plan on the nonlinear SDE, {n_paths} paths ...")
        keep = min(_NONLINEAR_SAVED, n_paths) if label in saved else 0
        mc = monte_carlo(
            plan,
            jax.random.key(seed),
            n_paths=n_paths,
            dt=dt,
            engine=engine,
            save_paths=keep,
            progress=progress,
        )
        runs[label] = _coarse_paths(mc)
    return NonlinearDemo(problem, plans, runs, correction, n_paths, dt, seed, engine.name)


def _solved(plan) -> str:
    """How a nonlinear solve ended: its iterations, last step and residual."""
    h = plan.history
    if plan.iterations == 0:
        return "0 iterations (the plan around its first nominal)"
    step, residual = float(h.step[-1]), float(h.residual[-1])
    ok = plan.result == RESULTS.successful
    verdict = "converged" if ok else f"not converged: {RESULTS[plan.result]}"
    return (
        f"{plan.iterations} iterations, {verdict}; last step {step:.1e}, "
        f"waypoint residual {residual:.1e}"
    )


def nonlinear_table(result: NonlinearDemo, time_unit: str, output_names, title: str) -> str:
    """The nonlinear demos' table: each plan's miss of the mean at each waypoint, and its
    expected cost, by Monte Carlo on the nonlinear SDE.

    **Arguments:**

    - `result`: the [`stochplan_jax.demo.NonlinearDemo`][].
    - `time_unit`: the unit of $t$.
    - `output_names`: a name for each row of the constraints' outputs (`("X",)`).
    - `title`: the table's first line.

    **Returns:**

    The table as text. Per plan its solve. Then per waypoint $k$ and output $i$: the
    target $\\alpha_k$ and, for each plan, the miss $E\\{C_k X(t_k)\\} - \\alpha_k$ with
    its standard error (all plans on the same paths). Then per plan its `value` (the
    expected cost of its linear model) and the Monte Carlo expected cost on the
    nonlinear SDE with its standard error. Last, the correction's rounds (on paths of
    its own: the corrected plan's miss above is an independent check of it; its
    standard error does not count the error of the correction's own estimate, of the
    same size at equal paths).
    """
    labels = list(result.plans)
    problem = result.problem
    lines = [title]
    for label, plan in result.plans.items():
        lines.append(f"  {label}: {_solved(plan)}")
    lines += [
        f"Monte Carlo: {result.n_paths} paths per plan, {result.engine}, dt = {result.dt:g} "
        f"{time_unit}, the same paths for every plan (seed {result.seed})",
        f"miss of the mean at each waypoint, E{{C X(t_k)}} - target, +- SE (the plans: "
        f"{', '.join(labels)})",
        f"  {'k':>2} {'t':>5} {'out':>4} {'target':>9}"
        + "".join(f" {label[:11]:>11} {'+- SE':>8}" for label in labels),
    ]
    for k, stage in enumerate(problem.stages):
        if stage.constraint is None:
            continue
        alpha = np.asarray(stage.constraint.alpha)
        for i, name in enumerate(output_names):
            row = f"  {k + 1:>2} {float(stage.t1):>5g} {name:>4} {alpha[i]:>9.6g}"
            for label in labels:
                mc = result.runs[label]
                miss, se = np.asarray(mc.residuals[k])[i], np.asarray(mc.output_mean_stderr[k])[i]
                row += f" {miss:>+11.3e} {se:>8.1e}"
            lines.append(row)
    lines += [
        "expected cost: the plan's value (its linear model) and on the nonlinear SDE",
        f"  {'plan':<11} {'value':>12} {'MC cost':>12} {'+- SE':>8}",
    ]
    for label in labels:
        mc = result.runs[label]
        lines.append(
            f"  {label:<11} {float(result.plans[label].value):>12.7g}"
            f" {float(mc.cost_mean):>12.7g} {float(mc.cost_stderr):>8.2g}"
        )
    corr = result.correction
    rounds = len(corr.miss) - 1
    verdict = "converged" if corr.converged else "NOT converged"
    lines += [
        f"the mean correction on paths of its own (seed {result.seed + 1}): {rounds} "
        f"round{'s' if rounds != 1 else ''}, {verdict} (within 0.5 SE)",
        *("  " + row for row in str(corr).splitlines()),
    ]
    return "\n".join(lines)


def nonlinear_chemostat(
    *,
    n_paths: int = NONLINEAR_PATHS,
    seed: int = 1,
    dt: float = 1e-3,
    progress: bool = False,
    normals: str = "float32",
    log: Callable[[str], None] = print,
    **params,
) -> NonlinearDemo:
    """The chemostat's linearised and nonlinear plans on the nonlinear Monod model.

    The model is `stochplan_jax.examples.chemostat(nonlinear=True)`. Its plans: the
    linearised one (`solve_nonlinear(problem, nominal=chemostat_start(),
    max_iterations=0)`, the plan of [`stochplan_jax.examples.chemostat`][] around the
    steady state), the iterated one (`solve_nonlinear` from the same start) and that
    one mean-corrected ([`stochplan_jax.correct_mean`][]); each simulated on the
    nonlinear SDE by [`stochplan_jax.demo.nonlinear_runs`][].

    **Arguments:**

    - `n_paths`, `seed`, `dt`, `progress`, `normals`: the Monte Carlo runs (the
      correction's included).
    - `log`: called with each progress line.
    - `params`: keyword arguments of the builder.

    **Returns:**

    The [`stochplan_jax.demo.NonlinearDemo`][], with plans `"linearised"`,
    `"nonlinear"` and `"corrected"`; the saved paths of the first and the last.
    """
    engine = EulerMaruyama(normals=normals)
    problem = examples.chemostat(**params, nonlinear=True)
    start = examples.chemostat_start(D_star=float(problem.args["D_star"]))
    log("  the nonlinear Monod model: the linearised plan (around the steady state) ...")
    linearised = solve_nonlinear(problem, nominal=start, max_iterations=0)
    log("  the nonlinear plan (solve_nonlinear, from the steady state) ...")
    plan = solve_nonlinear(problem, nominal=start, max_iterations=_MAX_ITERATIONS)
    plans = {"linearised": linearised, "nonlinear": plan}
    runs = dict(n_paths=n_paths, seed=seed, dt=dt, engine=engine, progress=progress, log=log)
    return nonlinear_runs(problem, plans, saved=("corrected", "linearised"), **runs)


def nonlinear_unicycle(
    *,
    n_paths: int = 10_000,
    seed: int = 0,
    dt: float = 1e-3,
    progress: bool = False,
    normals: str = "float32",
    log: Callable[[str], None] = print,
    **params,
) -> NonlinearDemo:
    """The unicycle's plan, mean-corrected, on its nonlinear SDE.

    [`stochplan_jax.examples.unicycle`][] solved by `solve_nonlinear` from
    [`stochplan_jax.examples.unicycle_start`][], corrected by
    [`stochplan_jax.correct_mean`][], both simulated by
    [`stochplan_jax.demo.nonlinear_runs`][].

    **Arguments:**

    - `n_paths`, `seed`, `dt`, `progress`, `normals`: the Monte Carlo runs (the
      correction's included).
    - `log`: called with each progress line.
    - `params`: keyword arguments of the builder.

    **Returns:**

    The [`stochplan_jax.demo.NonlinearDemo`][], with plans `"nonlinear"` and
    `"corrected"`, the saved paths of both.
    """
    engine = EulerMaruyama(normals=normals)
    problem = examples.unicycle(**params)
    log("  solve_nonlinear: successive linearisation from straight ahead at unit speed ...")
    start = examples.unicycle_start()
    plan = solve_nonlinear(problem, nominal=start, max_iterations=_MAX_ITERATIONS)
    runs = dict(n_paths=n_paths, seed=seed, dt=dt, engine=engine, progress=progress, log=log)
    return nonlinear_runs(problem, {"nonlinear": plan}, saved=("nonlinear", "corrected"), **runs)


def run_demo(
    name: str = "robot",
    *,
    n_paths: int = 10_000,
    seed: int = 0,
    outdir: str | Path = "stochplan-demo",
    log: Callable[[str], None] = print,
    progress: bool = True,
    normals: str = "float32",
    dt: float | None = None,
    nonlinear_paths: int | None = None,
) -> Demo:
    """Solve a worked example, compute its exact moments, check them by Monte Carlo, draw it.

    **Arguments:**

    - `name`: `"robot"` (paper Sec. 4), `"gates"` (the robot with a chance constraint
      at each waypoint, [`stochplan_jax.examples.robot_gates`][], solved precommitted;
      adds [`stochplan_jax.demo.gates_table`][]), `"investment"` (Sec. 3),
      `"chemostat"` (ours; adds the linearised and the nonlinear plans on the nonlinear
      Monod model, [`stochplan_jax.demo.nonlinear_chemostat`][], and their figure
      `chemostat-nonlinear.png`), `"portfolio"` (Zhou and Li 2000, our market; adds the
      efficient frontier of [`stochplan_jax.demo.frontier`][], a plan and a Monte Carlo
      run per target, and the shortfall plan of [`stochplan_jax.demo.shortfall`][]) or
      `"unicycle"` (ours, nonlinear: [`stochplan_jax.demo.nonlinear_unicycle`][], its
      plan before and after the mean correction on the nonlinear SDE; no exact
      moments).
    - `n_paths`: the number of Monte Carlo paths.
    - `seed`: the Monte Carlo seed.
    - `outdir`: where to write `{name}.png`.
    - `log`: called with each progress line and, at the end, the table.
    - `progress`: show the Monte Carlo progress bar.
    - `normals`: the precision of the Monte Carlo's normals, `"float32"` (the default)
      or `"float64"` (the generator of earlier versions), as for
      [`stochplan_jax.EulerMaruyama`][].
    - `dt`: the Monte Carlo step; None: the example's `dt` (1e-3 for all six, the
      default step of every command of the CLI).
    - `nonlinear_paths`: the paths of each run of the chemostat's nonlinear comparison
      (its correction's and each plan's: five runs or more of 24 h); None:
      `min(n_paths, NONLINEAR_PATHS)` (4000); 0: no comparison, the linearised demo
      alone. Ignored by the other examples.

    **Returns:**

    The [`stochplan_jax.demo.Demo`][].
    """
    if name not in DEMOS:
        raise ValueError(f"`name` must be one of {DEMOS}; got {name!r}.")
    check_n_paths(n_paths, least=2)  # the figures' standard-error bands need two paths
    if nonlinear_paths is None:
        nonlinear_paths = min(n_paths, NONLINEAR_PATHS)
    integral = isinstance(nonlinear_paths, (int, np.integer)) and not isinstance(
        nonlinear_paths, bool
    )
    if not (integral and (nonlinear_paths == 0 or 2 <= nonlinear_paths <= 2**62)):
        raise ValueError(
            "`nonlinear_paths` must be 0 (no nonlinear comparison) or an integer from 2 to "
            f"2**62; got {nonlinear_paths!r}."
        )
    engine = EulerMaruyama(normals=normals)  # checked before any work
    from . import plot  # matplotlib only when a figure is drawn

    plot.require_matplotlib()  # a missing extra ends the demo here, before the work

    example = examples.example(name)
    if dt is not None:
        example = dataclasses.replace(example, dt=dt)
    problem = example.problem
    log(f"demo: {example.title}")
    out = Path(outdir)
    if name == "unicycle":
        return _unicycle_demo(example, n_paths, seed, out, log, progress, engine)
    log("  solving the backward sweep (Riccati, multiplier and Gramian ODEs) ...")
    if name == "gates":  # the bounds' multipliers: exact in the precommitted formulation
        log("  and the chance constraints' multipliers (precommitted, by Newton) ...")
        plan = solve(problem, formulation="precommitted")
    else:
        plan = solve(problem)
    log("  exact closed-loop moments ...")
    ts = np.linspace(float(problem.t0), float(problem.stages[-1].t1), 121)
    mom = moments(plan, ts)
    functionals = None
    if name == "portfolio":  # the functional of the frontier's runs: one compiled program
        functionals = {"hit": examples.portfolio_target_hit(PORTFOLIO_TARGETS)}
    log(f"  Monte Carlo, {n_paths} paths, {engine.name}, dt = {example.dt:g} ...")
    mc = monte_carlo(
        plan,
        jax.random.key(seed),
        n_paths=n_paths,
        dt=example.dt,
        save_paths=min(_SAVED[name], n_paths),
        progress=progress,
        functionals=functionals,
        engine=engine,
    )
    table = comparison_table(example, plan, mom, mc)
    if name == "gates":
        table += "\n\n" + gates_table(example, plan, mom, mc)
    front = short = None
    if name == "portfolio":
        count = len(PORTFOLIO_TARGETS)
        log(f"  the efficient frontier: {count} targets, a plan and a Monte Carlo run each ...")
        front = frontier(
            n_paths=n_paths, seed=seed + 1, dt=example.dt, progress=progress, normals=normals
        )
        table += "\n\n" + frontier_table(front)
        log("  the shortfall constraint: its plan (precommitted) and a Monte Carlo run ...")
        short = shortfall(
            n_paths=n_paths,
            seed=seed + 1 + count,
            dt=example.dt,
            progress=progress,
            normals=normals,
        )
        table += "\n\n" + shortfall_table(short)
    log("  drawing the figure ...")
    out.mkdir(parents=True, exist_ok=True)
    fig = plot.figure(example, mom, mc, frontier=front, shortfall=short)
    path = out / f"{name}.png"
    fig.savefig(path, dpi=110)
    plot.close(fig)
    figures, result = (str(path),), None
    if name == "chemostat" and nonlinear_paths:
        result = nonlinear_chemostat(
            n_paths=nonlinear_paths,
            seed=seed + 1,
            dt=example.dt,
            progress=progress,
            normals=normals,
            log=log,
        )
        log("  drawing the nonlinear comparison's figure ...")
        fig = plot.chemostat_nonlinear_figure(example, result)
        second = out / f"{name}-nonlinear.png"
        fig.savefig(second, dpi=110)
        plot.close(fig)
        figures += (str(second),)
        title = (
            "the nonlinear Monod model (examples.chemostat(nonlinear=True)): the linearised plan "
            "against the nonlinear one"
        )
        table += "\n\n" + nonlinear_table(result, example.time_unit, ("X",), title)
        table += f"\nthe comparison's figure: {second}"
    return Demo(example, plan, mom, mc, table, str(path), front, short, result, figures)


def _unicycle_demo(example, n_paths, seed, out: Path, log, progress, engine) -> Demo:
    """The unicycle's demo: [`stochplan_jax.demo.nonlinear_unicycle`][], its table and
    figure."""
    from . import plot

    result = nonlinear_unicycle(
        n_paths=n_paths,
        seed=seed,
        dt=example.dt,
        progress=progress,
        normals=engine.normals,
        log=log,
    )
    title = "the unicycle (examples.unicycle) on its nonlinear SDE: before and after correct_mean"
    table = nonlinear_table(result, example.time_unit, ("p_x", "p_y"), title)
    table += "\n\n" + "\n".join(textwrap.wrap("Note: " + example.note, 88))
    log("  drawing the figure ...")
    out.mkdir(parents=True, exist_ok=True)
    fig = plot.unicycle_figure(example, result)
    path = out / "unicycle.png"
    fig.savefig(path, dpi=110)
    plot.close(fig)
    plan, mc = result.plans["corrected"], result.runs["corrected"]
    return Demo(example, plan, None, mc, table, str(path), nonlinear=result, figures=(str(path),))
