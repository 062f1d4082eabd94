"""`stochplan demo`: runs end to end, writes its figure, prints the library's numbers."""

import pytest

import stochplan_jax as sp
from stochplan_jax import cli


@pytest.mark.parametrize("name", ["robot", "investment"])
def test_demo_runs_and_writes_a_figure(name, tmp_path, capsys):
    assert cli.main(["demo", name, "--paths", "256", "--outdir", str(tmp_path)]) == 0
    png = tmp_path / f"{name}.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    value = float(sp.solve(getattr(sp.examples, name)()).value)
    assert f"J_0(x0) = {value:.10g}" in printed
    assert "Monte Carlo  256 paths" in printed
