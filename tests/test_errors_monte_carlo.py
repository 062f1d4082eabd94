"""Bad input to the Monte Carlo: a step too small to count, a run whose compilation would
take too long or not fit in memory, one path (no standard errors, with the reason), and
checkpoints that prove their integrity (a corrupt one refused, never resumed)."""

from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import ROBOT, _cli

import stochplan_jax as sp
from stochplan_jax import cli
from stochplan_jax._monte_carlo import _checkpoint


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


def test_a_step_too_small_to_count_is_refused(robot_plan):
    plan, _ = robot_plan
    with pytest.raises(ValueError, match=r"`dt` must be a step size that divides stage 0"):
        sp.monte_carlo(plan, jax.random.key(0), n_paths=10, dt=5e-324)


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
    with pytest.raises(
        ValueError,
        match=r"`plan`: compiling the Monte Carlo of 2 stages needs about 0.35[0-9] GiB of host memory .* only 0.25 GiB is available",
    ):
        check_run(problem, n_paths=100, dt=0.5)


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
def test_a_corrupt_checkpoint_is_refused_never_resumed(
    name, finished_checkpoint, robot_plan, tmp_path
):
    plan, _ = robot_plan
    data, _ = finished_checkpoint
    path = tmp_path / "run.npz"
    path.write_bytes(data)
    corrupt, reason = CORRUPTIONS[name]
    corrupt(path)
    with pytest.raises(
        ValueError, match=rf"`checkpoint` {path} is corrupt \(.*{reason}.*`restart=True`"
    ):
        _run(plan, path)


def test_restart_starts_afresh_and_a_good_checkpoint_resumes(
    finished_checkpoint, robot_plan, tmp_path
):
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
    cmd = [
        sys.executable,
        "-m",
        "stochplan_jax.cli",
        "solve",
        str(ROBOT),
        "--paths",
        "65536",
        "--dt",
        "0.01",
        "--chunk",
        "2048",
        "--checkpoint",
        str(ckpt),
    ]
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
