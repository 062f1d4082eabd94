"""Problem and route files: what the loader refuses, each error named by the file's key
path (all of a file's errors at once), and files it cannot take (missing, not parsable,
too large, a key given twice, an integer too long, a bad value of megabytes)."""

import json

import numpy as np
import pytest
from helpers import ROBOT, ROOT, _write, stage

import stochplan_jax as sp

GOOD = {
    "x0": [0.0, 0.0],
    "dynamics": {"A": [[0, 1], [0, 0]], "B": [[0], [1]]},
    "stages": [{"t": 1.0, "constraint": {"C": [[1, 0]], "alpha": [1.0]}}],
}


def _with(path_keys, value):
    data = json.loads(json.dumps(GOOD))
    target = data
    for key in path_keys[:-1]:
        target = target[key]
    target[path_keys[-1]] = value
    return data


@pytest.mark.strict
@pytest.mark.parametrize(
    "data,match",
    [
        (_with(["bogus"], 1), r"Unknown key `bogus`"),
        (
            _with(["stages", 0, "constraint", "gamma"], 1),
            r"Unknown key `stages\[0\].constraint.gamma`",
        ),
        (_with(["dynamics", "C"], 1), r"Unknown key `dynamics.C`"),
        (
            _with(["stages", 0, "constraint", "alpha"], ["a"]),
            r"`stages\[0\].constraint.alpha` must be a number or a nested list of numbers",
        ),
        (
            _with(["stages", 0, "constraint", "alpha"], [1.0, 2.0]),
            r"stages\[0\].constraint: `alpha` must have shape \(1,\)",
        ),
        (
            _with(["dynamics", "A"], [[0, 1], [0]]),
            r"`dynamics.A` must be a rectangular nested list",
        ),
        (_with(["stages", 0, "t"], True), r"`stages\[0\].t` must be a number"),
        (
            _with(["stages", 0, "penalty"], {"weight": -2.0}),
            r"stages\[0\].penalty: `weight` must be >= 0",
        ),
        (
            _with(["stages", 0, "cost"], {"R": [[0.0]]}),
            r"^stages\[0\]\.cost\.R: `R` must be positive definite",
        ),
        (_with(["stages"], []), r"`stages` must be a non-empty list"),
        (
            _with(["stages"], [{"constraint": {"C": [[1, 0]], "alpha": [1.0]}}]),
            r"Missing required key `stages\[0\].t`",
        ),
        (
            _with(["stages", 0, "constraint"], {"C": [[1, 0]]}),
            r"Missing required key `stages\[0\].constraint.alpha`",
        ),
        (_with(["x0"], [0.0, 0.0, 1.0]), r"problem: `x0` must have shape \(2,\)"),
        ({k: v for k, v in GOOD.items() if k != "dynamics"}, r"Missing `stages\[0\].dynamics.A`"),
        (
            _with(
                ["stages", 0, "dynamics"], {"A": [[0, 1], [0, 0]], "B": [[0, 1], [1, 0]], "X": 1}
            ),
            r"Unknown key `stages\[0\].dynamics.X`",
        ),
        (_with(["name"], 3), r"`name` must be a string"),
    ],
)
def test_problem_file_errors(tmp_path, data, match):
    with pytest.raises(ValueError, match=match):
        sp.load_problem(_write(tmp_path, data))


@pytest.mark.strict
def test_problem_file_not_found_and_not_parsable(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"Problem file `.*nope.json` does not exist"):
        sp.load_problem(tmp_path / "nope.json")
    with pytest.raises(ValueError, match=r"is not valid JSON"):
        sp.load_problem(_write(tmp_path, "{x0: [1"))
    with pytest.raises(ValueError, match=r"is not valid TOML"):
        sp.load_problem(_write(tmp_path, "x0 = [1", name="p.toml"))


@pytest.mark.strict
def test_top_level_file_values_are_named_by_key_path(tmp_path):
    data = _with(["cost"], {"Q": [[1.0]]})
    # a top-level default is the error of its own key, reported once (not per stage)
    with pytest.raises(ValueError, match=r"^cost\.Q: `Q` must have shape \(2, 2\)"):
        sp.load_problem(_write(tmp_path, data))


def test_a_file_reports_every_error_at_once_first_first(tmp_path):
    data = {
        "x0": [0.0, "a"],
        "dynamics": {"A": [[0, 1], [0, 0]], "B": [[0], [1]]},
        "stages": [
            {"t": 1.0, "penalty": {"weight": -1.0}, "constraint": {"C": [[1, 0]], "alpha": [1.0]}},
            {"t": "two", "cost": {"R": [[0.0]]}, "constraint": {"C": [[1, 0]], "alpha": [2.0]}},
        ],
    }
    with pytest.raises(ValueError) as info:
        sp.load_problem(_write(tmp_path, data))
    lines = str(info.value).splitlines()
    assert lines[0] == "Problem file has 4 errors:"
    assert lines[1].startswith("  - `x0` must be a number or a nested list of numbers")
    assert lines[2].startswith("  - stages[0].penalty: `weight` must be >= 0")
    assert lines[3].startswith("  - `stages[1].t` must be a number")
    assert lines[4].startswith("  - stages[1].cost.R: `R` must be positive definite")
    assert "(2.3)" not in lines[4]  # condition (2.3) is about Q - S R^-1 S^T
    assert len(lines) == 5


def test_file_errors_use_the_file_key_names(tmp_path):
    two = [{"t": 2.0, "constraint": {"C": [[1, 0]], "alpha": [1.0]}}, {"t": 1.0}]
    with pytest.raises(
        ValueError, match=r"`stages\[1\]\.t` = 1\.0 must be > `stages\[0\]\.t` = 2\.0"
    ):
        sp.load_problem(_write(tmp_path, _with(["stages"], two)))
    with pytest.raises(ValueError, match=r"^stages\[0\]\.t: `t` must have shape \(\)"):
        sp.load_problem(_write(tmp_path, _with(["stages", 0, "t"], [1.0, 2.0])))
    # a wrong top-level `dynamics.G` is that key's error, once, whatever the stage count
    data = _with(["dynamics", "G"], [[[0.0]], [[0.0]]])
    data["stages"].append({"t": 2.0})
    with pytest.raises(
        ValueError, match=r"^dynamics\.G: `G` must have shape \(n, n, d\) = \(2, 2, d\)"
    ) as info:
        sp.load_problem(_write(tmp_path, data))
    assert "stages[" not in str(info.value) and "\n" not in str(info.value)


def test_the_toml_example_is_the_json_one():
    from pathlib import Path

    import jax

    root = Path(__file__).resolve().parents[1] / "examples"
    name, from_toml = sp.read_problem_file(root / "robot.toml")
    from_json = sp.load_problem(root / "robot.json")
    assert name == "robot"
    for a, b in zip(jax.tree.leaves(from_toml), jax.tree.leaves(from_json), strict=True):
        np.testing.assert_array_equal(a, b)


def test_file_paths_and_path_functionals_are_checked(robot_plan):
    import jax

    plan, _ = robot_plan
    for call, match in [
        # pathlib's own TypeError ("expected str, bytes or os.PathLike object") before
        (lambda: sp.load_problem(None), r"`path` must be the Problem file's path .*got None"),
        (lambda: sp.read_route_file(5), r"`path` must be the Route file's path .*got 5"),
        # accepted, then "'int' object is not callable" inside the run
        (lambda: sp.Terminal(5), r"`Terminal\(fn\)` needs a function .*got 5 \(int\)"),
        (
            lambda: sp.monte_carlo(
                plan,
                jax.random.key(0),
                n_paths=8,
                dt=0.5,
                functionals={1: sp.Terminal(lambda t, x: x[0])},
            ),
            r"`functionals` must be keyed by non-empty names \(str\); got the key 1",
        ),
    ]:
        with pytest.raises(ValueError, match=match):
            call()


def test_noise_dimensions_that_differ_name_both_fields(tmp_path):
    """Neither `G` nor `H` is blamed alone: both are named with their d."""
    both = r"noise dimension d .*: `G` has d = 2, `H` has d = 3\."
    with pytest.raises(ValueError, match=both):
        stage(G=np.zeros((2, 2, 2)), H=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match=r"`G` has d = 2, `G0` has d = 1\."):
        stage(G=np.zeros((2, 2, 2)), G0=np.zeros((2, 1)))
    data = _with(["dynamics", "G"], np.zeros((2, 2, 2)).tolist())
    data["stages"][0]["dynamics"] = {"H": np.zeros((1, 2, 3)).tolist()}
    with pytest.raises(
        ValueError,
        match=r"stages\[0\]: The noise fields .*`dynamics.G` has d = 2, `stages\[0\].dynamics.H` has d = 3",
    ):
        sp.load_problem(_write(tmp_path, data))


def test_a_file_too_large_is_refused_before_it_is_read(tmp_path, monkeypatch):
    """A sparse 200 GB file is refused by its size, not read (which ended in a
    MemoryError); so is a file that grows past the limit while it is read."""
    from stochplan_jax import _io

    sparse = tmp_path / "sparse.json"
    with sparse.open("wb") as f:
        f.truncate(200 * 2**30)
    with pytest.raises(
        ValueError,
        match=r"sparse.json` is 214,748,364,800 bytes; a problem file may be at most 67,108,864 bytes \(64 MiB\)",
    ):
        sp.load_problem(sparse)
    route = tmp_path / "route.json"
    route.write_bytes(b"{}" + b" " * 200)
    monkeypatch.setattr(_io, "MAX_FILE_BYTES", 100)
    with pytest.raises(
        ValueError, match=r"route.json` is 20[0-9] bytes; a route file may be at most 100 bytes"
    ):
        sp.read_route_file(route)


def test_a_bad_value_is_not_echoed_whole(tmp_path):
    """A bad value of megabytes is cut to its start and its shape in the message."""
    robot = json.loads(ROBOT.read_text())
    path = tmp_path / "big.json"
    path.write_text(json.dumps(robot | {"x0": [["a"] * 1000] * 1000}))
    with pytest.raises(
        ValueError,
        match=r"`x0` must be a number or a nested list of numbers; got \[\['a', 'a', .*\(a list of shape \(1000, 1000\)\)",
    ) as info:
        sp.load_problem(path)
    assert len(str(info.value)) < 600


def test_a_key_given_twice_is_refused(tmp_path):
    path = tmp_path / "p.json"
    text = ROBOT.read_text()
    path.write_text(text.replace('"name": "robot",', '"name": "robot", "name": "other",', 1))
    with pytest.raises(
        ValueError, match=r"p.json` is not valid JSON: the key 'name' appears twice"
    ):
        sp.load_problem(path)


def test_an_integer_too_long_to_read_is_placed_in_the_file(tmp_path):
    """Python refuses to read an integer of more than 4300 digits, and its message names
    neither the file's line nor the key: the loader says both."""
    text = (ROOT / "examples" / "robot.toml").read_text()
    assert "t0 = 0.0" in text
    long = tmp_path / "long.toml"
    long.write_text(text.replace("t0 = 0.0", "t0 = " + "7" * 10**6))
    line = text[: text.index("t0 = 0.0")].count("\n") + 1
    with pytest.raises(
        ValueError,
        match=rf"long.toml`, line {line}, column 6 \(after 't0 ='\): an integer of 1,000,000 digits, beyond any value",
    ):
        sp.load_problem(long)
    data = json.loads((ROOT / "examples" / "robot.json").read_text())
    data["t0"] = 12345
    as_json = tmp_path / "long.json"
    as_json.write_text(json.dumps(data, indent=1).replace("12345", "-" + "9" * 5000))
    with pytest.raises(
        ValueError,
        match=r"long.json`, line \d+, column \d+ \(after '\"t0\":'\): an integer of 5,000 digits",
    ):
        sp.load_problem(as_json)
