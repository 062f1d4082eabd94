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
    assert cli.main(["demo", name, "--paths", str(paths), "--outdir", str(tmp_path)]) == 0
    png = tmp_path / f"{name}.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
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
