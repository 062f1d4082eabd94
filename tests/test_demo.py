"""`stochplan demo`: runs end to end, writes its figure, prints the library's numbers."""

import pytest

import stochplan_jax as sp
from stochplan_jax import cli
from stochplan_jax.demo import run_demo


def _printed_value(printed: str, label: str) -> list[float]:
    line = next(ln for ln in printed.splitlines() if ln.strip().startswith(label))
    return [float(v) for v in line.split(label, 1)[1].replace("+-", " ").split()]


@pytest.mark.parametrize("name", ["robot", "investment", "chemostat"])
def test_demo_runs_and_prints_the_librarys_numbers(name, tmp_path, capsys):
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


def test_run_demo_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="`name` must be one of"):
        run_demo("pendulum", outdir=tmp_path)
    with pytest.raises(ValueError, match="`n_paths` must be an integer >= 2; got 1"):
        run_demo("robot", n_paths=1, outdir=tmp_path)
    with pytest.raises(ValueError, match=r"`EulerMaruyama\(normals=...\)` must be one of"):
        run_demo("robot", normals="float16", outdir=tmp_path)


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
