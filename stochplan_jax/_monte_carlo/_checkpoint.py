"""Checkpoints of a Monte Carlo run: the accumulated sums and their shift, saved per chunk.

A checkpoint proves its integrity: it carries a SHA-256 checksum of its contents (the
run's fingerprint, the next chunk's index and every leaf's dtype, shape and bytes), and
on loading its own consistency is checked against the run (the chunk index in range,
each leaf's shape, the sums finite, the number of units summed equal to the chunks
done). Anything else is refused as corrupt, never resumed.
"""

import hashlib
import io
import json
import os
import stat
import zipfile
import zlib

import jax
import numpy as np

from .._output import write_file
from ._statistics import Sums

FORMAT = "stochplan-checkpoint-3"  # 3: the sums and their shift (the first path)
_FRESH = "delete it, or pass `restart=True` to start afresh"


def fingerprint(plan, config: dict) -> dict:
    """What a checkpoint must match to be resumed: the run's settings and the plan's data.

    **Arguments:**

    - `plan`: the plan simulated (its array leaves are hashed).
    - `config`: the run's settings (JSON-serialisable).

    **Returns:**

    A dict with the settings and a `"plan_sha256"` entry.
    """
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves((plan.problem, plan.value)):
        if hasattr(leaf, "dtype"):
            digest.update(np.asarray(leaf).tobytes())
    return {**config, "plan_sha256": digest.hexdigest()}


def _checksum(meta: str, next_chunk: int, leaves: list[np.ndarray]) -> str:
    """The SHA-256 of everything a checkpoint holds, in a fixed order."""
    digest = hashlib.sha256(f"{FORMAT}\n{meta}\n{next_chunk}\n".encode())
    for x in leaves:
        digest.update(f"{x.dtype.str} {x.shape}\n".encode())
        digest.update(np.ascontiguousarray(x).tobytes())
    return digest.hexdigest()


def save(path, sums, next_chunk: int, meta: dict) -> None:
    """Write the sums and the next chunk's index to `path` atomically (temp + rename).

    **Arguments:**

    - `path`: the checkpoint file (`.npz`).
    - `sums`: a pytree of arrays (the accumulated sums).
    - `next_chunk`: the index of the first chunk not yet included.
    - `meta`: the run's fingerprint.
    """
    leaves = [np.asarray(x) for x in jax.tree.leaves(sums)]
    text = json.dumps(meta, sort_keys=True)
    buffer = io.BytesIO()
    np.savez(
        buffer,
        format=np.array(FORMAT),
        meta=np.array(text),
        next_chunk=np.array(next_chunk),
        sha256=np.array(_checksum(text, next_chunk, leaves)),
        **{f"leaf{i}": x for i, x in enumerate(leaves)},
    )
    write_file(path, buffer.getvalue())


def _read(path, count: int) -> tuple[str, int, list[np.ndarray]]:
    """`(meta, next_chunk, leaves)` of a checkpoint whose checksum matches, else a reason."""
    with np.load(path, allow_pickle=False) as data:
        names = set(data.files)
        if "format" in names and str(data["format"]) != FORMAT:  # before its entries
            raise _Corrupt(f"its format is {str(data['format'])!r}, not {FORMAT!r}")
        expected = {"format", "meta", "next_chunk", "sha256"} | {f"leaf{i}" for i in range(count)}
        if names != expected:
            missing, extra = sorted(expected - names), sorted(names - expected)
            raise _Corrupt(f"it holds other entries (missing {missing}, unexpected {extra})")
        meta, next_chunk = str(data["meta"]), data["next_chunk"]
        leaves = [data[f"leaf{i}"] for i in range(count)]
        checksum = str(data["sha256"])
    if next_chunk.shape != () or next_chunk.dtype.kind not in "iu":
        raise _Corrupt("its chunk index is not an integer")
    if checksum != _checksum(meta, int(next_chunk), leaves):
        raise _Corrupt("its checksum does not match its contents")
    return meta, int(next_chunk), leaves


class _Corrupt(Exception):
    pass


def load(path, sums_like, meta: dict, n_chunks: int, units_after):
    """Read a checkpoint written by [`save`][] for the same run, or None if absent.

    **Arguments:**

    - `path`: the checkpoint file.
    - `sums_like`: a pytree with the structure, shapes and dtypes of the saved sums.
    - `meta`: this run's fingerprint; a checkpoint of another run is an error.
    - `n_chunks`: the run's number of chunks (the saved index must lie in 1..`n_chunks`).
    - `units_after`: the number of units that the first `c` chunks sum, as a function
      of `c` (each [`Sums`][]'s `units` must equal it).

    **Returns:**

    `(sums, next_chunk)`, or None when `path` does not exist. A file that is not an
    intact checkpoint of this run raises `ValueError` naming it.
    """
    if not os.path.exists(path):  # a dangling symlink too: its target is written
        return None
    if not stat.S_ISREG(os.stat(path).st_mode):
        raise ValueError(f"`checkpoint` {path!s} is not a regular file; pass a file name.")
    treedef = jax.tree.structure(sums_like)
    like = jax.tree.leaves(sums_like)
    try:
        text, next_chunk, leaves = _read(path, len(like))
        saved = json.loads(text)
        for i, (x, y) in enumerate(zip(leaves, like, strict=True)):
            if x.shape != y.shape or x.dtype != y.dtype:
                raise _Corrupt(
                    f"its sum {i} has shape {x.shape} and dtype {x.dtype}, but the run's is "
                    f"{tuple(y.shape)} {y.dtype}"
                )
    except (  # zipfile raises RuntimeError for a flipped "encrypted" flag, and
        _Corrupt,  # NotImplementedError for a flipped version or compression method
        OSError,
        EOFError,
        ValueError,
        KeyError,
        RuntimeError,
        NotImplementedError,
        zipfile.BadZipFile,
        zlib.error,
    ) as e:
        what = str(e) if isinstance(e, _Corrupt) else f"unreadable: {type(e).__name__}: {e}"
        raise ValueError(f"`checkpoint` {path!s} is corrupt ({what}); {_FRESH}.") from None
    if saved != meta:
        diff = sorted(k for k in set(saved) | set(meta) if saved.get(k) != meta.get(k))
        raise ValueError(
            f"`checkpoint` {path!s} belongs to another run (it differs in {', '.join(diff)}); "
            f"pass another file, or {_FRESH}."
        )
    sums = jax.tree.unflatten(treedef, leaves)
    _check_consistent(path, sums, next_chunk, n_chunks, units_after)
    return sums, next_chunk


def _check_consistent(path, sums, next_chunk: int, n_chunks: int, units_after) -> None:
    """The checkpoint's own data agree with the run: chunk index, finite sums, units."""
    reason = None
    if not 1 <= next_chunk <= n_chunks:
        reason = f"its next chunk is {next_chunk}, but the run has chunks 1 to {n_chunks}"
    elif not all(np.all(np.isfinite(x)) for x in jax.tree.leaves(sums)):
        reason = "its sums are not finite"
    else:
        expected = units_after(next_chunk)
        units = [float(s.units) for s in jax.tree.leaves(sums, is_leaf=_is_sums) if _is_sums(s)]
        if any(u != expected for u in units):
            reason = (
                f"its sums count {sorted(set(units))} units, but {next_chunk} chunks of "
                f"this run hold {expected}"
            )
    if reason is not None:
        raise ValueError(f"`checkpoint` {path!s} is corrupt ({reason}); {_FRESH}.")


def _is_sums(x) -> bool:
    return isinstance(x, Sums)
