"""`stochplan solve model.py:NAME`: a Python model file, run, and its NonlinearProblem
solved by `solve_nonlinear` (the printed value, the history and the strict JSON against
the library's own calls, the Monte Carlo of the nonlinear SDE against `sp.monte_carlo`,
the mean correction), a linear Problem in a model file solved as a problem file is, and
each bad model file refused in one line.

The jitted pieces of `solve_nonlinear` are compiled per model: its functions are static.
Each run of the file makes new functions, so the solving tests run the file (the real
loader, which every test of bad input here checks on its own) and then hand the command
the problem of one module-level load, so that they and the library's calls compile once.
"""

import json
import math
import re
import sys
import textwrap

import jax
import numpy as np
import pytest
from helpers import _cli, _one_line_error

import stochplan_jax as sp
from stochplan_jax import _model_file

# one state: dx = (-x + u - 0.1 x^3) dt + 0.05 x dZ, cost u^2, E{x(1)} = 1
MODEL = textwrap.dedent(
    """
    import jax.numpy as jnp
    import stochplan_jax as sp

    def drift(t, x, u, args):
        return -x + u - 0.1 * x**3

    def diffusion(t, x, u, args):
        return 0.05 * x[:, None]

    def cost(t, x, u, args):
        return u @ u

    problem = sp.NonlinearProblem(
        [0.0],
        [sp.NonlinearStage(1.0, drift, diffusion, cost, constraint=sp.Constraint([[1.0]], [1.0]))],
        m=1,
    )

    if __name__ == "__main__":  # not run by the command
        raise SystemExit("ran as a script")
    """
)


# a linear problem, from a function of no arguments: dx = u dt + 0.1 x dZ, E{x(1)} = 1
LINEAR = textwrap.dedent(
    """
    import stochplan_jax as sp

    def make():
        stage = sp.Stage(
            1.0, [[0.0]], [[1.0]], G=[[[0.1]]], constraint=sp.Constraint([[1.0]], [1.0])
        )
        return sp.Problem([0.0], 0.0, [stage])
    """
)


def _strict(text: str):
    """JSON parsed strictly: NaN and infinities refused."""
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """The model file and the problem of one load of it."""
    path = tmp_path_factory.mktemp("model") / "model.py"
    path.write_text(MODEL)
    return path, _model_file.load_model(str(path), "problem")


@pytest.fixture
def loaded_once(model, monkeypatch):
    """The command runs the file, then solves the module-level load's problem."""
    path, problem = model
    real = _model_file.load_model

    def load(file, name):
        assert isinstance(real(file, name), sp.NonlinearProblem)
        return problem

    monkeypatch.setattr(_model_file, "load_model", load)
    return path, problem


def test_bad_model_files_are_one_line_each(tmp_path, capsys, model):
    path, _ = model
    (tmp_path / "raises.py").write_text("x = 1\ny = x / 0\n")
    (tmp_path / "syntax.py").write_text("def f(:\n    pass\n")
    (tmp_path / "exits.py").write_text("import sys\nsys.exit(3)\n")
    (tmp_path / "p.json").write_text("{}")
    (tmp_path / "other.py").write_text(
        "import stochplan_jax as sp\n"
        "number = 3\n"
        "def drift(t, x, u, args):\n    return x\n"
        "def make():\n    return 'not a problem'\n"
        "def fails():\n    raise RuntimeError('no\\nway')\n"
        "problem = sp.examples.robot()\n"
    )
    d = tmp_path
    cases = {
        f"{d}/missing.py:problem": r"Model file `.*missing.py` does not exist",
        f"{d}/p.json:problem": r"`.*p.json:problem`: a model file must be a Python file ending "
        r"in `.py`; got `.*p.json`",
        f"{path}": r"name the problem in the model file after a colon, `.*model.py:NAME`.*got "
        r"no name",
        f"{path}:": r"got no name",
        f"{path}:a.b": r"a Python identifier\); got 'a.b'",
        f"{d}/raises.py:x": r"model file `.*raises.py` raised ZeroDivisionError while running "
        r"\(line 2\): division by zero\.$",
        f"{d}/syntax.py:f": r"raised SyntaxError while running \(line 1\): invalid syntax\.$",
        f"{d}/exits.py:f": r"raised SystemExit while running \(line 2\): 3\.$",
        f"{d}/other.py:nope": r"`.*other.py:nope`: the model file defines no `nope`; its "
        r"module-level problems: `problem`\.$",
        f"{d}/other.py:number": r"`.*other.py:number` must be a stochplan_jax.NonlinearProblem "
        r"\(or a linear Problem\), or a function of no arguments returning one; got int 3\.$",
        f"{d}/other.py:drift": r"got the function drift, which takes arguments \(t, x, u, args\)",
        f"{d}/other.py:make": r"got the function make, which returned str 'not a problem'\.$",
        f"{d}/other.py:fails": r"`.*other.py:fails\(\)` raised RuntimeError when called "
        r"\(line 8\): no way\.$",
        f"{d}/other.py:sp": r"got the module stochplan_jax\.$",
    }
    for arg, message in cases.items():
        rc, _, err = _cli(capsys, "solve", arg)
        line = _one_line_error(err)
        assert rc == 2 and line.startswith("stochplan: error: "), (arg, err)
        assert re.search(message, line), (arg, line)
    # the options of a nonlinear model, on a linear one, and `compare` of a nonlinear one
    rc, _, err = _cli(capsys, "solve", f"{d}/other.py:problem", "--max-iterations", 3)
    assert rc == 2 and "`--max-iterations` applies to a nonlinear model" in _one_line_error(err)
    rc, _, err = _cli(capsys, "solve", f"{path}:problem", "--correct-mean")
    assert rc == 2 and "`--correct-mean` sets the Monte Carlo run" in _one_line_error(err)
    # the Monte Carlo options that need no plan, refused before the solve
    rc, _, err = _cli(capsys, "solve", f"{path}:problem", "--paths", 10, "--dt", -3)
    assert rc == 2 and "`--dt` must be a positive, finite step size" in _one_line_error(err)
    rc, _, err = _cli(capsys, "solve", f"{path}:problem", "--paths", 11, "--antithetic")
    assert rc == 2 and "`--paths` must be even with `--antithetic`" in _one_line_error(err)
    rc, _, err = _cli(capsys, "compare", f"{path}:problem")
    assert rc == 2 and "`compare` takes a linear problem" in _one_line_error(err)
    # the model file is never the output
    rc, _, err = _cli(capsys, "solve", f"{path}:problem", "--out", path)
    assert rc == 2 and "is the problem file; give another file" in _one_line_error(err)
    assert path.read_text() == MODEL


def test_the_model_file_runs_from_its_path_and_leaves_no_trace(model):
    path, problem = model
    before_path, before_modules = list(sys.path), set(sys.modules)
    again = _model_file.load_model(str(path), "problem")
    assert sys.path == before_path and set(sys.modules) == before_modules
    assert isinstance(again, sp.NonlinearProblem) and again is not problem
    # `PATH:NAME` is split at the last colon; a problem file is not a model file
    assert _model_file.model_spec("a:b/model.py:make") == ("a:b/model.py", "make")
    assert _model_file.model_spec(str(path)) == (str(path), None)
    assert _model_file.model_spec("robot.json") is None
    assert _model_file.model_path(f"{path}:problem") == str(path)


@pytest.mark.extended
def test_a_linear_problem_in_a_model_file_is_solved_as_a_problem_file_is(tmp_path, capsys):
    path = tmp_path / "linear.py"
    path.write_text(LINEAR)
    out = tmp_path / "r.json"
    rc, printed, _ = _cli(capsys, "solve", f"{path}:make", "--out", out)
    assert rc == 0
    result = _strict(out.read_text())
    value = float(sp.solve(_model_file.load_model(str(path), "make")).value)
    assert result["value"] == pytest.approx(value, rel=1e-12)
    assert f"J_0(x0) = {result['value']:.10g}" in printed and "exact moments" in printed
    assert "kind" not in result  # the linear result


@pytest.mark.extended
def test_a_nonlinear_model_file_is_solved_and_simulated(loaded_once, tmp_path, capsys):
    path, problem = loaded_once
    out = tmp_path / "r.json"
    rc, printed, err = _cli(
        capsys, "solve", f"{path}:problem", "--paths", 500, "--dt", 0.01, "--out", out
    )
    assert rc == 0, err
    text = out.read_text()
    result = _strict(text)
    plan = sp.solve_nonlinear(problem)
    # the value, the iterations, the result and the history, printed and written
    assert result["kind"] == "nonlinear" and result["result"] == "successful"
    assert result["value"] == float(plan.value) and result["iterations"] == plan.iterations
    assert f"J_0(x0) = {float(plan.value):.10g}" in printed
    assert f"iterations   {plan.iterations}, successful" in printed
    assert str(plan.history).splitlines()[-1] in printed
    for field in ("value", "residual", "scale", "damping"):
        np.testing.assert_array_equal(result["history"][field], getattr(plan.history, field))
    assert result["history"]["step"][0] is None  # the first nominal's inf
    np.testing.assert_array_equal(result["history"]["step"][1:], plan.history.step[1:])
    nominal = result["nominal"]
    assert np.shape(nominal["x"]) == (1, 33, 1) and np.shape(nominal["u"]) == (1, 33, 1)
    np.testing.assert_array_equal(nominal["u"], plan.nominal.us)
    np.testing.assert_allclose(np.asarray(nominal["t"])[0, [0, -1]], [0.0, 1.0])
    assert abs(result["stages"][0]["nominal_residual"][0]) < 1e-8
    # the Monte Carlo: the library's own run on the nonlinear SDE, without exact moments
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=500, dt=0.01)
    block = result["monte_carlo"]
    assert block["cost_mean"] == pytest.approx(float(mc.cost_mean), rel=1e-12)
    (stage,) = block["stages"]
    assert stage["output_mean"] == pytest.approx(np.asarray(mc.output_mean[0]), rel=1e-12)
    assert stage["constraint_residual"] == pytest.approx(np.asarray(mc.residuals[0]), abs=1e-14)
    assert stage["target"] == [1.0] and "cost_z" not in block and "check" not in block
    assert "the comparison with them (z-scores, the step-bias check) does not" in printed
    se = float(mc.output_mean_stderr[0][0])
    assert f"E{{C X}} [{float(mc.output_mean[0][0]):.6g}] +- [{se:.6g}], target [1]" in printed
    assert f"cost         {float(mc.cost_mean):.6g} +- " in printed


@pytest.mark.extended
def test_the_iteration_stops_at_max_iterations_in_one_line(loaded_once, capsys):
    path, _ = loaded_once
    rc, printed, err = _cli(capsys, "solve", f"{path}:problem", "--max-iterations", 1)
    assert rc == 2
    assert _one_line_error(err) == (
        "stochplan: error: the nonlinear iteration reached `--max-iterations` 1 without "
        "converging (the last steps and residuals are in the history above); pass a larger "
        "`--max-iterations`."
    )
    assert "iterations   1, max_iterations" in printed and "iteration history" in printed


@pytest.mark.extended
def test_correct_mean_reports_the_misses_before_and_after(loaded_once, tmp_path, capsys):
    path, problem = loaded_once
    out = tmp_path / "r.json"
    argv = ["solve", f"{path}:problem", "--paths", 2000, "--dt", 0.01, "--correct-mean"]
    rc, printed, err = _cli(capsys, *argv, "--out", out)
    assert rc == 0, err
    result = _strict(out.read_text())
    block = result["mean_correction"]
    # round 0: the solved plan on the correction's paths, as the library runs it
    first = sp.monte_carlo(
        sp.solve_nonlinear(problem), jax.random.fold_in(jax.random.key(0), 1), n_paths=2000, dt=0.01
    )
    assert block["stages"] == [0] and block["converged"] is True
    assert block["rounds"][0]["miss"][0] == pytest.approx(np.asarray(first.residuals[0]), rel=1e-9)
    # the noise-free nominal's mean misses by many standard errors; the corrected one not
    before, after = block["rounds"][0], block["rounds"][-1]
    assert abs(before["miss"][0][0]) > 3 * before["stderr"][0][0]
    assert abs(after["miss"][0][0]) <= 0.5 * after["stderr"][0][0]
    assert "round 0 (before)" in printed and f"round {len(block['rounds']) - 1} (after)" in printed
    # the shift is the misses' sum: s <- s - m each round
    misses = [r["miss"][0][0] for r in block["rounds"][:-1]]
    assert block["plan"]["shift"][0][0] == pytest.approx(-sum(misses), rel=1e-9)
    # the Monte Carlo below is of the corrected plan, on other paths: within 4 SE
    (stage,) = result["monte_carlo"]["stages"]
    assert result["monte_carlo"]["plan"] == "corrected (--correct-mean)"
    assert abs(stage["constraint_residual"][0]) < 4 * stage["output_mean_stderr"][0]
    assert not math.isnan(block["plan"]["value"])
