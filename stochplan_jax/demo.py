"""The main job: solve a worked example, check it by Monte Carlo, write its figure.

`stochplan demo [robot|investment|chemostat]` is this module's
[`stochplan_jax.demo.run_demo`][]; notebooks may call it too.
"""

import textwrap
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from . import examples
from ._moments import Moments, moments
from ._monte_carlo._run import MonteCarlo, monte_carlo
from ._solution import Plan
from ._sweep import solve

DEMOS = ("robot", "investment", "chemostat")
# full paths kept for the figure: the investment's and the chemostat's mean-path panels
# average them (the chemostat's grid has 24,000 steps, so fewer)
_SAVED = {"robot": 100, "investment": 1000, "chemostat": 200}


class Demo(eqx.Module):
    """What [`stochplan_jax.demo.run_demo`][] computed.

    **Fields:**

    - `example`: the [`stochplan_jax.examples.Example`][].
    - `plan`, `moments`, `monte_carlo`: its plan, exact moments on a time grid, and the
      Monte Carlo run (with saved paths).
    - `table`: the printed comparison of exact and Monte Carlo numbers.
    - `figure`: the path of the PNG written.
    """

    example: examples.Example
    plan: Plan
    moments: Moments
    monte_carlo: MonteCarlo
    table: str = eqx.field(static=True)
    figure: str = eqx.field(static=True)


def _row(label: str, exact: float, mc: float | None = None, se: float | None = None) -> str:
    if mc is None:
        return f"  {label:<34} {exact:>14.6g}"
    z = (mc - exact) / se if se > 0 else float("nan")
    return f"  {label:<34} {exact:>14.6g} {mc:>14.6g} +- {se:<10.2g} {z:>+6.2f}"


def comparison_table(example, plan: Plan, mom: Moments, mc: MonteCarlo) -> str:
    """The demo's table: exact numbers against Monte Carlo, with standard errors.

    **Arguments:**

    - `example`: the [`stochplan_jax.examples.Example`][].
    - `plan`, `mom`, `mc`: its plan, exact moments and Monte Carlo run.

    **Returns:**

    The table as text: the value, the expected cost, and per waypoint each constrained
    output's residual $E\\{C X\\} - \\alpha$ and variance. The z column is (Monte Carlo
    minus exact) in standard errors; it includes the Euler scheme's O(dt) bias.
    """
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
    if example.note:
        lines += ["", *textwrap.wrap("Note: " + example.note, 88)]
    return "\n".join(lines)


def run_demo(
    name: str = "robot",
    *,
    n_paths: int = 10_000,
    seed: int = 0,
    outdir: str | Path = "stochplan-demo",
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> Demo:
    """Solve a worked example, compute its exact moments, check them by Monte Carlo, draw it.

    **Arguments:**

    - `name`: `"robot"` (paper Sec. 4), `"investment"` (Sec. 3) or `"chemostat"` (ours).
    - `n_paths`: the number of Monte Carlo paths.
    - `seed`: the Monte Carlo seed.
    - `outdir`: where to write `{name}.png`.
    - `log`: called with each progress line and, at the end, the table.
    - `progress`: show the Monte Carlo progress bar.

    **Returns:**

    The [`stochplan_jax.demo.Demo`][].
    """
    if name not in DEMOS:
        raise ValueError(f"`name` must be one of {DEMOS}; got {name!r}.")
    if isinstance(n_paths, bool) or not isinstance(n_paths, int) or n_paths < 2:
        # the figures' standard-error bands need two saved paths at least
        raise ValueError(f"`n_paths` must be an integer >= 2; got {n_paths!r}.")
    from . import plot  # matplotlib only when a figure is drawn

    example = examples.example(name)
    problem = example.problem
    log(f"demo: {example.title}")
    log("  solving the backward sweep (Riccati, multiplier and Gramian ODEs) ...")
    plan = solve(problem)
    log("  exact closed-loop moments ...")
    ts = np.linspace(float(problem.t0), float(problem.stages[-1].t1), 121)
    mom = moments(plan, ts)
    log(f"  Monte Carlo, {n_paths} paths, Euler-Maruyama, dt = {example.dt:g} ...")
    mc = monte_carlo(
        plan,
        jax.random.key(seed),
        n_paths=n_paths,
        dt=example.dt,
        save_paths=min(_SAVED[name], n_paths),
        progress=progress,
    )
    table = comparison_table(example, plan, mom, mc)
    log("  drawing the figure ...")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    fig = plot.figure(example, mom, mc)
    path = out / f"{name}.png"
    fig.savefig(path, dpi=110)
    plot.close(fig)
    return Demo(example, plan, mom, mc, table, str(path))
