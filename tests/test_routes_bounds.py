"""Routes whose stages carry bounds: `Brute()` against the bounded solve of every sequence
by hand, infeasible sequences, the refusals of the other methods, and route files.

One bounded structure throughout (2 stages of the noisy double integrator of
`test_routes.py`, 3 then 2 candidates, one scalar second-moment bound at t_1), so that
the vmapped bounded solve and the eager one compile once; the bounds' values change.
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax import cli

A = np.array([[0.0, 1.0], [0.0, 0.0]])
B = np.array([[0.0], [1.0]])
G = np.zeros((2, 2, 1))
G[1, 1, 0] = 0.3  # velocity-proportional noise, as in test_routes.py
G0 = np.array([[0.0], [0.3]])  # and additive noise: no variance can be steered to zero
POSITION, VELOCITY = [[1.0, 0.0]], [[0.0, 1.0]]


def _route(bound):
    # times and bounds as arrays, as a route file gives them (a Python float is weakly
    # typed: another compile of the same programs)
    t0, t1, t2 = np.arange(3.0)
    first = sp.RouteStage(
        t1, A, B, C=POSITION, candidates=[[0.5], [1.5], [-0.5]], G=G, G0=G0, bounds=bound
    )
    second = sp.RouteStage(t2, A, B, C=POSITION, candidates=[[2.0], [0.0]], G=G, G0=G0)
    return sp.RouteProblem([0.0, 0.0], t0, [first, second])


def _by_hand(route):
    """Every admissible sequence solved with its bounds by `sp.solve`: {sequence: plan}."""
    return {
        seq: sp.solve(sp.sequence_problem(route, seq), dense=False, throw=False)
        for seq in route.sequences()
    }


@pytest.fixture(scope="module")
def slow_at_t1():
    """E v(1)^2 <= 0.3: the unbounded optimum (0, 0) crosses t_1 at speed about 1.07."""
    route = _route(sp.SecondMomentBound(VELOCITY, [0.0], np.asarray(0.3)))
    return route, sp.search_route(route, method=sp.Brute())


@pytest.mark.extended  # every sequence's bounded solve: about 25 s of compilation
def test_a_bound_changes_the_best_sequence_as_the_bounded_solves_say(slow_at_t1):
    route, result = slow_at_t1
    plans = _by_hand(route)
    assert all(p.result == sp.RESULTS.successful for p in plans.values())
    values = {seq: float(p.value) for seq, p in plans.items()}
    best = min(values, key=values.get)
    assert result.route == best and result.value == pytest.approx(values[best], rel=1e-9)
    table = dict(
        zip(map(tuple, np.asarray(result.tails[0].nodes).tolist()), result.values, strict=True)
    )
    for seq, value in values.items():
        assert float(table[seq]) == pytest.approx(value, rel=1e-9), seq
    # the bound moved the optimum: without it, (0, 0) is best, and its value is below
    unbounded = sp.search_route(_route(None))
    assert unbounded.route == (0, 0) != result.route
    assert unbounded.value < values[(0, 0)] and unbounded.value < result.value
    # the chosen sequence's bounds report is its plan's
    report, theirs = result.bounds, plans[best].bounds
    assert report.labels == ("stages[0].bounds[0]",) and result.infeasible == ()
    for mine, want in zip(jax.tree.leaves(report), jax.tree.leaves(theirs), strict=True):
        np.testing.assert_allclose(np.asarray(mine), np.asarray(want), rtol=1e-9, atol=1e-12)
    assert report.result == sp.RESULTS.successful
    # (2, 1) meets the bound with room; (0, 0) only with a positive multiplier
    assert float(report.second_moments[0]) < 0.3 and float(report.multipliers[0]) == 0.0
    assert float(plans[(0, 0)].bounds.multipliers[0]) > 0
    assert float(plans[(0, 0)].bounds.second_moments[0]) == pytest.approx(0.3, rel=1e-8)


@pytest.mark.extended
def test_infeasible_sequences_are_left_out_and_reported(slow_at_t1):
    """E|x(1) - 0.5|^2 <= 0.1: the mean constraint puts E x(1) at the candidate, so the
    candidates 1.5 and -0.5 (distance 1) are below their floor; 0.5 is not. With the
    centre at 3 no sequence can meet it: an error naming the bound and its floor."""
    route, _ = slow_at_t1
    where = lambda q: (q.stages[0].template.bounds[0].C, q.stages[0].template.bounds[0].beta)  # noqa: E731
    near = eqx.tree_at(where, route, (jnp.array(POSITION), jnp.array([0.5])))
    near = eqx.tree_at(
        lambda q: q.stages[0].template.bounds[0].bound, near, jnp.asarray(0.1, float)
    )
    result = sp.search_route(near, method=sp.Brute())
    plans = _by_hand(near)
    out = {seq for seq, p in plans.items() if p.result == sp.RESULTS.bounds_infeasible}
    assert out == {(1, 0), (1, 1), (2, 0), (2, 1)} == set(result.infeasible)
    feasible = {seq: float(p.value) for seq, p in plans.items() if seq not in out}
    assert result.route == min(feasible, key=feasible.get) == (0, 0)
    assert result.value == pytest.approx(feasible[(0, 0)], rel=1e-9)
    assert result.result == sp.RESULTS.successful
    nodes = list(map(tuple, np.asarray(result.tails[0].nodes).tolist()))
    assert all(np.isnan(float(result.values[nodes.index(seq)])) for seq in out)
    far = eqx.tree_at(lambda q: q.stages[0].template.bounds[0].beta, near, jnp.array([3.0]))
    with pytest.raises(
        ValueError,
        match=r"`method=Brute\(\)`: no admissible node sequence meets the route's bounds: each "
        r"of the 6 has a bound below its floor .*For sequence \[0, 0\]: A bound cannot be "
        r"met: stages\[0\].bounds\[0\] .*the smallest E\|C X\(t\) - beta\|\^2 any policy "
        r"reaches under the mean constraints is 6.25",
    ):
        sp.search_route(far, method=sp.Brute())
    none = sp.search_route(far, method=sp.Brute(), throw=False)
    assert none.route == () and np.isnan(none.value) and none.bounds is None
    assert none.result == sp.RESULTS.bounds_infeasible and len(none.infeasible) == 6


def test_the_backward_methods_and_reselection_refuse_a_route_with_bounds():
    route = _route(sp.SecondMomentBound(VELOCITY, [0.0], 0.3))
    why = (
        r"cannot search a route whose stages carry bounds \(stages\[0\].bounds\): the "
        r"backward search compares and prunes tails by their cost-to-go.*couples its "
        r"stages.*Use `method=Brute\(\)`, which solves every admissible sequence with its "
        r"bounds\."
    )
    for method, name in [(sp.Exact(), r"Exact\("), (sp.Beam(2), r"Beam\(width=2")]:
        with pytest.raises(ValueError, match=rf"`method={name}.*` {why}"):
            sp.search_route(route, method=method)
    # DP on full-state nodes, a method written from the base class alone
    eye = sp.RouteProblem(
        [0.0, 0.0],
        0.0,
        [
            sp.RouteStage(
                1.0,
                A,
                B,
                C=np.eye(2),
                candidates=[[0.5, 0.0]],
                G=G,
                bounds=sp.SecondMomentBound(VELOCITY, [0.0], 0.3),
            )
        ],
    )
    with pytest.raises(ValueError, match=rf"`method=DP\(\)` {why}"):
        sp.search_route(eye, method=sp.DP())
    # re-selection compares tails' forms: refused before anything runs, by the CLI's
    # check too
    refused = r"`route`: feedback re-selection cannot run on a route whose stages carry bounds"
    with pytest.raises(ValueError, match=refused + r".*sp.monte_carlo\(sp.solve\("):
        sp.reselect_route(route, None, jax.random.key(0))
    from stochplan_jax._routes._feedback import check_reselection

    with pytest.raises(ValueError, match=refused):
        check_reselection(route, 0.01)


def test_a_cantelli_bound_needs_every_candidate_to_fix_its_mean():
    tail = sp.ChanceConstraint(POSITION, [0.5], 0.2, 0.9, bound="cantelli")
    with pytest.raises(
        ValueError,
        match=r"`bounds\[0\]` is a ChanceConstraint with bound='cantelli'.*`candidates\[1\]` "
        r"= \[1.5\] does not fix it.*use bound='markov'",
    ):
        _route(tail)
    # one candidate, whose target is the bound's centre: accepted
    sp.RouteStage(1.0, A, B, C=POSITION, candidates=[[0.5]], G=G, bounds=tail)
    with pytest.raises(ValueError, match=r"`bounds\[0\].C` must have shape \(p, n\) = \(1, 2\)"):
        _route(sp.SecondMomentBound([[1.0, 0.0, 0.0]], [0.0], 0.3))


def _route_file(bounds):
    return {
        "name": "bounded route",
        "x0": [0.0, 0.0],
        "dynamics": {"A": A.tolist(), "B": B.tolist(), "G": G.tolist(), "G0": G0.tolist()},
        "stages": [
            {"t": 1.0, "C": POSITION, "candidates": [[0.5], [1.5], [-0.5]], "bounds": bounds},
            {"t": 2.0, "C": POSITION, "candidates": [[2.0], [0.0]]},
        ],
    }


def test_route_files_take_bounds_as_problem_files_do(tmp_path, slow_at_t1, capsys):
    route, result = slow_at_t1
    path = tmp_path / "r.json"
    path.write_text(json.dumps(_route_file([{"C": VELOCITY, "beta": [0.0], "bound": 0.3}])))
    name, loaded = sp.read_route_file(path)
    assert name == "bounded route"
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(route), strict=True):
        np.testing.assert_array_equal(a, b)
    # the same in TOML, with a chance constraint
    toml = tmp_path / "r.toml"
    toml.write_text(
        "x0 = [0.0, 0.0]\n[dynamics]\nA = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0], [1.0]]\n"
        "[[stages]]\nt = 1.0\nC = [[1.0, 0.0]]\ncandidates = [[0.5], [1.5]]\n"
        "[[stages.bounds]]\nC = [[0.0, 1.0]]\nbeta = [0.0]\nradius = 1.0\nprobability = 0.9\n"
        "[[stages]]\nt = 2.0\nC = [[1.0, 0.0]]\ncandidates = [[2.0]]\n"
    )
    (chance,) = sp.load_route(toml).stages[0].bounds
    assert isinstance(chance, sp.ChanceConstraint) and chance.bound == "markov"
    assert sp.load_route(toml).stages[1].bounds == ()
    # a bad bound is reported with its key path, with the file's other errors
    path.write_text(
        json.dumps(_route_file([{"C": VELOCITY, "beta": [0.0], "bound": -1.0, "colour": 1}]))
    )
    with pytest.raises(
        ValueError,
        match=r"(?s)2 errors:.*Unknown key `stages\[0\].bounds\[0\].colour`.*"
        r"stages\[0\].bounds\[0\]: `bound` must be > 0",
    ):
        sp.load_route(path)
    # the command line: brute force, and the chosen sequence's bounds in the JSON
    path.write_text(json.dumps(_route_file([{"C": VELOCITY, "beta": [0.0], "bound": 0.3}])))
    out = tmp_path / "result.json"
    assert cli.main(["route", str(path), "--method", "brute", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert tuple(written["route"]) == result.route and written["infeasible"] == []
    assert written["value"] == pytest.approx(float(result.value), rel=1e-12)
    (entry,) = written["bounds"]["entries"]
    # the best sequence with the bound meets it with room: inactive
    assert entry["where"] == "stages[0].bounds[0]" and entry["active"] is False
    assert entry["multiplier"] == 0.0
    assert entry["second_moment"] == pytest.approx(float(result.bounds.second_moments[0]))
    capsys.readouterr()
    assert cli.main(["route", str(path)]) == 2  # the default method, exact, refuses
    assert "Use `--method brute`" in capsys.readouterr().err


@pytest.mark.extended  # compiles the route file's own programs
def test_the_route_summary_prints_the_bounds_and_the_infeasible_sequences(tmp_path, capsys):
    """`stochplan route` prints the chosen sequence's bounds as `stochplan solve` prints a
    problem's, lists the infeasible sequences, and names the methods as flags."""
    path = tmp_path / "r.json"
    path.write_text(json.dumps(_route_file([{"C": VELOCITY, "beta": [0.0], "bound": 0.3}])))
    out = tmp_path / "result.json"
    assert cli.main(["route", str(path), "--method", "brute", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    (entry,) = json.loads(out.read_text())["bounds"]["entries"]
    assert (
        f"  stages[0].bounds[0] (second moment: a bound on the second moment itself): "
        f"E|C X - beta|^2 = [{entry['second_moment']:.6g}], bound [0.3], multiplier [0] "
        "(inactive)"
    ) in printed
    assert "bounds         1, met by multipliers found in" in printed
    assert "infeasible     none: every admissible sequence can meet the bounds" in printed
    # the refusals of the backward methods read as flags
    for argv, name in [
        ([], "--method exact"),
        (["--method", "beam", "--beam-width", "2"], "--method beam --beam-width 2"),
    ]:
        assert cli.main(["route", str(path), *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"stochplan: error: `{name}` cannot search")
        assert "Use `--method brute`, which solves every" in err and "method=" not in err
    # re-selection, refused for a route with bounds, in flags
    assert cli.main(["route", str(path), "--method", "brute", "--paths", "100"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stochplan: error: `--paths`: feedback re-selection cannot run")
    assert "Leave out `--paths`; the chosen route's plan can be simulated in Python" in err
    # many infeasible sequences: the first ten, and where the rest are
    result = {
        "name": "r",
        "method": "brute",
        "beam_width": None,
        "route": [0, 0],
        "value": 2.0,
        "sequences_evaluated": 14,
        "sequences_total": 14,
        "sweeps": 14,
        "survivors": [14, 1],
        "tails_total": [14, 1],
        "infeasible": [[1, j] for j in range(12)],
    }
    text = cli.route_summary(result)
    assert "infeasible     12 sequences left out, a bound below its floor" in text
    assert '[1, 8],\n               [1, 9] and 2 more (all in the JSON\'s "infeasible")' in text
    assert "[1, 10]" not in text and "bounds  " not in text
