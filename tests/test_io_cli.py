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
        for x, y in zip(a.penalised_output(), b.penalised_output(), strict=True):
            np.testing.assert_allclose(x, y)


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
    assert problem.stages[0].penalty.follows_constraint
    np.testing.assert_allclose(problem.stages[0].penalised_output()[1], [1.0])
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


def test_importing_the_cli_changes_no_jax_setting_and_main_enables_float64(monkeypatch, tmp_path):
    import importlib

    import jax

    calls = []
    monkeypatch.setattr(jax.config, "update", lambda name, value: calls.append((name, value)))
    importlib.reload(cli)  # the module's top level, run again: no setting may change
    assert calls == []
    assert cli.main(["solve", str(tmp_path / "missing.json")]) == 2
    assert calls[0] == ("jax_enable_x64", True)  # the entry point, before any work


def test_help_imports_no_jax_and_describes_each_demo():
    """`stochplan --help` and each subcommand's help answer before JAX is imported."""
    script = (
        "import sys\n"
        "from stochplan_jax import cli\n"
        "for argv in (['--help'], ['demo', '--help'], ['solve', '--help'], ['route', '--help']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print('JAX IMPORTED' if 'jax' in sys.modules else 'NO JAX')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("NO JAX")
    demo_help = proc.stdout.split("usage: stochplan demo", 1)[1].split("usage: stochplan solve")[0]
    for name in ("robot", "investment", "chemostat", "portfolio"):
        assert f"  {name}: " in demo_help
    assert "Sec. 4" in demo_help and "dilution rate" in demo_help


def test_cli_names_match_the_library():
    """The names the parser knows without JAX are the library's."""
    from stochplan_jax import demo
    from stochplan_jax._monte_carlo._engine.euler import NORMALS
    from stochplan_jax._sweep import FORMULATIONS

    assert tuple(cli.DEMOS) == demo.DEMOS
    assert cli.FORMULATIONS == tuple(FORMULATIONS)
    assert cli.NORMALS == NORMALS
    assert set(cli.METHODS) == {"exact", "brute", "dp", "beam"}


def test_solve_names_the_state_components_from_the_file(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert cli.main(["solve", str(ROOT / "examples" / "robot.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["state_names"] == ["x", "vx", "y", "vy"]
    assert result["control_names"] == ["ax", "ay"]
    mean = result["stages"][0]["mean"]
    assert f"E{{X(t)}}               [x={mean[0]:.6g}, vx={mean[1]:.6g}," in printed


def test_state_names_must_match_the_state(tmp_path):
    data = {"x0": [0.0, 0.0], "state_names": ["x"], "control_names": ["u", 3],
            "dynamics": {"A": [[0, 1], [0, 0]], "B": [[0], [1]]}, "stages": [{"t": 1.0}]}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError) as info:
        sp.load_problem(path)
    assert str(info.value).splitlines() == [
        "Problem file has 2 errors:",
        "  - `state_names` must be a list of 2 strings (one per component); got ['x'].",
        "  - `control_names` must be a list of 1 strings (one per component); got ['u', 3].",
    ]


def test_compare_defines_its_columns():
    row = {"policy": "stagewise", "value": 1.0, "expected_cost": 1.0, "energy": 2.0,
           "max_residual": 1e-12, "waypoint_variance": [[0.1]]}
    table = cli.compare_table("p", [row], 0.01)
    assert "max residual: the largest miss of a waypoint constraint in mean, " \
           "max_k |E{C_k X(t_k)} - alpha_k|" in table
    assert "energy: the expected control energy E int |u|^2 dt" in table
    assert "Var C X(t_k): the variance of each constrained output at waypoint k" in table


def test_route_summary_prints_the_chosen_waypoints_in_words():
    result = {"name": "r", "method": "exact", "beam_width": None, "route": [1, 0],
              "value": 2.0, "sequences_evaluated": 3, "sequences_total": 4, "sweeps": 5,
              "survivors": [2, 1], "tails_total": [4, 2],
              "waypoints": [{"t": 1.0, "candidate": 1, "target": [0.5, -1.0]},
                            {"t": 2.0, "candidate": 0, "target": [3.0]}]}
    text = cli.route_summary(result)
    assert "  waypoint 1   t = 1: candidate 1, C x = [0.5, -1]" in text
    assert "  waypoint 2   t = 2: candidate 0, C x = [3]" in text
    assert "partial routes kept by the pruning" in text and "tails kept" not in text


def test_the_package_loads_its_public_names_lazily():
    script = (
        "import sys\n"
        "import stochplan_jax as sp\n"
        "assert 'jax' not in sys.modules, 'import stochplan_jax imported JAX'\n"
        "from stochplan_jax import solve\n"
        "from stochplan_jax._sweep import solve as direct\n"
        "assert solve is direct and sp.examples.robot\n"
        "missing = [n for n in sp.__all__ if getattr(sp, n, None) is None]\n"
        "assert not missing, missing\n"
        "assert len(sp.__all__) > 50 and set(sp.__all__) <= set(dir(sp))\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_solve_prints_the_controls_at_t0_and_where_they_are_largest(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert cli.main(["solve", str(ROOT / "examples" / "robot.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    controls = result["controls"]
    plan = sp.solve(sp.load_problem(ROOT / "examples" / "robot.toml"))
    x0 = plan.problem.x0
    u0 = plan.control(0, plan.problem.t0, x0, plan.multiplier(0, x0))
    np.testing.assert_allclose(controls["u_t0"], u0, rtol=1e-10)
    assert f"u(t0, x0) = [ax={controls['u_t0'][0]:.6g}, ay={controls['u_t0'][1]:.6g}]" in printed
    # the mean control against the mean dynamics: for the double integrator B u is the
    # rate of the mean velocity, d/dt E{(vx, vy)}, here by central differences of the
    # exact moments on the same grid (inside each stage: the control jumps at a waypoint)
    t = np.asarray(controls["mean"]["t"])
    stage = np.asarray(controls["mean"]["stage"])
    u = np.asarray(controls["mean"]["u"])
    mean = np.asarray(sp.moments(plan, t).ts_mean)
    for k in range(len(plan.stages)):
        idx = np.flatnonzero(stage == k)
        h = t[idx[1]] - t[idx[0]]
        rate = (mean[idx[2:]][:, [1, 3]] - mean[idx[:-2]][:, [1, 3]]) / (2 * h)
        np.testing.assert_allclose(u[idx[1:-1]], rate, atol=2e-3 * np.abs(u).max())
    for j, name in enumerate(result["control_names"]):
        big = controls["largest_mean"][j]
        assert abs(big["value"]) == pytest.approx(np.abs(u[:, j]).max())
        assert f"    {name}   {big['value']:.6g} at t = {big['t']:.6g}" in printed


def test_solve_warns_of_the_step_bias_and_records_it(capsys, tmp_path):
    out = tmp_path / "r.json"
    argv = ["solve", "--paths", "2048", "--dt", "0.05", "--seed", "3", "--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    check = json.loads(out.read_text())["monte_carlo"]["check"]
    assert check["flagged"] and check["step"] == pytest.approx(0.05)
    assert check["suggested_dt"] <= 0.05 / check["max_abs_z"]
    lines = printed.split("\nwarning: ", 1)[1].split("\n\nwrote")[0]
    assert " ".join(lines.split()) == check["message"]
    assert f"Try dt = {check['suggested_dt']:g}" in check["message"]
    assert "O(dt) weak bias of the time step" in check["message"]


def test_one_monte_carlo_step_default_for_every_command(capsys):
    for command in ("solve", "route", "demo"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert f"the Monte Carlo step (default {cli.DT:g}, the same for `solve`, `route` and `demo`" in text
    assert cli._SOLVE_DEFAULTS["dt"] == cli.DT
    # the demos simulate at the same step: their examples' own, and `demo --dt`'s default
    assert {examples.example(name).dt for name in cli.DEMOS} == {cli.DT}


def test_route_summary_warns_when_the_open_loop_cost_is_off():
    from types import SimpleNamespace

    times = np.linspace(0.0, 8.0, 801)
    mc = SimpleNamespace(open_loop_mean=34.9, open_loop_stderr=0.1, open_loop_value=34.3,
                         times=times, n_paths=10_000)
    check = cli.route_check(mc, "EulerMaruyama(normals='float32')")
    assert check["flagged"] and check["cost_z"] == pytest.approx(6.0)
    assert check["suggested_dt"] == 1e-3  # 0.01 / 6 = 1.7e-3, rounded down to 1-2-5
    result = {"name": "r", "method": "exact", "beam_width": None, "route": [0], "value": 34.3,
              "sequences_evaluated": 1, "sequences_total": 1, "sweeps": 1, "survivors": [1],
              "tails_total": [1],
              "reselection": {"paths": 10_000, "dt": 0.01, "open_loop_value": 34.3,
                              "open_loop_mc": [34.9, 0.1], "feedback_mc": [34.0, 0.1],
                              "difference": [-0.9, 0.05], "switched": 0.1, "check": check}}
    text = cli.route_summary(result)
    assert "\nwarning: Monte Carlo differs from the exact moments" in text
    assert "open-loop route cost, z = +6.0" in " ".join(text.split())
    calm = cli.route_check(SimpleNamespace(**{**vars(mc), "open_loop_mean": 34.5}), "E")
    assert not calm["flagged"] and calm["suggested_dt"] is None
