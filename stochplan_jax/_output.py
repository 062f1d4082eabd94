"""Output files: checked before the work starts, and written so that no failure destroys one.

A regular file is replaced atomically (a temporary file beside it, then `os.replace`),
keeping its mode; a symlink is followed and its target written; anything else that
exists (a device such as `/dev/null`, a FIFO) is written in place, never replaced.
"""

import errno
import os
import stat
import tempfile
from pathlib import Path


class WriteError(OSError):
    """An output file that could not be written, with a message naming it.

    `OSError(errno, message)` itself becomes the subclass of its errno (a vanished
    directory's ENOENT makes a `FileNotFoundError`, which reads as a missing input); a
    subclass keeps `errno` and stays what it is: a failed write.
    """


def check_writable(path: str | os.PathLike, name: str, regular: bool = False) -> None:
    """Refuse, before any work, an output location that cannot be written.

    **Arguments:**

    - `path`: the file to be written (it need not exist).
    - `name`: how the caller calls it in messages (`"--out"`, `"checkpoint"`).
    - `regular`: refuse a device or FIFO too (a checkpoint is read back).

    **Returns:**

    Nothing; raises `ValueError` naming `name` and `path` if `path` is empty, is (or
    resolves to) a directory, lies in a directory that does not exist or cannot be
    written, or is a read-only file (or, with `regular`, not a regular file).
    """
    text = os.fspath(path)
    if text == "":
        raise ValueError(f"`{name}` is empty; give a file name.")
    target = Path(os.path.realpath(text))
    if target.is_dir():
        raise ValueError(f"`{name}` {text} is a directory; give a file name (in it).")
    if target.exists() and not target.is_file():  # a device or a FIFO: written in place
        if regular:
            raise ValueError(f"`{name}` {text} is not a regular file; give a file name.")
        if not os.access(target, os.W_OK):
            raise ValueError(f"`{name}` {text} cannot be written (permission denied).")
        return
    parent = target.parent
    if not parent.is_dir():
        raise ValueError(f"`{name}` {text}: the directory {parent} does not exist.")
    try:  # the true test (a read-only file system, permissions, quotas): make a file there
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".stochplan-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(
            f"`{name}` {text} cannot be written: no file can be created in {parent} "
            f"({e.strerror or e})."
        ) from None
    if target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"`{name}` {text} is read-only.")


def check_directory(path: str | os.PathLike, name: str) -> None:
    """Refuse, before any work, a directory that cannot be created or written.

    **Arguments:**

    - `path`: the directory (created later, with its parents, if missing).
    - `name`: how the caller calls it in messages (`"--outdir"`).

    **Returns:**

    Nothing; raises `ValueError` naming `name` and `path` otherwise.
    """
    text = os.fspath(path)
    if text == "":
        raise ValueError(f"`{name}` is empty; give a directory.")
    target = Path(os.path.realpath(text))
    existing = target
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        what = "is a file" if existing == target else f"lies under the file {existing}"
        raise ValueError(f"`{name}` {text} {what}; give a directory.")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"`{name}` {text} cannot be written: {existing} is read-only.")


def write_file(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` without ever leaving half a file or destroying a non-file.

    **Arguments:**

    - `path`: the file; a symlink is followed. A regular file (or none) is replaced
      atomically and keeps its mode (a new file gets the umask's); a device or FIFO is
      written in place.
    - `data`: the bytes.

    **Returns:**

    Nothing; an `OSError` (for example a full disk, or a directory removed since
    [`check_writable`][]) is raised again as a [`WriteError`][] with a message that names
    `path`.
    """
    target = os.path.realpath(path)
    try:
        try:
            st = os.stat(target)
        except FileNotFoundError:
            st = None
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR))
        if st is not None and not stat.S_ISREG(st.st_mode):
            with open(target, "wb") as f:  # /dev/null, a FIFO: never replace the node
                f.write(data)
            return
        _replace(target, data, st)
    except OSError as e:
        reason = e.strerror or str(e)
        folder = os.path.dirname(target)
        if e.errno == errno.ENOENT and not os.path.isdir(folder):
            reason = f"its directory {folder} no longer exists"
        raise WriteError(e.errno, f"cannot write {os.fspath(path)}: {reason}") from None


def _replace(target: str, data: bytes, st: os.stat_result | None) -> None:
    """A temporary file beside `target`, then `os.replace`: atomic on POSIX."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(target), prefix=".stochplan-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if st is None:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        else:
            os.chmod(tmp, stat.S_IMODE(st.st_mode))
            if (st.st_uid, st.st_gid) != (os.geteuid(), os.getegid()):
                try:  # root replacing another user's file: keep its owner
                    os.chown(tmp, st.st_uid, st.st_gid)
                except OSError:
                    pass
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
