"""Output files: their locations checked before the work, written so that no failure
destroys one (replaced atomically, a symlink followed, the mode kept, a device written in
place), a failed write named with the old file kept, and strict JSON."""

import errno
import json
import os
import stat

import pytest
from helpers import _cli, _one_line_error

from stochplan_jax import _output, cli
from stochplan_jax._io import write_json_atomic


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


def test_an_output_directory_removed_during_the_run_is_a_failed_write(
    capsys, monkeypatch, tmp_path
):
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
