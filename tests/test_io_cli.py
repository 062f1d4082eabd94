"""Problem files, the shipped examples, and the `stochplan` command line."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax import cli, examples

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.strict
@pytest.mark.parametrize("name", ["robot", "investment"])
def test_example_files_match_the_builders(name):
    from_file = sp.load_problem(ROOT / "examples" / f"{name}.json")
    built = getattr(examples, name)()
    assert float(sp.solve(from_file).value) == pytest.approx(float(sp.solve(built).value), rel=1e-12)
    for a, b in zip(from_file.stages, built.stages, strict=True):
        np.testing.assert_allclose(a.G, b.G)
        np.testing.assert_allclose(a.constraint.alpha, b.constraint.alpha, rtol=1e-14)
        np.testing.assert_allclose(a.penalty.C, b.penalty.C)


@pytest.mark.strict
def test_toml_with_per_stage_overrides(tmp_path):
    text = """
name = "two-speed integrator"
x0 = [0.0, 0.0]
[dynamics]
A = [[0.0, 1.0], [0.0, 0.0]]
B = [[0.0], [1.0]]
G = [[[0.0], [0.0]], [[0.0], [0.2]]]
[cost]
R = [[2.0]]
[[stages]]
t = 1.0
constraint = { C = [[1.0, 0.0]], alpha = [1.0] }
penalty = { weight = 0.5 }
[[stages]]
t = 2.5
dynamics = { B = [[0.0], [3.0]] }
cost = { Q = [[1.0, 0.0], [0.0, 0.0]] }
constraint = { C = [[1.0, 0.0], [0.0, 1.0]], alpha = [0.0, 0.0] }
"""
    path = tmp_path / "p.toml"
    path.write_text(text)
    name, problem = sp.read_problem_file(path)
    assert name == "two-speed integrator"
    np.testing.assert_allclose(problem.stages[1].B, [[0.0], [3.0]])
    np.testing.assert_allclose(problem.stages[0].B, [[0.0], [1.0]])
    np.testing.assert_allclose(problem.stages[1].R, [[2.0]])
    np.testing.assert_allclose(problem.stages[1].Q, np.diag([1.0, 0.0]))
    np.testing.assert_allclose(problem.stages[0].Q, np.zeros((2, 2)))
    np.testing.assert_allclose(problem.stages[0].penalty.beta, [1.0])
    mom = sp.moments(sp.solve(problem))
    np.testing.assert_allclose(mom.residuals[1], 0.0, atol=1e-9)


@pytest.mark.strict
def test_cli_default_solves_the_robot(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert cli.main(["solve", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    plan = sp.solve(examples.robot())
    assert result["formulation"] == "stagewise"
    assert result["value"] == pytest.approx(float(plan.value), rel=1e-12)
    assert result["expected_cost"] == pytest.approx(result["value"], rel=1e-6)
    assert f"{result['value']:.10g}" in printed
    assert "stagewise" in printed
    mom = sp.moments(plan)
    assert len(result["stages"]) == 2
    for k, st in enumerate(result["stages"]):
        assert set(st) >= {"t", "mean", "cov", "constraint_residual"}
        np.testing.assert_allclose(st["mean"], mom.mean[k + 1], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st["cov"], mom.cov[k + 1], rtol=1e-10, atol=1e-12)
        assert np.max(np.abs(st["constraint_residual"])) < 1e-8


def test_cli_on_a_file_and_bad_input(capsys, tmp_path):
    assert cli.main(["solve", str(ROOT / "examples" / "investment.json")]) == 0
    assert "investment" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"x0": [0.0], "dynamics": {"A": [[0.0]], "B": [[1.0]]},
                               "stages": [{"t": 1.0, "penalty": {"weight": -1.0}}]}))
    assert cli.main(["solve", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "stages[0].penalty: `weight` must be >= 0" in err
    assert "Traceback" not in err
    assert cli.main(["solve", str(tmp_path / "missing.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_console_script_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "stochplan_jax.cli", "solve"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "robot" in proc.stdout and "value" in proc.stdout
