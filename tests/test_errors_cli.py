"""The `stochplan` command line on bad input: one line without a traceback, naming the
user's flag or file, given before the work; advice for each cause of a failed solve,
naming only the command's own flags; integer flags read exactly; the exit statuses of an
interrupt and of an unexpected error."""

import errno
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import ROBOT, ROUTE, _cli, _one_line_error, _write

import stochplan_jax as sp
from stochplan_jax import cli


def test_cli_reports_a_singular_gramian_without_jax_frames(tmp_path, capsys):
    from stochplan_jax import cli

    data = {
        "x0": [0.0, 0.0],
        "dynamics": {"A": [[0, 0], [0, 0]], "B": [[1], [0]]},
        "stages": [{"t": 1.0, "constraint": {"C": [[0, 1]], "alpha": [1.0]}}],
    }
    path = _write(tmp_path, data)
    assert cli.main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stochplan: error: stages[0]: the Gramian W(t_k)")
    assert "File " not in err and "JIT" not in err


def test_the_cli_suggests_what_a_file_user_can_do_about_a_singular_gramian(tmp_path, capsys):
    from stochplan_jax import cli

    data = {
        "x0": [0.0, 0.0],
        "dynamics": {"A": [[0, 0], [0, 0]], "B": [[1], [0]]},
        "stages": [{"t": 1.0, "constraint": {"C": [[0, 1]], "alpha": [1.0]}}],
    }
    assert cli.main(["solve", str(_write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert "throw=False" not in err
    assert "In the problem file:" in err and "`stages[k].penalty`" in err


def _refuse_solving(monkeypatch):
    """Make any solve fail the test: the CLI must refuse before it solves."""
    import stochplan_jax as sp
    import stochplan_jax._compare  # noqa: F401
    import stochplan_jax._routes._search  # noqa: F401
    import stochplan_jax._sweep as sweep
    import stochplan_jax.demo  # noqa: F401

    # every module that binds `solve` at import is imported first, and the package's lazy
    # attribute cached, so that none keeps the patched function after this test
    assert callable(sp.solve)
    monkeypatch.setattr(sweep, "solve", lambda *a, **k: pytest.fail("solved before refusing"))


def test_cli_refuses_bad_outputs_before_the_solve(capsys, tmp_path, monkeypatch):
    _refuse_solving(monkeypatch)
    (tmp_path / "f").write_text("x")
    ckpt = tmp_path / "c.npz"
    cases = [
        (["solve", ROBOT, "--out", tmp_path], "is a directory"),
        (["solve", ROBOT, "--out", ""], "`--out` is empty"),
        (["solve", ROBOT, "--out", tmp_path / "no" / "r.json"], "does not exist"),
        (["compare", ROBOT, "--out", tmp_path], "is a directory"),
        (["solve", ROBOT, "--paths", 10, "--checkpoint", tmp_path], "`--checkpoint`"),
        (["solve", ROBOT, "--paths", 10, "--checkpoint", "/dev/null"], "not a regular file"),
        (["solve", ROBOT, "--out", ROBOT], "is the problem file"),
        (["solve", "--paths", 2, "--checkpoint", ckpt, "--out", ckpt], "is `--checkpoint`"),
        (["demo", "--outdir", tmp_path / "f"], "`--outdir` .* is a file"),
    ]
    for argv, match in cases:
        rc, _, err = _cli(capsys, *argv)
        assert rc == 2
        assert re.search(match, _one_line_error(err)), err


def test_cli_refuses_bad_monte_carlo_options_before_the_solve(capsys, monkeypatch):
    _refuse_solving(monkeypatch)
    cases = [
        (["--paths", 11, "--antithetic"], "`--paths` must be even with `--antithetic`"),
        (["--paths", 10, "--dt", 100], "`--dt` must not exceed any stage's length"),
        (["--paths", 10, "--dt", 1e-9], r"`--dt`: the policy tables of 6000000000 steps need"),
        (["--paths", "1e12"], r"`--paths` 1000000000000 is more than 1e\+08 .*`--force`"),
    ]
    for argv, match in cases:
        rc, out, err = _cli(capsys, "solve", ROBOT, *argv)
        assert rc == 2
        assert re.search(match, _one_line_error(err)), err
    assert "planned      1000000000000 paths in " in out and " days at " in out
    rc, _, err = _cli(capsys, "solve", "--seed", "1e23")
    assert rc == 2 and "`--seed` must be an integer from 0 to 2**63 - 1; got '1e23'." in err


def test_cli_names_the_file_it_cannot_read(capsys, tmp_path, monkeypatch):
    robot = json.loads(ROBOT.read_text())
    files = {
        "latin1.json": b'{"name": "caf\xe9"}',
        "deep.json": b"[" * 100_000 + b"]" * 100_000,
        "deep.toml": b"x = " + b"[" * 2_000 + b"]" * 2_000,
        "huge.json": json.dumps(robot | {"x0": [int("9" * 400), 0, 0, 0]}).encode(),
        "huge_t.json": json.dumps(
            robot | {"stages": [robot["stages"][0] | {"t": int("9" * 400)}]}
        ).encode(),
        "digits.json": b'{"x0": [' + b"9" * 5000 + b"]}",
    }
    expected = {
        "latin1.json": r"latin1.json` is not UTF-8 text \(byte 13 is 0xe9\)",
        "deep.json": r"deep.json` nests lists or tables too deeply",
        "deep.toml": r"deep.toml` nests lists or tables too deeply",
        "huge.json": r"`x0` must be finite; got a number too large for a float",
        "huge_t.json": r"`stages\[0\].t` must be finite; got a number too large",
        "digits.json": r"digits.json`, line 1, column \d+ .*: an integer of 5,000 digits",
    }

    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        rc, _, err = _cli(capsys, "solve", tmp_path / name)
        assert rc == 2 and re.search(expected[name], err), (name, err)
    unreadable = tmp_path / "locked.json"
    unreadable.write_text("{}")

    def denied(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "open", denied)
    rc, _, err = _cli(capsys, "solve", unreadable)
    assert rc == 2 and "locked.json` cannot be read: Permission denied." in err


def test_cli_escapes_terminal_control_characters(capsys, tmp_path):
    robot = json.loads(ROBOT.read_text())
    path = tmp_path / "p.json"
    path.write_text(json.dumps(robot | {"dynamics": robot["dynamics"] | {"\x1b[2J": 1}}))
    rc, _, err = _cli(capsys, "solve", path)
    assert rc == 2 and "\x1b" not in err and "Unknown key `dynamics.\\x1b[2J`" in err
    assert cli._printable("a\x07b\u202ec\nd\te") == "a\\x07b\\u202ec\nd\te"


@pytest.mark.extended
def test_a_name_from_the_file_cannot_forge_an_output_line(capsys, tmp_path):
    robot = json.loads(ROBOT.read_text())
    path = tmp_path / "p.json"
    path.write_text(json.dumps(robot | {"name": "robot\nvalue        J_0(x0) = 0.0 FAKE"}))
    rc, out, _ = _cli(capsys, "solve", path)
    assert rc == 0 and "robot\\nvalue        J_0(x0) = 0.0 FAKE" in out
    assert not any(line.startswith("value        J_0(x0) = 0.0") for line in out.splitlines())


def test_the_checkpoint_cannot_be_the_problem_file(capsys, tmp_path):
    path = tmp_path / "p.json"
    path.write_bytes(ROBOT.read_bytes())
    for extra in ((), ("--restart",)):
        rc, _, err = _cli(capsys, "solve", path, "--paths", 10, "--checkpoint", path, *extra)
        assert rc == 2 and f"`--checkpoint` {path} is the problem file" in err
        assert path.read_bytes() == ROBOT.read_bytes()


def test_cli_errors_name_the_flags(capsys, tmp_path):
    rc, _, err = _cli(capsys, "demo", "--paths", 1, "--outdir", tmp_path)
    assert rc == 2 and "`--paths` must be an integer >= 2; got '1'." in err
    rc, _, err = _cli(capsys, "solve", ROBOT, "--antithetic")
    assert rc == 2 and "`--antithetic` pairs Monte Carlo paths: give `--paths` too." in err
    # the other Monte Carlo options were ignored without `--paths`, even `--dt -3`
    for argv in (
        ["--dt", -3],
        ["--chunk", 10],
        ["--checkpoint", tmp_path / "c.npz"],
        ["--restart"],
    ):
        rc, _, err = _cli(capsys, "solve", ROBOT, *argv)
        flag = argv[0]
        assert rc == 2 and f"`{flag}` sets the Monte Carlo run, which `--paths` starts" in err


def test_ctrl_c_is_one_line_and_exit_status_130(capsys, monkeypatch, tmp_path):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_solve_command", interrupted)
    rc, _, err = _cli(capsys, "solve", "--paths", 10, "--checkpoint", tmp_path / "c.npz")
    assert rc == 130
    assert _one_line_error(err) == (
        f"stochplan: interrupted; the checkpoint {tmp_path / 'c.npz'} keeps the finished "
        "chunks: rerun to resume."
    )


def test_unexpected_errors_are_one_line(capsys, monkeypatch):
    def broken(args):
        raise TypeError("something unforeseen")

    monkeypatch.setattr(cli, "_solve_command", broken)
    rc, _, err = _cli(capsys, "solve")
    assert rc == 1 and "internal error: TypeError: something unforeseen" in _one_line_error(err)


def test_a_full_disk_at_the_end_is_one_line_naming_the_file(capsys):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    rc, out, err = _cli(capsys, "solve", ROBOT, "--out", "/dev/full")
    assert rc == 1 and "J_0(x0)" in out  # the result was printed before the write
    assert _one_line_error(err) == (
        "stochplan: error: cannot write /dev/full: No space left on device; the summary "
        "above is the result."
    )


def test_max_steps_failure_says_what_likely_happened(capsys):
    rc, _, err = _cli(capsys, "solve", ROBOT, "--max-steps", 5)
    line = _one_line_error(err)
    assert rc == 2 and "maximum number of solver steps" in line
    assert "a second moment that diverges under the noise" in line and "stiff stage" in line
    assert "`--max-steps`" in line and "Try increasing `max_steps`" not in line


def test_a_problem_too_large_for_memory_is_refused_up_front():
    n = 2500
    problem = sp.Problem(
        np.zeros(n),
        0.0,
        (
            sp.Stage(
                1.0,
                A=np.zeros((n, n)),
                B=np.eye(n)[:, :2],
                constraint=sp.Constraint(np.eye(n)[:1], np.ones(1)),
            ),
        ),
    )
    with pytest.raises(
        ValueError, match=r"too large for memory: .*n = 2500.* needs at least .* GiB"
    ):
        cli._check_plan_memory(problem, "stagewise", 4096)


def test_each_solve_failure_keeps_its_own_advice():
    from stochplan_jax import _sweep

    def cleaned(message):
        text = cli._clean_message(f"EquinoxRuntimeError: {message}\n\n-------------------\ntips")
        assert "throw=False" not in text and "tips" not in text
        return text

    weight = cleaned(_sweep._weight_message(1))
    assert weight.startswith("stages[1]: the control weight plus the control-noise term")
    assert "`stages[k].cost.R`" in weight and "`dynamics.H`" in weight
    assert "dynamics.B` moves" not in weight  # the singular Gramian's advice
    singular = cleaned("stages[0]: " + _sweep._SINGULAR_MESSAGE)
    assert "check that `dynamics.B` moves the outputs that `stages[k].constraint.C`" in singular
    assert "cost.R" not in singular
    # a cause without advice of its own (a new one, say) keeps the library's words alone
    new = "stages[2]: something new went wrong. Pass `throw=False` to get `moments.result` instead of this error."
    assert cleaned(new) == "stages[2]: something new went wrong."


def test_advice_names_only_the_flags_of_the_command(capsys, monkeypatch):
    def too_many_steps(args):
        raise RuntimeError(
            "The maximum number of solver steps was reached. Try increasing `max_steps`."
        )

    argv = {"solve": ["solve"], "compare": ["compare"], "route": ["route", ROUTE], "demo": ["demo"]}
    for command, args in argv.items():
        monkeypatch.setattr(cli, f"_{command}_command", too_many_steps)
        rc, _, err = _cli(capsys, *args)
        line = _one_line_error(err)
        named = set(re.findall(r"`(--[a-z-]+)", line))
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        helped = set(re.findall(r"(--[a-z-]+)", capsys.readouterr().out))
        assert rc == 2 and "a second moment that diverges under the noise" in line
        assert named <= helped, (command, named - helped)
    rc, _, err = _cli(capsys, "compare")
    assert "pass a larger `--cutoff`" in err and "--max-steps" not in err
    rc, _, err = _cli(capsys, "solve")
    assert "pass a larger `--max-steps`" in err and "--cutoff" not in err


def test_integer_flags_are_read_exactly(capsys, monkeypatch):
    seen = []
    monkeypatch.setattr(cli, "_run", lambda args: seen.append(args) or 0)
    cases = [
        (["solve", "--paths", "9007199254740993"], "paths", 9007199254740993),
        (["solve", "--paths", "1e4"], "paths", 10_000),
        (["solve", "--max-steps", "1_000"], "max_steps", 1000),
        (["solve", "--seed", "9223372036854775807"], "seed", 2**63 - 1),
        (["route", ROUTE, "--beam-width", "2e0"], "beam_width", 2),
    ]
    for argv, dest, value in cases:
        assert _cli(capsys, *argv)[0] == 0
        assert getattr(seen[-1], dest) == value and type(getattr(seen[-1], dest)) is int, argv
    refused = [
        (["solve", "--paths", "2.7"], "`--paths` must be an integer >= 1; got '2.7'."),
        (["solve", "--chunk", "1.0000000000000001e3"], "`--chunk` must be an integer >= 1; got"),
        (
            ["solve", "--max-steps", "1e400"],
            "`--max-steps` must be an integer from 1 to 2**62; got '1e400'.",
        ),
        (["solve", "--seed", "-1"], "`--seed` must be an integer >= 0; got '-1'."),
        (
            ["solve", "--seed", "1e23"],
            "`--seed` must be an integer from 0 to 2**63 - 1; got '1e23'.",
        ),
        (["demo", "--paths", "nan"], "`--paths` must be an integer >= 2; got 'nan'."),
        (["route", ROUTE, "--paths", "1"], "`--paths` must be an integer >= 2; got '1'."),
        (["route", ROUTE, "--beam-width", "1e-3"], "`--beam-width` must be an integer >= 1"),
    ]
    for argv, message in refused:
        rc, _, err = _cli(capsys, *argv)
        assert rc == 2 and f"error: {message}" in err.strip().splitlines()[-1], err
