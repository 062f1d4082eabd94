"""Hardening (issue 18): the CLI never shows a traceback, output files are replaced
safely, and checkpoints prove their integrity."""

import errno
import json
import os
import re
import stat
from pathlib import Path

import jax
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax import _output, cli
from stochplan_jax._io import write_json_atomic
from stochplan_jax._monte_carlo import _checkpoint

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "examples" / "robot.json"


def _cli(capsys, *argv) -> tuple[int, str, str]:
    """`cli.main(argv)` in this process: its exit status, stdout and stderr."""
    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def _one_line_error(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    return lines[0]


# -- output files: checked before the work, replaced safely


def test_output_locations_are_checked_before_the_work(tmp_path, monkeypatch):
    cases = [
        ("", "`--out` is empty"),
        (tmp_path, "is a directory"),
        (tmp_path / "missing" / "r.json", "the directory .*missing does not exist"),
        ("/proc/stochplan-r.json", "cannot be written: no file can be created in /proc"),
    ]
    for path, match in cases:
        with pytest.raises(ValueError, match=match):
            _output.check_writable(path, "--out")
    _output.check_writable(tmp_path / "new.json", "--out")  # fine: nothing is left there
    _output.check_writable("/dev/null", "--out")
    assert list(tmp_path.iterdir()) == []

    def read_only(*args, **kwargs):  # as root, a chmod does not stop a write: a stand-in
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(_output.tempfile, "mkstemp", read_only)
    with pytest.raises(ValueError, match=r"`--checkpoint` .*c.npz cannot be written: .*Permission"):
        _output.check_writable(tmp_path / "c.npz", "--checkpoint")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_directory_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        with pytest.raises(ValueError, match="cannot be written"):
            _output.check_writable(locked / "r.json", "--out")
    finally:
        locked.chmod(0o755)


def test_output_directories_are_checked(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match=r"`--outdir` .*f is a file"):
        _output.check_directory(tmp_path / "f", "--outdir")
    with pytest.raises(ValueError, match="lies under the file"):
        _output.check_directory(tmp_path / "f" / "sub", "--outdir")
    _output.check_directory(tmp_path / "new" / "deeper", "--outdir")


def test_writes_follow_symlinks_keep_modes_and_spare_devices(tmp_path):
    target = tmp_path / "target.json"
    target.write_text("{}")
    target.chmod(0o644)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_json_atomic({"a": 1}, link)
    assert link.is_symlink() and json.loads(target.read_text()) == {"a": 1}
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # not mkstemp's 600
    target.chmod(0o640)
    write_json_atomic({"a": 2}, target)
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    umask = os.umask(0o022)
    try:
        write_json_atomic({"a": 3}, tmp_path / "new.json")
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "new.json").stat().st_mode) == 0o644
    write_json_atomic({"a": 4}, "/dev/null")  # written in place, never replaced
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "new.json", "target.json"]


def test_a_failed_write_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    path.write_text('{"old": true}')

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(_output.os, "fsync", full)
    with pytest.raises(OSError, match=r"cannot write .*r.json: No space left on device") as info:
        write_json_atomic({"new": True}, path)
    assert info.value.errno == errno.ENOSPC
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left


def test_json_is_strict_non_finite_values_are_null_with_a_reason(tmp_path):
    path = tmp_path / "r.json"
    write_json_atomic({"a": float("nan"), "b": {"c": [1.0, float("inf")]}, "d": 2.0}, path)
    text = path.read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert data["a"] is None and data["b"]["c"] == [1.0, None] and data["d"] == 2.0
    assert data["non_finite"]["keys"] == ["a", "b.c"]
    assert "not finite" in data["non_finite"]["reason"]


def test_one_path_gives_null_standard_errors_with_the_reason(robot_plan):
    from stochplan_jax._io import monte_carlo_dict

    plan, mom = robot_plan
    mc = sp.monte_carlo(plan, jax.random.key(0), n_paths=1, dt=0.5)
    block = monte_carlo_dict(mc, 0, 0.5, exact=mom)
    assert block["cost_stderr"] is None and block["cost_z"] is None
    assert block["stages"][0]["mean_stderr"] is None and block["stages"][0]["cov"] is None
    assert "at least 2 sampling units" in block["null_values"]
    assert np.isfinite(block["cost_mean"])
    text = cli.monte_carlo_summary(block, {"expected_cost": 1.0, "stages": [{"mean": [0.0]}] * 2})
    assert "+- n/a" in text and "nan" not in text.lower()


# -- the command line: one line, naming the user's input, before the work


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


def test_a_file_too_large_is_refused_before_it_is_read(tmp_path, monkeypatch):
    """A sparse 200 GB file is refused by its size, not read (which ended in a
    MemoryError); so is a file that grows past the limit while it is read."""
    from stochplan_jax import _io

    sparse = tmp_path / "sparse.json"
    with sparse.open("wb") as f:
        f.truncate(200 * 2**30)
    with pytest.raises(ValueError, match=r"sparse.json` is 214,748,364,800 bytes; a problem file may be at most 67,108,864 bytes \(64 MiB\)"):
        sp.load_problem(sparse)
    route = tmp_path / "route.json"
    route.write_bytes(b"{}" + b" " * 200)
    monkeypatch.setattr(_io, "MAX_FILE_BYTES", 100)
    with pytest.raises(ValueError, match=r"route.json` is 20[0-9] bytes; a route file may be at most 100 bytes"):
        sp.read_route_file(route)


def test_a_bad_value_is_not_echoed_whole(tmp_path):
    """A bad value of megabytes is cut to its start and its shape in the message."""
    robot = json.loads(ROBOT.read_text())
    path = tmp_path / "big.json"
    path.write_text(json.dumps(robot | {"x0": [["a"] * 1000] * 1000}))
    with pytest.raises(ValueError, match=r"`x0` must be a number or a nested list of numbers; got \[\['a', 'a', .*\(a list of shape \(1000, 1000\)\)") as info:
        sp.load_problem(path)
    assert len(str(info.value)) < 600


def test_a_key_given_twice_is_refused(tmp_path):
    path = tmp_path / "p.json"
    text = ROBOT.read_text()
    path.write_text(text.replace('"name": "robot",', '"name": "robot", "name": "other",', 1))
    with pytest.raises(ValueError, match=r"p.json` is not valid JSON: the key 'name' appears twice"):
        sp.load_problem(path)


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
    for argv in (["--dt", -3], ["--chunk", 10], ["--checkpoint", tmp_path / "c.npz"], ["--restart"]):
        rc, _, err = _cli(capsys, "solve", ROBOT, *argv)
        flag = argv[0]
        assert rc == 2 and f"`{flag}` sets the Monte Carlo run, which `--paths` starts" in err


def test_a_step_too_small_to_count_is_refused(robot_plan):
    plan, _ = robot_plan
    with pytest.raises(ValueError, match=r"`dt` must be a step size that divides stage 0"):
        sp.monte_carlo(plan, jax.random.key(0), n_paths=10, dt=5e-324)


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
    with pytest.raises(ValueError, match=r"too large for memory: .*n = 2500.* needs at least .* GiB"):
        cli._check_plan_memory(problem, "stagewise", 4096)


# -- checkpoints prove their integrity

N_PATHS, CHUNK, DT = 4096, 2048, 0.5  # two chunks (of 2 blocks: one per CPU device)


@pytest.fixture(scope="module")
def finished_checkpoint(robot_plan, tmp_path_factory):
    """A finished run's checkpoint (2 of 2 chunks) and the run's result."""
    plan, _ = robot_plan
    path = tmp_path_factory.mktemp("ckpt") / "run.npz"
    mc = _run(plan, path)
    assert mc.chunks == 2 and mc.resumed_chunks == 0
    return path.read_bytes(), mc


def _run(plan, path, **kwargs):
    return sp.monte_carlo(
        plan, jax.random.key(3), n_paths=N_PATHS, dt=DT, chunk=CHUNK, checkpoint=path, **kwargs
    )


def _forge(path: Path, **changes) -> None:
    """Rewrite a checkpoint with `changes`, its checksum recomputed: valid-looking."""
    with np.load(path) as data:
        entries = {k: data[k] for k in data.files}
    entries |= changes
    count = len([k for k in entries if k.startswith("leaf")])
    leaves = [np.asarray(entries[f"leaf{i}"]) for i in range(count)]
    entries["sha256"] = np.array(
        _checkpoint._checksum(str(entries["meta"]), int(entries["next_chunk"]), leaves)
    )
    np.savez(path, **entries)


def _truncate(p):
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])


def _flip(p):
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _edit_without_checksum(p):
    with np.load(p) as data:
        entries = {k: data[k] for k in data.files}
    np.savez(p, **(entries | {"next_chunk": np.array(1)}))


def _flip_zip_header(offset: int, bits: int):
    """Flip `bits` at `offset` in every central-directory header of the archive."""

    def corrupt(p):
        data = bytearray(p.read_bytes())
        start = data.find(b"PK\x01\x02")
        while start >= 0:
            data[start + offset] ^= bits
            start = data.find(b"PK\x01\x02", start + 4)
        p.write_bytes(bytes(data))

    return corrupt


CORRUPTIONS = {
    "truncated": (_truncate, "unreadable"),
    # zipfile's RuntimeError and NotImplementedError: "encrypted", an unknown version
    "encrypted flag": (_flip_zip_header(8, 0x01), "unreadable: RuntimeError"),
    "version needed": (_flip_zip_header(6, 0xFF), "unreadable: NotImplementedError"),
    "flipped bytes": (_flip, ""),
    "empty": (lambda p: p.write_bytes(b""), "unreadable"),
    "edited, old checksum": (_edit_without_checksum, "checksum does not match"),
    "no checksum": (lambda p: _forge(p) or _drop(p, "sha256"), "missing \\['sha256'\\]"),
    "leaf of the wrong shape": (lambda p: _forge(p, leaf1=np.zeros(3)), "sum 1 has shape \\(3,\\)"),
    "next chunk 1 of 2 (sums of 2)": (
        lambda p: _forge(p, next_chunk=np.array(1)),
        "its sums count \\[4096.0\\] units, but 1 chunks of this run hold 2048",
    ),
    "next chunk 1000": (lambda p: _forge(p, next_chunk=np.array(1000)), "next chunk is 1000"),
    "next chunk -3": (lambda p: _forge(p, next_chunk=np.array(-3)), "next chunk is -3"),
    "NaN sums": (lambda p: _forge(p, leaf1=np.full_like(_leaf(p, 1), np.nan)), "not finite"),
    # format 2 held the sums without their shift: fewer entries, named by its format
    "the previous format": (
        lambda p: _previous_format(p),
        "its format is 'stochplan-checkpoint-2', not 'stochplan-checkpoint-3'",
    ),
}


def _previous_format(path):
    with np.load(path) as data:
        leaves = sorted(int(k[4:]) for k in data.files if k.startswith("leaf"))
    _drop(path, f"leaf{leaves[-1]}")
    _forge(path, format=np.array("stochplan-checkpoint-2"))


def _drop(path, key):
    with np.load(path) as data:
        entries = {k: data[k] for k in data.files if k != key}
    np.savez(path, **entries)


def _leaf(path, i):
    with np.load(path) as data:
        return data[f"leaf{i}"]


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_checkpoint_is_refused_never_resumed(name, finished_checkpoint, robot_plan, tmp_path):
    plan, _ = robot_plan
    data, _ = finished_checkpoint
    path = tmp_path / "run.npz"
    path.write_bytes(data)
    corrupt, reason = CORRUPTIONS[name]
    corrupt(path)
    with pytest.raises(ValueError, match=rf"`checkpoint` {path} is corrupt \(.*{reason}.*`restart=True`"):
        _run(plan, path)


def test_restart_starts_afresh_and_a_good_checkpoint_resumes(finished_checkpoint, robot_plan, tmp_path):
    plan, _ = robot_plan
    data, ref = finished_checkpoint
    path = tmp_path / "run.npz"
    path.write_bytes(data)
    resumed = _run(plan, path)
    assert resumed.resumed_chunks == 2 and float(resumed.cost_mean) == float(ref.cost_mean)
    _flip(path)
    fresh = _run(plan, path, restart=True)
    assert fresh.resumed_chunks == 0
    assert float(fresh.cost_mean) == pytest.approx(float(ref.cost_mean), rel=1e-12)
    assert _run(plan, path).resumed_chunks == 2  # rewritten whole


def test_the_cli_offers_restart_for_a_corrupt_checkpoint(capsys, finished_checkpoint, tmp_path):
    data, _ = finished_checkpoint
    path = tmp_path / "run.npz"
    path.write_bytes(data[:100])
    argv = ["solve", ROBOT, "--paths", N_PATHS, "--chunk", CHUNK, "--dt", DT, "--seed", 3]
    rc, _, err = _cli(capsys, *argv, "--checkpoint", path)
    assert rc == 2
    assert f"`--checkpoint` {path} is corrupt" in err and "pass `--restart` to start afresh" in err
    rc, out, _ = _cli(capsys, *argv, "--checkpoint", path, "--restart")
    assert rc == 0 and "resumed" not in out
    with np.load(path) as saved:
        assert int(saved["next_chunk"]) == 2


@pytest.mark.processes
@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_ctrl_c_keeps_the_checkpoint(tmp_path, how):
    """SIGINT (Ctrl-C) or SIGTERM a CLI run mid-way: one line, status 130 or 143, a
    checkpoint the rerun resumes."""
    import signal
    import subprocess
    import sys
    import time

    ckpt = tmp_path / "run.npz"
    cmd = [sys.executable, "-m", "stochplan_jax.cli", "solve", str(ROBOT), "--paths", "65536",
           "--dt", "0.01", "--chunk", "2048", "--checkpoint", str(ckpt)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not ckpt.exists():
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=120)
    status, word = (130, "interrupted") if how == "SIGINT" else (143, "terminated")
    assert proc.returncode == status, err[-2000:]
    assert "Traceback" not in err
    assert err.splitlines()[-1] == (
        f"stochplan: {word}; the checkpoint {ckpt} keeps the finished chunks: rerun to resume."
    )
    with np.load(ckpt) as data:
        assert int(data["next_chunk"]) >= 1 and "sha256" in data.files


# --- values beyond what float64 carries (issue "Hardening, second round") ---------


def _with_values(problem, pick, values):
    import equinox as eqx

    return eqx.tree_at(pick, problem, values)


def test_an_overflow_is_never_a_success(robot, robot_plan):
    """A value, multiplier or gain that overflows has its own code and message: raised
    with throw=True (eagerly the library's SolveError), returned with throw=False, also
    under jit; `moments` refuses such a plan with that cause."""
    import jax.numpy as jnp

    far = _with_values(robot, lambda q: q.stages[0].constraint.alpha, jnp.array([1e200]))
    with pytest.raises(sp.SolveError, match=r"stages\[0\]: the sweep produced an infinite or NaN value.*beyond what float64 can carry"):
        sp.solve(far)
    plan = sp.solve(far, throw=False)
    assert plan.result == sp.RESULTS.non_finite and not np.isfinite(float(plan.value))
    with pytest.raises(ValueError, match=r"`plan` did not solve, so its policy has no moments: A value, gain, multiplier or moment came out infinite"):
        sp.moments(plan)
    big = _with_values(robot, lambda q: q.x0, jnp.array([1e160, 0.0, 1.0, 0.0]))
    with pytest.raises(sp.SolveError, match=r"the value J_0\(x0\).*`x0` is beyond what float64 can carry"):
        sp.solve(big)
    value = jax.jit(lambda q: sp.solve(q, dense=False, throw=False))
    for bad in (far, big):
        assert value(bad).result == sp.RESULTS.non_finite
    assert value(robot).result == sp.RESULTS.successful


def test_moments_that_overflow_are_never_a_success(robot_plan):
    """The plan is finite, its moments' sum is not (penalty weights of a plan edited
    to overflow the expected cost): an error naming the cause, not a success."""
    plan, exact = robot_plan
    # each penalty's expected cost near 1e308: finite alone, their sum is not
    weights = [1e308 / float(c) * float(s.penalty.weight) for c, s in zip(exact.penalty_cost, plan.problem.stages, strict=True)]
    pick = lambda p: [s.penalty.weight for s in p.problem.stages]  # noqa: E731
    edited = _with_values(plan, pick, [jax.numpy.asarray(w) for w in weights])
    with pytest.raises(sp.SolveError, match=r"the moments came out infinite or NaN"):
        sp.moments(edited)


def test_an_overflow_or_a_stiff_stage_inside_the_ode_has_its_own_cause(robot, robot_plan):
    """Past an overflow inside a solve every step is rejected and diffrax ends in
    max_steps: the sweep and the moments report the overflow (`non_finite`) or, for a
    stage that stalls, a stiff equation (`stiff`), not "increase max_steps"."""
    import jax.numpy as jnp

    far = _with_values(robot, lambda q: q.stages[1].constraint.alpha, jnp.full(4, 1e200))
    assert sp.solve(far, throw=False).result == sp.RESULTS.non_finite
    with pytest.raises(sp.SolveError, match=r"stages\[1\]: the sweep produced an infinite or NaN value"):
        sp.solve(far)
    # the control nearly free: the Riccati equation's rate is ~1e150, a stage stalls
    cheap = _with_values(robot, lambda q: [s.R for s in q.stages], [s.R * 1e-150 for s in robot.stages])
    assert sp.solve(cheap, throw=False).result == sp.RESULTS.stiff
    with pytest.raises(sp.SolveError, match=r"too stiff for the solver.*control nearly free"):
        sp.solve(cheap)
    # a finite plan (value ~6e300) whose moments overflow inside their ODE
    weak = _with_values(robot, lambda q: [s.B for s in q.stages], [np.asarray(s.B) * 1e-150 for s in robot.stages])
    plan = sp.solve(weak)
    assert plan.result == sp.RESULTS.successful and np.isfinite(float(plan.value))
    assert sp.moments(plan, throw=False).result == sp.RESULTS.non_finite
    with pytest.raises(sp.SolveError, match=r"came out infinite or NaN"):
        sp.moments(plan)
    # and its Monte Carlo, whose cost variance overflows, names that estimate
    with pytest.raises(sp.SolveError, match=r"monte_carlo: the cost's variance and standard error came out infinite or NaN.*beyond what float64"):
        sp.monte_carlo(plan, jax.random.key(1), n_paths=8192, dt=0.01)


def _rescaled(problem, field: str, s: float):
    """The same problem in other units: the control u = v / s (B -> s B, R -> s^2 R,
    S -> s S, r -> s r), or the constraint rows scaled by s (with a penalty that
    follows the constraint weighted by 1 / s^2)."""
    import equinox as eqx

    out = problem
    for k, st in enumerate(problem.stages):
        if field == "B":
            pick = lambda q, k=k: (q.stages[k].B, q.stages[k].R, q.stages[k].S, q.stages[k].r)  # noqa: E731
            # in numpy: XLA flushes a subnormal product (R * 1e-320) to zero
            values = tuple(np.asarray(x) * c for x, c in ((st.B, s), (st.R, s**2), (st.S, s), (st.r, s)))
            out = eqx.tree_at(pick, out, values)
        elif st.constraint is not None:
            pick = lambda q, k=k: (q.stages[k].constraint.C, q.stages[k].constraint.alpha)  # noqa: E731
            out = eqx.tree_at(pick, out, (st.constraint.C * s, st.constraint.alpha * s))
            if st.penalty is not None and st.penalty.follows_constraint:
                out = eqx.tree_at(lambda q, k=k: q.stages[k].penalty.weight, out, st.penalty.weight / s**2)
    return out


def test_the_scale_of_the_control_or_of_a_constraint_changes_nothing(robot, robot_plan):
    """The same problem in other units has the same value and moments, in both
    directions (constraint rows are scaled inside the sweep; the sweep's state does not
    depend on the control's units); a scale beyond float64 is refused, naming `R`."""
    plan, exact = robot_plan
    import jax.numpy as jnp

    from stochplan_jax._sweep import row_scale

    # the scale is a power of two from each row's largest entry: its 2-norm would under-
    # or overflow past 1e+-154
    for s in (1e-300, 1e-200, 1e-150, 1.0, 1e150, 1e200, 1e300):
        C = jnp.array([[s, 0.5 * s], [0.0, -3 * s]])
        D = row_scale(C)
        assert np.all(np.log2(np.asarray(D)) == np.round(np.log2(np.asarray(D))))
        largest = np.max(np.abs(np.asarray(C) * np.asarray(D)[:, None]), axis=1)
        assert np.all((1 <= largest) & (largest < 2)), (s, largest)
    for field in ("B", "C"):
        for s in (1e-150, 1e100):
            scaled = sp.solve(_rescaled(robot, field, s))
            where = f"{field} scaled by {s:g}"
            assert scaled.result == sp.RESULTS.successful, where
            assert float(scaled.value) == pytest.approx(float(plan.value), rel=1e-12), where
            m = sp.moments(scaled)
            assert float(m.expected_cost) == pytest.approx(float(exact.expected_cost), rel=1e-10), where
            np.testing.assert_allclose(m.mean, exact.mean, rtol=1e-10, atol=1e-9, err_msg=where)
            np.testing.assert_allclose(m.cov, exact.cov, rtol=1e-10, atol=1e-9, err_msg=where)
    with pytest.raises(ValueError, match=r"`stages\[0\].R` has a scale \(its largest entry\) that float64 cannot carry.*B -> s B, R -> s\^2 R"):
        sp.solve(_rescaled(robot, "B", 1e-160))
    with pytest.raises(ValueError, match=r"`R` has the scale 1e-320 \(its largest entry\), which float64 cannot carry"):
        sp.Stage(1.0, np.zeros((1, 1)), [[1e-160]], R=[[1e-320]])


# -- hardening, second round: advice per cause and per command, exact integers, the
# output directory gone, the route's Monte Carlo and brute force refused before the search

ROUTE = ROOT / "examples" / "robot_route.json"


def test_an_integer_too_long_to_read_is_placed_in_the_file(tmp_path):
    """Python refuses to read an integer of more than 4300 digits, and its message names
    neither the file's line nor the key: the loader says both."""
    text = (ROOT / "examples" / "robot.toml").read_text()
    assert "t0 = 0.0" in text
    long = tmp_path / "long.toml"
    long.write_text(text.replace("t0 = 0.0", "t0 = " + "7" * 10**6))
    line = text[: text.index("t0 = 0.0")].count("\n") + 1
    with pytest.raises(ValueError, match=rf"long.toml`, line {line}, column 6 \(after 't0 ='\): an integer of 1,000,000 digits, beyond any value"):
        sp.load_problem(long)
    data = json.loads((ROOT / "examples" / "robot.json").read_text())
    data["t0"] = 12345
    as_json = tmp_path / "long.json"
    as_json.write_text(json.dumps(data, indent=1).replace("12345", "-" + "9" * 5000))
    with pytest.raises(ValueError, match=r"long.json`, line \d+, column \d+ \(after '\"t0\":'\): an integer of 5,000 digits"):
        sp.load_problem(as_json)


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
        raise RuntimeError("The maximum number of solver steps was reached. Try increasing `max_steps`.")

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
        (["solve", "--max-steps", "1e400"], "`--max-steps` must be an integer from 1 to 2**62; got '1e400'."),
        (["solve", "--seed", "-1"], "`--seed` must be an integer >= 0; got '-1'."),
        (["solve", "--seed", "1e23"], "`--seed` must be an integer from 0 to 2**63 - 1; got '1e23'."),
        (["demo", "--paths", "nan"], "`--paths` must be an integer >= 2; got 'nan'."),
        (["route", ROUTE, "--paths", "1"], "`--paths` must be an integer >= 2; got '1'."),
        (["route", ROUTE, "--beam-width", "1e-3"], "`--beam-width` must be an integer >= 1"),
    ]
    for argv, message in refused:
        rc, _, err = _cli(capsys, *argv)
        assert rc == 2 and f"error: {message}" in err.strip().splitlines()[-1], err


def test_an_output_directory_removed_during_the_run_is_a_failed_write(capsys, monkeypatch, tmp_path):
    folder = tmp_path / "results"
    folder.mkdir()

    def run_then_lose_the_folder(args):
        cli._check_outputs(args)  # writable when the work starts
        folder.rmdir()
        cli._write({"value": 1.0}, args)
        return 0

    monkeypatch.setattr(cli, "_solve_command", run_then_lose_the_folder)
    rc, _, err = _cli(capsys, "solve", "--out", folder / "r.json")
    assert rc == 1  # a file that cannot be written, as documented; not bad input (2)
    assert _one_line_error(err) == (
        f"stochplan: error: cannot write {folder / 'r.json'}: its directory {folder} no longer "
        "exists; the summary above is the result."
    )
    with pytest.raises(_output.WriteError) as info:
        write_json_atomic({"a": 1}, folder / "r.json")
    assert info.value.errno == errno.ENOENT and not isinstance(info.value, FileNotFoundError)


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
    pattern = (r"`--dt`: the re-selection's policy tables and saved paths of 160000000 steps "
               r"need about (\S+) GiB, but only (\S+) GiB is available on \w+; pass `--dt (\S+)` or more\.")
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
    assert "`--method brute` on more than 1e+06 sequences" in " ".join(capsys.readouterr().out.split())


def test_the_monte_carlo_compile_cost_is_estimated_and_refused_up_front(capsys, monkeypatch):
    """The compiled program grows with the stages: the planned work states the compile
    time, a run past the limit needs --force, and a compilation that would not fit in
    memory is refused before any work."""
    from stochplan_jax._monte_carlo import _layout
    from stochplan_jax._monte_carlo._run import check_run

    seconds, need = _layout.compile_estimate(1000)
    assert 600 < seconds < 1200 and 6e9 < need < 7e9  # the probe: > 300 s, 6.4 GB
    monkeypatch.setattr(cli, "MAX_COMPILE_SECONDS", 0.1)
    rc, out, err = _cli(capsys, "solve", ROBOT, "--paths", 100, "--dt", 0.5)
    assert "after about 0.65 s of compilation (2 stages, on a 2-core CPU)" in out
    assert rc == 2 and "compiling the Monte Carlo of 2 stages would take about 0.65 s" in err
    assert "pass `--force` to run it anyway" in err and "value" not in out
    problem = sp.load_problem(ROBOT)
    monkeypatch.setattr(_layout, "available_bytes", lambda device: 2**28)
    with pytest.raises(ValueError, match=r"`plan`: compiling the Monte Carlo of 2 stages needs about 0.35[0-9] GiB of host memory .* only 0.25 GiB is available"):
        check_run(problem, n_paths=100, dt=0.5)

