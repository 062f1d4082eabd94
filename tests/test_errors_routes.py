"""`stochplan route` refuses before the search: a re-selection Monte Carlo too large for
memory, and brute force on more sequences than it solves."""

import json
import re

import pytest
from helpers import ROUTE, _cli, _one_line_error

import stochplan_jax as sp
from stochplan_jax import cli


def _no_search(monkeypatch, seen=None):
    from stochplan_jax._routes import _search

    def search(route, method=None, **kwargs):
        if seen is None:
            pytest.fail("searched before refusing")
        seen.append(method)
        raise ValueError("stopped after the method was chosen")

    monkeypatch.setattr(_search, "search_route", search)


def test_route_monte_carlo_too_large_is_refused_before_the_search(capsys, monkeypatch):
    from stochplan_jax._routes import _feedback

    _no_search(monkeypatch)
    rc, _, err = _cli(capsys, "route", ROUTE, "--paths", 1000, "--dt", "5e-8")  # 15 TB
    pattern = (
        r"`--dt`: the re-selection's policy tables and saved paths of 160000000 steps "
        r"need about (\S+) GiB, but only (\S+) GiB is available on \w+; pass `--dt (\S+)` or more\."
    )
    assert rc == 2 and re.search(pattern, _one_line_error(err)), err
    monkeypatch.setattr(_feedback, "available_bytes", lambda device: 2**30)
    rc, _, err = _cli(capsys, "route", ROUTE, "--paths", 1000, "--dt", "5e-8")
    found = re.search(pattern, _one_line_error(err))
    assert rc == 2 and found[2] == "1.00", err
    _, route = sp.read_route_file(ROUTE)
    least = float(found[3])
    _feedback.check_reselection(route, least)  # the step named fits, a smaller one does not
    with pytest.raises(ValueError, match="is available"):
        _feedback.check_reselection(route, least * 0.99)
    rc, _, err = _cli(capsys, "route", ROUTE, "--paths", 1000, "--dt", 3)  # longer than a stage
    assert rc == 2 and "`--dt` must not exceed any stage's length" in err


def test_route_brute_force_on_too_many_sequences_names_the_flags(capsys, monkeypatch, tmp_path):
    from stochplan_jax._routes._search import Brute

    data = json.loads(ROUTE.read_text())
    for stage in data["stages"][:3]:  # 101**3 sequences, one more than a million
        stage["candidates"] = [[0.01 * j, 0.0] for j in range(101)]
        stage.pop("successors", None)
    path = tmp_path / "many.json"
    path.write_text(json.dumps(data))
    seen = []
    _no_search(monkeypatch, seen)
    rc, _, err = _cli(capsys, "route", path, "--method", "brute")
    assert rc == 2 and not seen
    assert _one_line_error(err) == (
        "stochplan: error: `--method brute`: the route has 1,030,301 admissible sequences, more "
        f"than {Brute().max_sequences:,}; brute force solves every one. Use `--method exact` (the same "
        "optimum, by a pruned backward search) or `--method beam --beam-width K`, or pass "
        "`--force` to solve them all anyway."
    )
    rc, _, err = _cli(capsys, "route", path, "--method", "brute", "--force")
    assert rc == 2 and "stopped after the method was chosen" in err
    assert isinstance(seen[-1], Brute) and seen[-1].max_sequences is None
    assert cli.BRUTE_SEQUENCES == Brute().max_sequences
    with pytest.raises(SystemExit):
        cli.main(["route", "--help"])
    assert "`--method brute` on more than 1e+06 sequences" in " ".join(
        capsys.readouterr().out.split()
    )
