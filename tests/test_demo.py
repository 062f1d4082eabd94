"""`stochplan demo`: runs end to end, writes its figure, prints the library's numbers."""

import sys

import pytest

import stochplan_jax as sp
from stochplan_jax import cli
from stochplan_jax.demo import run_demo


def _printed_value(printed: str, label: str) -> list[float]:
    line = next(ln for ln in printed.splitlines() if ln.strip().startswith(label))
    return [float(v) for v in line.split(label, 1)[1].replace("+-", " ").split()]


@pytest.mark.parametrize("name", ["robot", "investment", "chemostat"])
def test_demo_runs_and_prints_the_librarys_numbers(name, tmp_path, capsys, monkeypatch):
    from stochplan_jax import demo as demo_module

    # the linearised chemostat alone: its nonlinear comparison (minutes) is the extended
    # test `test_demo_chemostat_compares_the_linearised_and_the_nonlinear_plans`
    def linearised_only(*args, **kwargs):
        return run_demo(*args, **{**kwargs, "nonlinear_paths": 0})

    monkeypatch.setattr(demo_module, "run_demo", linearised_only)
    paths = 2000 if name == "chemostat" else 256
    normals = "float64" if name == "robot" else "float32"  # the option reaches the engine
    args = ["demo", name, "--paths", str(paths), "--outdir", str(tmp_path)]
    assert cli.main(args + (["--normals", normals] if name == "robot" else [])) == 0
    png = tmp_path / f"{name}.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert f"{paths} paths, EulerMaruyama(normals='{normals}')" in printed
    # the value and the exact moments, from the plain API
    example = sp.examples.example(name)
    plan = sp.solve(example.problem)
    assert f"J_0(x0) = {float(plan.value):.10g}" in printed
    exact, mc_mean, mc_se, _z = _printed_value(printed, "expected cost")
    assert exact == pytest.approx(float(sp.moments(plan).expected_cost), rel=1e-5)
    if name != "investment":  # unit volatility per year: heavy tails (see its note)
        # Monte Carlo agrees with the exact expected cost within 4 standard errors; for
        # the chemostat (2000 paths, SE 0.003) this fails with the left-point rule for
        # the running cost (bias 0.127)
        assert abs(mc_mean - exact) <= 4 * mc_se
    residual = _printed_value(printed, "output residual E{CX} - alpha")
    alpha = next(s.constraint.alpha for s in example.problem.stages if s.constraint is not None)
    assert abs(residual[0]) < 1e-9 * max(1.0, float(abs(alpha[0])))  # exact: it holds
    assert abs(residual[1]) <= 4 * residual[2]  # Monte Carlo: within 4 standard errors


def test_demo_without_matplotlib_names_the_extra_in_one_line(tmp_path, capsys, monkeypatch):
    # matplotlib hidden: None in sys.modules makes its import fail, as if not installed
    for name in ("matplotlib", "matplotlib.pyplot"):
        monkeypatch.setitem(sys.modules, name, None)
    assert cli.main(["demo", "robot", "--paths", "2", "--outdir", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert "solving" not in captured.out  # it ends before any work
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err
    assert captured.err.startswith("stochplan: error: the figures need matplotlib")
    assert "pip install 'stochplan_jax[demo]'" in captured.err
    assert "pip install '.[demo]'" in captured.err
    with pytest.raises(ModuleNotFoundError, match=r"stochplan_jax\[demo\]"):
        run_demo("robot", n_paths=2, outdir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_run_demo_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="`name` must be one of"):
        run_demo("pendulum", outdir=tmp_path)
    with pytest.raises(ValueError, match=r"`n_paths` must be an integer from 2 to 2\*\*62; got 1"):
        run_demo("robot", n_paths=1, outdir=tmp_path)
    with pytest.raises(ValueError, match=r"`EulerMaruyama\(normals=...\)` must be one of"):
        run_demo("robot", normals="float16", outdir=tmp_path)
    for bad in (1, 2.5, True):
        with pytest.raises(ValueError, match="`nonlinear_paths` must be 0 .*; got"):
            run_demo("chemostat", nonlinear_paths=bad, outdir=tmp_path)


def _texts(fig) -> str:
    """Every title, legend entry and annotation of a figure, one per line."""
    out = []
    for ax in fig.axes:
        out.append(ax.get_title())
        out += [t.get_text() for t in ax.texts]
        legend = ax.get_legend()
        out += [t.get_text() for t in legend.get_texts()] if legend else []
    return "\n".join(out)


@pytest.mark.parametrize("name", ["robot", "investment"])
def test_figures_state_the_numbers_of_the_run(name, tmp_path):
    """Titles and legends count the paths of this run, not a constant; nothing is cut off."""
    import numpy as np

    from stochplan_jax import plot

    demo = run_demo(name, n_paths=48, outdir=tmp_path, log=lambda line: None, progress=False)
    fig = plot.figure(demo.example, demo.moments, demo.monte_carlo)
    text = _texts(fig)
    plot.close(fig)
    saved = demo.monte_carlo.paths.x.shape[0]
    assert "10000" not in text and "1000 " not in text
    if name == "robot":
        assert f"mean of the {saved} saved paths (of 48)" in text
        assert "2-sigma ellipse, all 48 MC paths" in text and "(48 paths)" in text
        assert "t = 3 s" in text and "t = 6 s" in text
        assert "not constraints of the planner" in text
        ax = fig.axes[3]
        for line in ax.lines:  # every ellipse and path lies inside the panel
            x, y = (np.asarray(v, dtype=float) for v in line.get_data())
            assert y.max() <= ax.get_ylim()[1] and y.min() >= ax.get_ylim()[0]
    else:
        assert f"(48 paths, {saved} saved)" in text and f"mean of the {saved} saved paths" in text
        assert "all 48 paths at t_k" in text


def _rows_after(printed: str, marker: str) -> list[list[float]]:
    """The numeric rows of the table whose title contains `marker` (after its header)."""
    rows = []
    for line in printed.split(marker, 1)[1].splitlines()[2:]:
        tokens = line.split()
        if not tokens or not tokens[0][0].isdigit():
            break
        rows.append([float(v) for v in tokens])
    return rows


def test_demo_portfolio_prints_the_frontier_and_writes_the_figure(tmp_path, capsys):
    import numpy as np

    from stochplan_jax import plot
    from stochplan_jax.demo import PORTFOLIO_TARGETS

    assert cli.main(["demo", "portfolio", "--paths", "512", "--outdir", str(tmp_path)]) == 0
    png = tmp_path / "portfolio.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    # the value of the example's own target, and its exact moments, from the plain API
    plan = sp.solve(sp.examples.portfolio())
    assert f"J_0(x0) = {float(plan.value):.10g}" in printed
    # the closed form, written here: Var x(T) = e^{-rho T}/(1 - e^{-rho T}) (z - x0 e^{rT})^2
    excess = np.array([0.04, 0.07, 0.10])
    s = np.array([[0.15, 0.0, 0.0], [0.06, 0.20, 0.0], [0.05, 0.08, 0.30]])
    q = np.exp(-3.0 * excess @ np.linalg.solve(s @ s.T, excess))
    solved = _rows_after(printed, "efficient frontier: min Var")
    assert [row[0] for row in solved] == list(PORTFOLIO_TARGETS)
    for z, exact, value, rel in solved:
        assert exact == pytest.approx(q / (1 - q) * (z - np.exp(0.09)) ** 2, rel=1e-9)
        assert value == pytest.approx(exact, rel=1e-9) and rel < 1e-9
    simulated = _rows_after(printed, "paths per target")
    assert [row[0] for row in simulated] == list(PORTFOLIO_TARGETS)
    for (z, exact, *_), row in zip(solved, simulated, strict=True):
        _, mc_var, _, _, mc_mean, mean_se, score, hit, hit_se = row
        assert abs(mc_mean - z) <= 4 * mean_se and abs(score) <= 4  # the target mean holds
        # x(T) is heavy-tailed (kurtosis ~30), so at 512 paths the variance's standard
        # error is itself unreliable: a loose check only
        assert abs(mc_var / exact - 1) < 0.5
        assert abs(hit - 0.8105) <= 4 * hit_se + 0.01  # + the grid's discrete monitoring
    assert "Li & Zhou's universal lower bound 0.8072" in printed
    assert "two waypoints (stagewise)" in printed
    # the shortfall constraint P(x(3) <= 0.9) <= 0.05: Cantelli's bound on the variance,
    # Var x(T) <= (0.05 / 0.95) (z - 0.9)^2, against the frontier's sd c (z - e^{rT})
    c, s_ = np.sqrt(q / (1 - q)), np.sqrt(0.05 / 0.95)
    z_max = (c * np.exp(0.09) - s_ * 0.9) / (c - s_)
    assert f"z <= z_max = {z_max:.6g}" in printed
    table = printed.split("shortfall constraint P(x(T) <= 0.9) <= 0.05", 1)[1].splitlines()
    per_target = [ln.split() for ln in table[2 : 2 + len(PORTFOLIO_TARGETS)]]
    for (z, cantelli, exact, admitted), z_k in zip(per_target, PORTFOLIO_TARGETS, strict=True):
        var = q / (1 - q) * (z_k - np.exp(0.09)) ** 2
        assert float(z) == z_k and admitted == ("yes" if z_k <= z_max else "no")
        assert float(cantelli) == pytest.approx(var / (var + (z_k - 0.9) ** 2), rel=1e-3)
        assert 0 < float(exact) < float(cantelli)  # Cantelli's is a bound
    ((z, var, bound, second, w, exact, mc, se, eps),) = _rows_after(printed, "the shortfall plan")
    assert z == pytest.approx(z_max - 1e-3, abs=1e-5) and eps == 0.05
    # (z is printed to 6 digits: z - e^{rT} to 1e-4)
    assert var == pytest.approx(q / (1 - q) * (z - np.exp(0.09)) ** 2, rel=5e-4)
    assert bound == pytest.approx(0.05 / 0.95 * (z - 0.9) ** 2, rel=5e-4)
    assert second == pytest.approx(var, rel=1e-5) and var < bound and w == 0  # inactive
    assert mc <= eps + se and abs(mc - exact) <= 4 * se + 0.002  # + the Euler grid's bias

    # the figure states the numbers of its run (a second run, 64 paths)
    demo = run_demo("portfolio", n_paths=64, outdir=tmp_path, log=lambda line: None, progress=False)
    fig = plot.figure(demo.example, demo.moments, demo.monte_carlo, frontier=demo.frontier)
    text = _texts(fig)
    plot.close(fig)
    assert "Monte Carlo, 64 paths each, +- 2 SE" in text and "64 saved paths (of 64)" in text
    assert "Li & Zhou (2006) lower bound 0.8072" in text and "10000" not in text
    np.testing.assert_allclose(demo.frontier.value, demo.frontier.exact, rtol=1e-9)
    np.testing.assert_allclose(demo.frontier.mid_value, demo.frontier.mid_exact, rtol=1e-9)
    with pytest.raises(ValueError, match="`frontier` must be given for the portfolio"):
        plot.figure(demo.example, demo.moments, demo.monte_carlo)


def test_z_column_is_na_without_a_usable_standard_error():
    # `--paths 2`: a variance's standard error can come out 0 or NaN; a z against it
    # would print as nan or as an absurd number
    from stochplan_jax.demo import _row

    assert _row("cost", 1.0, 1.5, 0.25).split()[-1] == "+2.00"
    for se in (0.0, float("nan"), float("inf")):
        row = _row("cost", 1.0, 1.5, se)
        assert row.split()[-1] == "n/a"
    assert _row("value", 1.0).split() == ["value", "1"]


# -- the general plots, on the demo runs above (their programs are compiled already) --


def _lines_inside(ax) -> None:
    """Every point of every line (paths, ellipses, markers, error bars) is in the panel."""
    import matplotlib.lines
    import numpy as np

    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    for line in ax.lines:
        if isinstance(line, matplotlib.lines.AxLine) or line.get_transform() != ax.transData:
            continue  # an infinite target line, or a waypoint time's vertical line
        x, y = (np.asarray(v, dtype=float) for v in line.get_data())
        assert x.min() >= x0 and x.max() <= x1, (line.get_label(), (x.min(), x.max()), (x0, x1))
        assert y.min() >= y0 and y.max() <= y1, (line.get_label(), (y.min(), y.max()), (y0, y1))


def test_general_plots_draw_a_users_problem_with_its_names(tmp_path):
    """The investment's plan as a user's own (its file's names, no example): no robot."""
    from pathlib import Path

    import numpy as np

    from stochplan_jax import examples, plot
    from stochplan_jax._io import read_problem

    demo = run_demo(
        "investment", n_paths=48, outdir=tmp_path, log=lambda line: None, progress=False
    )
    _, problem, labels = read_problem(Path(__file__).parents[1] / "examples" / "investment.json")
    assert labels == {"state_names": ["P", "V"], "control_names": ["u1", "u2"]}
    plan, mom, mc = demo.plan, demo.moments, demo.monte_carlo
    mine = examples.Example(
        plan.problem, "robot", "mine", "years", ("P", "V"), ("u1", "u2"), (0.0,) * 2, (0.0,) * 2, 1
    )
    for fig in (plot.overview_figure(plan, mom, mc, **labels), plot.figure(mine, mom, mc)):
        text = _texts(fig)
        assert "switching line" not in text and "walls" not in text and "(-5, 1)" not in text
        assert "corridor" not in text and "x + y" not in text
        assert "target at t = 10" in text and "P - V = " in text  # the constraint V - P
        names = [ax.get_ylabel() for ax in fig.axes]
        assert names[:4] == ["P", "V", "u1", "u2"] and fig.axes[4].get_xlabel() == "P"
        for ax in fig.axes:
            _lines_inside(ax)
        plot.close(fig)
    # the constrained output: its targets, and the limits hold them and every ellipse
    fig, axes = plot.time_plot(plan, mom, mc, outputs=[[-1.0, 1.0]], controls=(), **labels)
    (targets,) = [ln for ln in axes[0].lines if ln.get_label() == "targets"]
    alpha = [float(s.constraint.alpha[0]) for s in plan.problem.stages]
    np.testing.assert_allclose(targets.get_ydata(), alpha)
    assert axes[0].get_ylabel() == "-P + V"
    _lines_inside(axes[0])
    plot.close(fig)
    fig, ax = plot.mean_path_plot(plan, mom, mc, sigma=3.0, state_names=["P", "V"])
    assert "exact 3-sigma ellipse" in _texts(fig) and ax.get_xlabel() == "P"
    _lines_inside(ax)
    plot.close(fig)
    with pytest.raises(ValueError, match="`controls` are drawn from saved Monte Carlo paths"):
        plot.time_plot(plan, mom, None, controls=(0,))
    with pytest.raises(ValueError, match=r"`axes` must be 4 matplotlib Axes .*; got 1"):
        plot.time_plot(plan, mom, mc, axes=[axes[0]])


def test_robot_figure_draws_the_saved_mean_and_the_ellipses_apart(tmp_path):
    from stochplan_jax import plot

    demo = run_demo("robot", n_paths=48, outdir=tmp_path, log=lambda line: None, progress=False)
    fig = plot.figure(demo.example, demo.moments, demo.monte_carlo)
    lines = {ln.get_label(): ln for ln in fig.axes[3].lines}
    saved = demo.monte_carlo.paths.x.shape[0]
    style = [
        (ln.get_color(), ln.get_linestyle())
        for ln in (
            lines[f"mean of the {saved} saved paths (of 48)"],
            lines["2-sigma ellipse, all 48 MC paths"],
            lines["exact mean"],
            lines["exact 2-sigma ellipse"],
        )
    ]
    assert len(set(style)) == 4, style  # four curves, four looks
    text = _texts(fig)
    assert "start (-5, 1)" in text and "target at t = 3 s: x + y = 0" in text
    for ax in (fig.axes[0], fig.axes[1], fig.axes[3]):
        _lines_inside(ax)
    plot.close(fig)


def test_investment_estimate_panel_stays_readable_under_an_extreme_path(tmp_path):
    """One saved path 50 times larger after t = 24 (a heavy tail) must not flatten E{Y}."""
    import re

    import equinox as eqx
    import numpy as np

    from stochplan_jax import plot

    demo = run_demo(
        "investment", n_paths=48, outdir=tmp_path, log=lambda line: None, progress=False
    )
    mc = demo.monte_carlo
    t = np.asarray(mc.paths.t)
    x = np.asarray(mc.paths.x).copy()
    x[0, t > 24] *= 50.0
    mc = eqx.tree_at(lambda r: r.paths.x, mc, x)
    fig = plot.figure(demo.example, demo.moments, mc)
    ax = fig.axes[1]
    # what the panel is about: the exact mean, and the run's estimates at the waypoints
    ey = np.asarray(demo.moments.ts_mean) @ [-1.0, 1.0]
    est = np.array([float(m[0]) for m in mc.output_mean])
    se = np.array([float(s[0]) for s in mc.output_mean_stderr])
    keep = np.concatenate([ey, est - 2 * se, est + 2 * se]) / 1e3
    lo, hi = ax.get_ylim()
    assert lo <= keep.min() and hi >= keep.max()  # they all fit
    assert hi - lo < 1.5 * (keep.max() - keep.min())  # and the band does not flatten them
    text = _texts(fig)
    assert "leave the panel at" in text
    for a, b in re.findall(r"\[([-+.e\d]+), ([-+.e\d]+)\]", text):
        assert a != b, text  # never "t in [20, 20]"
    plot.close(fig)


def test_demo_prints_the_chemostats_state_as_deviations(tmp_path, capsys, monkeypatch):
    """The plan's means are of the model's state, the deviation from the operating point."""
    from stochplan_jax import demo as demo_module

    example = sp.examples.example("chemostat")
    plan = sp.solve(example.problem)
    mom = sp.moments(plan)

    def fake_run_demo(name, **kwargs):  # the printing only: no Monte Carlo, no figure
        return demo_module.Demo(example, plan, mom, None, "(table)", str(tmp_path / "c.png"))

    monkeypatch.setattr(demo_module, "run_demo", fake_run_demo)
    assert cli.main(["demo", "chemostat", "--outdir", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    X = example.state_offset[0]
    assert f"biomass X - {X:.4g} (g/L)=-1," in printed  # E{X(12)} - X* = -1
    assert "biomass X (g/L)=-1" not in printed


def test_the_comparison_table_ends_with_the_monte_carlo_check():
    """The table states the verdict of `check_monte_carlo`, and a warning when flagged."""
    import textwrap

    import equinox as eqx
    import jax
    import numpy as np

    from stochplan_jax.demo import comparison_table

    example = sp.examples.example("robot")
    plan = sp.solve(example.problem)
    mom = sp.moments(plan, np.linspace(0.0, 6.0, 121))  # the demo's run (figure test, 48 paths)
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=48, dt=example.dt, save_paths=48,
                        engine=sp.EulerMaruyama(normals="float32"))
    for run in (mc, eqx.tree_at(lambda m: m.cost_mean, mc, mc.cost_mean + 9 * mc.cost_stderr)):
        check = sp.check_monte_carlo(run, mom, warn=False)
        table = comparison_table(example, plan, mom, run)
        verdict = ("warning: " if check.flagged else "check: ") + check.message
        assert "\n".join(textwrap.wrap(verdict, 88, subsequent_indent="  ")) in table
    assert check.flagged and "expected cost" in check.message and "\nwarning: " in table


# -- the chance constraints: the robot through its gates, the portfolio's shortfall --


@pytest.mark.extended
def test_demo_gates_meets_each_promised_probability(tmp_path, capsys):
    """Each gate's bound is active (its exact second moment is the Markov bound, its
    multiplier positive, below the unbounded plan's second moment), and the Monte Carlo
    probability of passing within the radius is at least the promised one less its SE."""
    import numpy as np

    assert cli.main(["demo", "gates", "--paths", "400", "--outdir", str(tmp_path)]) == 0
    png = tmp_path / "gates.png"
    assert png.exists() and png.stat().st_size > 20_000
    printed = capsys.readouterr().out
    assert "formulation  precommitted" in printed
    rows = _rows_after(printed, "chance constraints: P(|C X(t_k) - c| < r) >= p")
    assert [row[0] for row in rows] == [1, 2]
    problem = sp.examples.robot_gates()
    plan = sp.solve(problem, formulation="precommitted")
    assert f"J_0(x0) = {float(plan.value):.10g}" in printed
    unbounded = sp.moments(sp.solve(sp.examples.robot(), formulation="precommitted"))
    for k, row in enumerate(rows):
        # k, t, centre (2), radius, promised, bound, E|.|^2, multiplier, MC P, SE
        bound = problem.stages[k].bounds[0]
        p, r = float(bound.probability), float(bound.radius)
        assert row[1] == float(problem.stages[k].t1)
        *_, b, second, w, estimate, se = row
        assert b == pytest.approx((1 - p) * r**2, rel=1e-3)
        assert second == pytest.approx(b, rel=1e-3) and w > 0  # active
        C, c = np.asarray(bound.C), np.asarray(bound.beta)
        mean, cov = np.asarray(unbounded.mean[k + 1]), np.asarray(unbounded.cov[k + 1])
        assert np.trace(C @ cov @ C.T) + np.sum((C @ mean - c) ** 2) > 1.2 * b  # it binds
        assert row[2:6] == [*np.asarray(bound.beta), r, p]
        assert se < 0.05 and estimate >= p - se
        assert f"waypoint {k + 1} at t = {float(problem.stages[k].t1):g} s (markov): Monte" in printed
    assert "NOT met" not in printed


# -- the nonlinear examples: their plans simulated on the nonlinear SDE --


def _miss_rows(printed: str) -> list[tuple]:
    """The rows of a nonlinear demo's miss table: `(k, t, output, target, [(miss, se)])`."""
    rows = []
    lines = printed.split("miss of the mean at each waypoint", 1)[1].splitlines()
    for line in lines[2:]:
        tokens = line.split()
        if not tokens or not tokens[0].isdigit():
            break
        k, t, name, target, *pairs = tokens
        pairs = [(float(a), float(b)) for a, b in zip(pairs[::2], pairs[1::2], strict=True)]
        rows.append((int(k), float(t), name, float(target), pairs))
    return rows


def _cost_rows(printed: str) -> dict[str, list[float]]:
    """The rows of a nonlinear demo's cost table: `{plan: [value, MC cost, SE]}`."""
    rows = {}
    lines = printed.split("expected cost: the plan's value", 1)[1].splitlines()
    for line in lines[2:]:
        tokens = line.split()
        if len(tokens) != 4:
            break
        rows[tokens[0]] = [float(v) for v in tokens[1:]]
    return rows


@pytest.mark.extended
def test_demo_chemostat_compares_the_linearised_and_the_nonlinear_plans(tmp_path, capsys):
    """On the nonlinear Monod model (the same 1000 paths for every plan): the
    linearised plan misses the biomass dip by far, the corrected nonlinear plan meets
    both targets within 4 SE, and costs a third of the linearised one."""
    import numpy as np

    assert cli.main(["demo", "chemostat", "--paths", "1000", "--outdir", str(tmp_path)]) == 0
    for png in (tmp_path / "chemostat.png", tmp_path / "chemostat-nonlinear.png"):
        assert png.exists() and png.stat().st_size > 20_000
    printed = capsys.readouterr().out
    plan = sp.solve(sp.examples.chemostat())  # the linearised demo's output is kept
    assert f"J_0(x0) = {float(plan.value):.10g}" in printed
    assert "1000 paths per plan, EulerMaruyama(normals='float32'), dt = 0.001 h" in printed
    assert "the mean correction on paths of its own (seed 2): 1 round, converged" in printed
    X, _ = sp.examples.example("chemostat").state_offset
    rows = _miss_rows(printed)
    assert [(k, t, name) for k, t, name, *_ in rows] == [(1, 12.0, "X"), (2, 24.0, "X")]
    for (k, _, _, target, pairs), expected in zip(rows, (X - 1, X), strict=True):
        assert target == pytest.approx(expected, abs=1e-5)
        (lin, lin_se), (nl, _), (corr, corr_se) = pairs  # the table's order of plans
        # the corrected mean meets the target: within 4 SE of this run and the
        # correction's own (independent paths, as many: the same SE)
        assert abs(corr) <= 4 * np.sqrt(2) * corr_se
        if k == 1:  # the linearised plan misses the dip: the biomass falls further
            assert lin < -0.2 and abs(lin) > 30 * lin_se
            assert abs(nl) < 0.05
    cost = _cost_rows(printed)
    assert list(cost) == ["linearised", "nonlinear", "corrected"]
    # the linearised plan's value is the linear chemostat's (the same deviation problem)
    assert cost["linearised"][0] == pytest.approx(float(plan.value), rel=1e-6)
    (_, nl_cost, nl_se), (_, lin_cost, lin_se) = cost["nonlinear"], cost["linearised"]
    assert nl_cost < lin_cost / 2 and lin_cost - nl_cost > 10 * np.hypot(nl_se, lin_se)


@pytest.mark.extended
def test_demo_unicycle_corrects_the_mean_onto_the_waypoints(tmp_path):
    """The nominal sits on the waypoints; the corrected plan's mean meets them within
    4 SE on paths independent of the correction's; the printed numbers are the run's."""
    import numpy as np

    from stochplan_jax import plot

    lines = []
    demo = run_demo("unicycle", n_paths=2000, outdir=tmp_path, log=lines.append, progress=False)
    png = tmp_path / "unicycle.png"
    assert demo.figure == str(png) and png.exists() and png.stat().st_size > 20_000
    printed = demo.table
    result = demo.nonlinear
    plan = result.plans["nonlinear"]
    assert plan.result == sp.RESULTS.successful and demo.moments is None
    assert f"nonlinear: {plan.iterations} iterations, converged" in printed
    gates = [(1.0, [1.0, 0.5]), (2.0, [1.5, 1.5]), (3.0, [2.5, 1.5])]
    for k, (_, gate) in enumerate(gates):  # the noise-free nominal: on the waypoints
        np.testing.assert_allclose(plan.nominal.xs[k, -1, :2], gate, atol=1e-7)
    rows = _miss_rows(printed)
    assert [(k, t, name) for k, t, name, *_ in rows] == [
        (k, t, name) for k in (1, 2, 3) for t in [float(k)] for name in ("p_x", "p_y")
    ]
    for k, _, name, target, (_, (after, after_se)) in rows:
        i = ("p_x", "p_y").index(name)
        assert target == gates[k - 1][1][i]
        assert after == pytest.approx(float(result.runs["corrected"].residuals[k - 1][i]), abs=1e-6)
        # the corrected miss carries the correction's own error too (its paths are
        # independent of these): within 4 SE of the two together
        own = float(result.correction.stderr[-1][k - 1][i])
        assert abs(after) <= 4 * np.hypot(after_se, own), (k, name, after, after_se, own)
    # the last waypoint's forward miss (the path's length falls short): 6 SE before
    *_, ((before, before_se), (after, _)) = next(r for r in rows if r[:3] == (3, 3.0, "p_x"))
    assert before < -4 * before_se and abs(after) < abs(before) / 2
    cost = _cost_rows(printed)
    assert list(cost) == ["nonlinear", "corrected"]
    assert cost["nonlinear"][0] == pytest.approx(float(plan.value), rel=1e-6)
    assert "converged (within 0.5 SE)" in printed and "Note: The nominal is noise-free" in printed
    fig = plot.unicycle_figure(demo.example, result)
    text = _texts(fig)
    plot.close(fig)
    assert "waypoints at t = 1, 2, 3 s" in text and "(50 of 2000 shown)" in text
