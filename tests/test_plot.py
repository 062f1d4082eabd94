"""The general plots' arguments, and the pieces of the figures that need no plan."""

import sys

import matplotlib
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax import examples, plot

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def problem():
    return examples.investment()  # two states, two controls, a constraint on V - P


def test_without_matplotlib_a_figure_names_the_extra_that_installs_it(monkeypatch):
    # matplotlib hidden: None in sys.modules makes its import fail, as if not installed;
    # every figure reaches matplotlib through the one helper that `close` calls too
    for name in ("matplotlib", "matplotlib.pyplot"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'stochplan_jax\[demo\]'"):
        plot.close(None)
    with pytest.raises(ModuleNotFoundError, match=r"the `demo` extra"):
        plot.require_matplotlib()


def test_general_plots_refuse_bad_arguments_by_name(problem):
    with pytest.raises(ValueError, match=r"`outputs` must be state indices in 0..1 .*got \(0, 2\)"):
        plot.mean_path_plot(problem, None, outputs=(0, 2))
    with pytest.raises(ValueError, match=r"`outputs` must be state indices in 0..1 .*got \[-1\]"):
        plot.time_plot(problem, None, outputs=[-1])
    with pytest.raises(ValueError, match=r"\(q, 2\) matrix whose rows are outputs; got \[\[1.0"):
        plot.time_plot(problem, None, outputs=[[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="`outputs` must name two outputs .*; got 1"):
        plot.mean_path_plot(problem, None, outputs=(1,))
    with pytest.raises(ValueError, match=r"`plane` must be state indices in 0..1"):
        plot.overview_figure(problem, None, plane=(0, 3))
    with pytest.raises(
        ValueError, match=r"`state_names` must be 2 strings, one per state; got \['P'\]"
    ):
        plot.time_plot(problem, None, state_names=["P"])
    with pytest.raises(ValueError, match="`control_names` must be 2 strings, one per control"):
        plot.time_plot(problem, None, control_names="u")
    with pytest.raises(ValueError, match=r"`controls` must be control indices in 0..1; got \(2,\)"):
        plot.time_plot(problem, None, controls=(2,))
    with pytest.raises(ValueError, match="`sigma` must be a positive number; got 0"):
        plot.mean_path_plot(problem, None, sigma=0)
    with pytest.raises(ValueError, match="`mc_band` must be 'spread', 'stderr' or None"):
        plot.time_plot(problem, None, mc_band="std")
    with pytest.raises(
        ValueError, match=r"`mom` must be the Moments of this problem .*got NoneType"
    ):
        plot.time_plot(problem, None)
    with pytest.raises(ValueError, match="`plan` must be a stochplan_jax.Plan, a Problem or an"):
        plot.time_plot("robot", None)


def test_targets_and_labels_come_from_the_problem(problem):
    """A constrained combination is a target where the output lies in C's row space."""
    rows = np.array([[-1.0, 1.0], [1.0, 0.0]])  # V - P (constrained), P (not)
    alpha = [float(s.constraint.alpha[0]) for s in problem.stages]
    assert [plot._target(s, rows[0], 0.0) for s in problem.stages] == pytest.approx(alpha)
    assert [plot._target(s, 2 * rows[0], 5.0) for s in problem.stages] == pytest.approx(
        [2 * a + 5.0 for a in alpha]
    )
    assert plot._target(problem.stages[0], rows[1], 0.0) is None
    kind, (a, b, v) = plot._plane_target(problem.stages[0], np.eye(2), np.zeros(2))
    assert kind == "line" and (a, b) == pytest.approx((1.0, -1.0)) and v == pytest.approx(-alpha[0])
    robot = examples.robot()
    plane = np.eye(4)[[0, 2]]
    assert plot._plane_target(robot.stages[1], plane, np.zeros(2)) == ("point", (-1.0, 5.0))
    assert plot._combination((1.0, 1.0), ("x", "y")) == "x + y"
    assert plot._combination((-1.0, 0.5), ("P", "V")) == "-P + 0.5 V"
    assert plot._source(problem).state_names == ("x1", "x2")
    assert plot._source(problem).control_names == ("u1", "u2")
    assert plot._source(examples.example("investment")).state_names[0] == "P, principal ($)"


def test_where_names_runs_of_grid_times_never_a_degenerate_interval():
    ts = np.linspace(0.0, 30.0, 121)
    mask = np.zeros(121, bool)
    mask[80] = True  # t = 20 alone: the old note read "t in [20, 20]"
    assert plot._where(ts, mask) == "t = 20"
    mask[100:105] = True
    assert plot._where(ts, mask) == "t = 20, t in [25, 26]"
    fine = np.linspace(29.70, 29.74, 5)  # ends that print alike at three digits
    assert plot._where(fine, np.ones(5, bool)) == "t = 29.7"
    assert plot._where(ts, np.zeros(121, bool)) == "nowhere"


def test_a_users_problem_under_a_worked_examples_name_gets_the_general_figure(problem):
    robot = examples.example("robot")
    assert plot._worked_example(robot) == "robot"
    assert plot._worked_example(examples.example("chemostat")) == "chemostat"
    mine = examples.Example(
        problem, "robot", "mine", "s", ("a", "b"), ("c", "d"), (0.0,) * 2, (0.0,) * 2, 1e-2
    )
    assert plot._worked_example(mine) is None
    assert plot._worked_example(problem) is None


def test_example_names_its_models_deviations_from_the_operating_point():
    chemostat = examples.example("chemostat")
    X, S = chemostat.state_offset
    assert chemostat.state_names == (f"biomass X - {X:.4g} (g/L)", f"substrate S - {S:.4g} (g/L)")
    assert chemostat.control_names == ("dilution rate D - 0.3 (1/h)",)
    robot = examples.example("robot")
    assert robot.state_names == robot.state_labels  # no offset: the label itself
    assert sp.examples.example("portfolio").control_names[0] == "u1, amount in stock 1"
