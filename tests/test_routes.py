"""Route optimisation: exact search, DP, beam and pruning against brute force."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import stochplan_jax as sp
from stochplan_jax import cli, examples
from stochplan_jax._routes._prune import node_frame, prune

ROOT = Path(__file__).resolve().parents[1]
A = np.array([[0.0, 1.0], [0.0, 0.0]])
B = np.array([[0.0], [1.0]])
G = np.zeros((2, 2, 1))
G[1, 1, 0] = 0.3  # velocity-proportional noise


def _route(C, cands, succ, x0, weight):
    """3 stages x 3 candidates of a noisy double integrator (fixed shapes: one compile)."""
    stages = [
        sp.RouteStage(
            k + 1.0, A, B, C=C, candidates=cands[k], G=G, successors=succ[k] if k < 2 else None,
            weight=weight,
        )
        for k in range(3)
    ]
    return sp.RouteProblem(x0, 0.0, stages)


def _graphs(p):
    masks = st.lists(st.integers(1, 7), min_size=3, max_size=3)
    return st.tuples(
        st.lists(
            st.lists(st.lists(st.floats(-2, 2), min_size=p, max_size=p), min_size=3, max_size=3),
            min_size=3,
            max_size=3,
        ),
        st.lists(masks, min_size=2, max_size=2),
        st.lists(st.floats(-1, 1), min_size=2, max_size=2),
        st.floats(0.0, 2.0),
    )


def _lists(masks):
    return [[[i for i in range(3) if m >> i & 1] for m in stage] for stage in masks]


def _table(result):
    return {
        tuple(map(int, s)): float(v)
        for s, v in zip(np.asarray(result.tails[0].nodes), np.asarray(result.values), strict=True)
    }


def _assert_same_optimum(result, brute, table):
    assert result.value == pytest.approx(brute.value, rel=1e-9, abs=1e-12)
    # routes modulo ties: the route found has the optimal value in the brute-force table
    assert table[result.route] == pytest.approx(brute.value, rel=1e-9, abs=1e-12)


@pytest.mark.strict
@given(_graphs(1))
def test_exact_search_equals_brute_force_and_pruning_keeps_every_prefix_optimum(graph):
    cands, masks, x0, w = graph
    route = _route([[1.0, 0.0]], cands, _lists(masks), x0, w)
    brute = sp.search_route(route, method=sp.Brute())
    table = _table(brute)
    assert len(table) == brute.sequences_total == route.count_sequences()
    exact = sp.search_route(route)
    _assert_same_optimum(exact, brute, table)
    assert exact.sequences_evaluated <= exact.sequences_total
    # pruning never removes the optimum, for every prefix: the best kept tail after each
    # prefix is as good as the best of all its tails (brute force)
    for k in range(2):
        tails = exact.tails[k + 1]
        for prefix in {s[: k + 1] for s in table}:
            best_all = min(v for s, v in table.items() if s[: k + 1] == prefix)
            kept = [tuple(map(int, tails.nodes[r])) for r in tails.after[prefix[-1]]]
            best_kept = min(table[prefix + t] for t in kept)
            assert best_kept == pytest.approx(best_all, rel=1e-9, abs=1e-12)
    wide = sp.search_route(route, method=sp.Beam(width=100))
    assert (wide.route, wide.survivors) == (exact.route, exact.survivors)
    assert wide.value == pytest.approx(exact.value, rel=1e-12)
    form = sp.search_route(route, method=sp.Exact(pruning="form"))
    _assert_same_optimum(form, brute, table)
    assert all(a >= b for a, b in zip(form.survivors, exact.survivors, strict=True))
    narrow = sp.search_route(route, method=sp.Beam(width=1))
    assert narrow.value >= brute.value * (1 - 1e-9) - 1e-12
    assert table[narrow.route] == pytest.approx(narrow.value, rel=1e-9, abs=1e-12)


@given(_graphs(2))
def test_identity_C_dynamic_programming_equals_brute_force(graph):
    cands, masks, x0, w = graph
    route = _route(np.eye(2), cands, _lists(masks), x0, w)
    brute = sp.search_route(route, method=sp.Brute())
    table = _table(brute)
    dp = sp.search_route(route, method=sp.DP())
    _assert_same_optimum(dp, brute, table)
    # one tail per node: the cost-to-go depends on the node alone
    assert dp.survivors == (3, 3, 3)
    exact = sp.search_route(route)
    _assert_same_optimum(exact, brute, table)
    assert exact.survivors == dp.survivors  # the node test reduces to DP for C = I


def test_ties_duplicate_candidates_give_equal_values_and_are_pruned():
    cands = [[[1.0], [1.0], [-1.0]]] * 3  # candidates 0 and 1 coincide at every stage
    route = _route([[1.0, 0.0]], cands, [[[0, 1, 2]] * 3] * 2, [0.2, 0.1], 0.5)
    brute = sp.search_route(route, method=sp.Brute())
    table = _table(brute)
    exact = sp.search_route(route)
    _assert_same_optimum(exact, brute, table)
    ties = [s for s, v in table.items() if v == pytest.approx(brute.value, rel=1e-9)]
    assert len(ties) >= 2 and exact.route in ties and brute.route in ties
    # after each candidate, one copy of each duplicated tail survives
    assert exact.survivors[0] < exact.tails_total[0]
    assert all(len(a) <= 2 * 2 for a in exact.tails[1].after)


def test_tail_forms_are_the_plan_cost_to_go():
    route = _route(
        [[1.0, 0.0]],
        [[[1.0], [-1.0], [0.5]], [[0.0], [2.0], [-2.0]], [[1.0], [0.0], [-1.5]]],
        [[[0, 1], [1, 2], [0, 2]], [[0], [1], [2]]],
        [0.3, -0.2],
        0.7,
    )
    result = sp.search_route(route)
    plan = sp.solve(sp.sequence_problem(route, result.route))
    assert float(plan.value) == pytest.approx(result.value, rel=1e-12)
    xs = np.random.default_rng(0).normal(size=(4, 2))
    for k in range(3):
        tails = result.tails[k]
        row = [tuple(map(int, r)) for r in np.asarray(tails.nodes)].index(result.route[k:])
        xhat = np.concatenate([xs, np.ones((4, 1))], axis=1)
        mine = np.einsum("pa,ab,pb->p", xhat, np.asarray(tails.forms[row]), xhat)
        theirs = [float(plan.cost_to_go(k, x)) for x in xs]
        np.testing.assert_allclose(mine, theirs, rtol=1e-10)


def test_prune_removes_only_dominated_convex_combinations():
    P = np.array([[2.0, 0.3], [0.3, 1.0]])

    def form(p, rho):
        return np.block([[P, np.array(p)[:, None]], [np.array(p)[None, :], np.array([[rho]])]])

    ends = [form([-1.0, 0.5], 1.0), form([1.0, -0.5], 3.0)]
    above = np.stack(ends + [form([0.0, 0.0], 2.1)])  # above the chord: dominated
    below = np.stack(ends + [form([0.0, 0.0], 1.9)])  # below it: better somewhere
    eye = node_frame(np.eye(2)[:1], np.zeros(1), "form")
    assert list(prune(above, eye)) == [0, 1]
    assert list(prune(below, eye)) == [0, 1, 2]
    # form pruning is pointwise: the kept forms attain the minimum at every state
    xs = np.concatenate([np.random.default_rng(1).normal(size=(200, 2)) * 3, np.ones((200, 1))], 1)
    for forms in (above, below):
        vals = np.einsum("pa,rab,pb->pr", xs, forms, xs)
        np.testing.assert_allclose(vals[:, prune(forms, eye)].min(1), vals.min(1), rtol=1e-12)
    # duplicates: one copy is kept
    assert len(prune(np.stack([ends[0], ends[0] * (1 + 1e-14), ends[1]]), eye)) == 2


@pytest.mark.slow
def test_feedback_reselection_is_no_worse_than_the_open_loop_route(tmp_path):
    route = examples.robot_route()
    result = sp.search_route(route)
    brute = sp.search_route(route, method=sp.Brute())
    assert result.value == pytest.approx(brute.value, rel=1e-10)
    # the engine is an argument, held to its trait; the normals are its field alone
    with pytest.raises(ValueError, match=r"`engine` must follow branched tables .*got DiffraxEngine"):
        sp.reselect_route(route, result, jax.random.key(0), n_paths=2000, engine=sp.DiffraxEngine())
    with pytest.raises(TypeError, match="normals"):
        sp.reselect_route(route, result, jax.random.key(0), n_paths=2000, normals="float64")
    # `n_paths` keyword-only, checked by `monte_carlo`'s checker (an integral float too)
    with pytest.raises(TypeError, match="positional"):
        sp.reselect_route(route, result, jax.random.key(0), 2000)
    for bad in (1, 2.5, True):
        with pytest.raises(ValueError, match=rf"`n_paths` must be an integer from 2 to 2\*\*62; got {bad!r}\."):
            sp.reselect_route(route, result, jax.random.key(0), n_paths=bad)
    mc = sp.reselect_route(route, result, jax.random.key(0), n_paths=2000.0, dt=0.02, save_paths=5)
    assert mc.n_paths == 2000 and type(mc.n_paths) is int
    assert mc.open_loop_value == pytest.approx(result.value)
    # re-selection is no worse: paired with the open-loop route (same normals, same
    # bias), and against the exact open-loop cost within Monte Carlo error
    assert mc.difference_mean <= 4 * mc.difference_stderr
    assert mc.feedback_mean - 4 * mc.feedback_stderr <= mc.open_loop_value
    assert 0 < mc.switched < 1
    admissible = set(route.sequences())
    assert all(tuple(map(int, s)) in admissible for s in np.asarray(mc.nodes))
    assert mc.paths.shape == (5, len(mc.times), 4)
    from stochplan_jax import plot

    fig = plot.route_figure(route, result, mc, walls=examples.robot_route_gates())
    assert len(fig.axes) == 2 and fig.axes[0].get_xlabel().startswith("state component 0")
    # the command line runs the same re-selection and writes it to its JSON
    out = tmp_path / "route.json"
    argv = ["route", str(ROOT / "examples" / "robot_route.json"), "--paths", "2000", "--dt", "0.02"]
    assert cli.main([*argv, "--seed", "0", "--out", str(out)]) == 0
    written = json.loads(out.read_text())["reselection"]
    assert written["paths"] == 2000 and written["open_loop_value"] == pytest.approx(float(result.value))
    assert written["feedback_mc"] == pytest.approx([float(mc.feedback_mean), float(mc.feedback_stderr)], rel=1e-12)


@pytest.mark.extended
def test_open_loop_route_simulation_is_the_library_monte_carlo(monkeypatch):
    """The route's open-loop paths are `monte_carlo`'s paths of the sequence problem.

    One simulator: the same engine, grid, cost rule and normals (the same key), so the
    two agree path by path, to the rounding of two separately solved sweeps. With
    chunks of 2 blocks, the 3 blocks of 2500 paths take two chunks of one width: one
    chunk program, whose last chunk's fourth block counts zero.
    """
    from stochplan_jax._monte_carlo import _scalars

    monkeypatch.setattr(sp.EulerMaruyama, "blocks_per_device", 2)
    widths, original = [], _scalars._chunk

    def chunk(data, key, block_ids, *rest):  # a new function: traced afresh here
        widths.append(block_ids.shape[0])
        return original(data, key, block_ids, *rest)

    monkeypatch.setattr(_scalars, "_chunk", chunk)
    route = examples.robot_route()
    result = sp.search_route(route)
    mc = sp.reselect_route(route, result, jax.random.key(0), n_paths=2500, dt=0.02, save_paths=5)
    assert widths == [2]  # traced once: both chunks have the same shape
    plan = sp.solve(sp.sequence_problem(route, result.route))
    lib = sp.monte_carlo(plan, jax.random.key(0), n_paths=2500, dt=0.02, save_paths=5)
    np.testing.assert_allclose(mc.open_loop_paths, lib.paths.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(mc.times, lib.paths.t, rtol=1e-14)
    assert float(mc.open_loop_mean) == pytest.approx(float(lib.cost_mean), rel=1e-10)
    assert float(mc.open_loop_stderr) == pytest.approx(float(lib.cost_stderr), rel=1e-8)


def _stage(**kw):
    args = dict(t1=1.0, A=A, B=B, C=[[1.0, 0.0]], candidates=[[0.0], [1.0]])
    return sp.RouteStage(**(args | kw))


def test_bad_input_names_the_stage_and_candidate():
    with pytest.raises(
        ValueError, match=r"`candidates\[1\]` must have shape \(p,\) = \(1,\).*got shape \(2,\)"
    ):
        _stage(candidates=[[0.0], [1.0, 2.0]])
    with pytest.raises(
        ValueError,
        match=r"`stages\[0\].successors\[1\]` \(candidate 1 of stage 0\) must index the 2 candidates of stages\[1\] \(0..1\); got 5",
    ):
        sp.RouteProblem([0.0, 0.0], 0.0, [_stage(successors=[[0], [5]]), _stage(t1=2.0)])
    with pytest.raises(
        ValueError,
        match=r"`stages\[0\]` candidate 1: no route from it reaches the last stage.*has no successors",
    ):
        sp.RouteProblem([0.0, 0.0], 0.0, [_stage(successors=[[0], []]), _stage(t1=2.0)])
    dead = [_stage(successors=[[0, 1], [1]]), _stage(t1=2.0, successors=[[0], []]), _stage(t1=3.0)]
    with pytest.raises(ValueError, match=r"`stages\[1\]` candidate 1: no route"):
        sp.RouteProblem([0.0, 0.0], 0.0, dead)
    with pytest.raises(
        ValueError,
        match=r"`successors` must be a list with one list of indices per candidate \(2 of them\)",
    ):
        _stage(successors=[[0]])
    with pytest.raises(ValueError, match=r"`stages\[0\].successors` must be None: the last stage"):
        sp.RouteProblem([0.0, 0.0], 0.0, [_stage(successors=[[0], [0]])])
    route = sp.RouteProblem([0.0, 0.0], 0.0, [_stage(), _stage(t1=2.0)])
    with pytest.raises(
        ValueError,
        match=r"method 'dp' needs every `C_k` square.*`stages\[0\].C` has shape \(1, 2\)",
    ):
        sp.search_route(route, method=sp.DP())
    with pytest.raises(
        ValueError, match=r"`width` must be a positive integer for method 'beam'; got None"
    ):
        sp.Beam(width=None)
    with pytest.raises(ValueError, match=r"`method` must be one of"):
        sp.search_route(route, method="greedy")
    stuck = sp.RouteProblem([0.0, 0.0], 0.0, [_stage(A=np.zeros((2, 2))), _stage(t1=2.0)])
    with pytest.raises(
        ValueError,
        match=r"`stages\[0\]` candidate 0: the stage's sweep failed \(a singular Gramian",
    ):
        sp.search_route(stuck)  # x' = 0: the control cannot move the position
    with pytest.raises(ValueError, match=r"`sequence\[1\]` = 1 is not a successor"):
        sp.sequence_problem(
            sp.RouteProblem([0.0, 0.0], 0.0, [_stage(successors=[[0], [1]]), _stage(t1=2.0)]),
            (0, 1),
        )


def test_cli_route_matches_the_builder_and_reports_bad_files(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert cli.main(["route", str(ROOT / "examples" / "robot_route.json"), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result) >= {"route", "value", "method", "sequences_total", "sequences_evaluated"}
    built = sp.search_route(examples.robot_route())
    assert result["value"] == pytest.approx(built.value, rel=1e-12)
    assert tuple(result["route"]) == built.route and result["method"] == "exact"
    route = examples.robot_route()
    for k, (w, j) in enumerate(zip(result["waypoints"], built.route, strict=True)):
        assert w["candidate"] == j and w["t"] == float(route.stages[k].t1)
        np.testing.assert_allclose(w["target"], route.stages[k].candidates[j])
    assert f"{result['value']:.10g}" in capsys.readouterr().out
    data = json.loads((ROOT / "examples" / "robot_route.json").read_text())
    data["stages"][0]["successors"][1] = [0, 7]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    assert cli.main(["route", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "`stages[0].successors[1]` (candidate 1 of stage 0) must index the 2 candidates" in err
    assert "Traceback" not in err
    data["stages"][0]["successors"][1] = [0]
    data["stages"][1]["candidates"][0] = [0.0, 1.0, 2.0]
    bad.write_text(json.dumps(data))
    assert cli.main(["route", str(bad), "--method", "dp"]) == 2
    assert "stages[1]: `candidates[0]` must have shape (p,) = (2,)" in capsys.readouterr().err
    assert cli.main(["route", str(bad), "--method", "beam"]) == 2
    assert "`--method beam` needs `--beam-width K`" in capsys.readouterr().err


def test_brute_force_counts_the_sequences_before_enumerating_them():
    """12 stages x 6 candidates (2.2e9 sequences) are refused at once, with the count
    and the methods that scale; a limit of None or above the count runs."""
    cands = [[float(j)] for j in range(6)]
    big = sp.RouteProblem([0.0, 0.0], 0.0, [_stage(t1=k + 1.0, candidates=cands) for k in range(12)])
    with pytest.raises(ValueError, match=r"the route has 2,176,782,336 admissible sequences, more than `max_sequences` = 1,000,000.*Use `Exact\(\)`"):
        sp.search_route(big, method=sp.Brute())
    route = sp.examples.robot_route()
    with pytest.raises(ValueError, match=r"the route has 8 admissible sequences, more than `max_sequences` = 7"):
        sp.search_route(route, method=sp.Brute(max_sequences=7))
    for bad in (0, -1, 2.5, True, "10"):
        with pytest.raises(ValueError, match=r"`max_sequences` must be a positive integer or None"):
            sp.Brute(max_sequences=bad)


def test_route_arguments_are_checked():
    route = sp.examples.robot_route()
    for call, match in [
        # an index past the last candidate, or a negative one, picked another candidate
        (lambda: route.stages[0].stage(99), r"`j` must be a candidate index in 0..2; got 99"),
        (lambda: route.stages[0].stage(-1), r"`j` must be a candidate index in 0..2; got -1"),
        (lambda: route.successors(0, 99), r"`j` must be a candidate index of stage 0 in 0..2; got 99"),
        (lambda: route.successors(-1, 0), r"`k` must be a stage index with a next stage in 0..2; got -1"),
        (lambda: sp.search_route(None), r"`route` must be a stochplan_jax.RouteProblem .*got NoneType"),
        (lambda: sp.search_route(sp.examples.robot()), r"`route` must be a .*got Problem"),
        (lambda: sp.sequence_problem(route, [0.5, 0, 0, 0]), r"`sequence\[0\]` must be an integer candidate index; got 0.5"),
        (lambda: sp.sequence_problem(route, "0000"), r"`sequence` must be a list of candidate indices"),
        (lambda: sp.sequence_problem(route, None), r"`sequence` must be a list of candidate indices"),
        (lambda: sp.Exact(rtol=-1.0), r"`rtol` must be a finite number >= 0; got -1.0"),
        (lambda: sp.Beam(2, rtol=float("nan")), r"`rtol` must be a finite number >= 0; got nan"),
        (lambda: sp.reselect_route(route, None, jax.random.key(0), n_paths=100, dt=0.1), r"`result` must be the RouteResult"),
    ]:
        with pytest.raises(ValueError, match=match):
            call()
    # numpy integers stay indices
    assert route.successors(np.int64(0), np.int64(0)) == route.successors(0, 0)
