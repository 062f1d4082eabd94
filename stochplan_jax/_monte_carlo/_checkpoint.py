"""Checkpoints of a Monte Carlo run: the accumulated sums and their shift, saved per chunk.

A checkpoint proves its integrity: it carries a SHA-256 checksum of its contents (the
run's fingerprint, the next chunk's index and every leaf's dtype, shape and bytes), and
on loading its own consistency is checked against the run (the chunk index in range,
each leaf's shape, the sums finite, the number of units summed equal to the chunks
done). Anything else is refused as corrupt, never resumed.
"""

import dataclasses
import functools
import hashlib
import io
import json
import os
import stat
import types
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


def functional_digest(functional) -> str:
    """A SHA-256 of what a path functional computes, stable across processes.

    It covers the functional's class and fields: arrays by their bytes, numbers and
    strings by value, and functions by what they run: their bytecode and constants, their
    defaults, the values their closures hold and the globals they read (functions among
    them in turn). So `Terminal(lambda x: x[0])` and `Terminal(lambda x: 100 * x[1])`, or
    an `Event` with another threshold, differ. An object of another kind counts by its
    type only.

    **Arguments:**

    - `functional`: an [`stochplan_jax.AbstractPathFunctional`][].

    **Returns:**

    The digest, in hexadecimal.
    """
    digest = hashlib.sha256()
    _digest_into(digest, functional, set(), 0)
    return digest.hexdigest()


_ATOMS = (str, bytes, int, float, complex, bool, type(None))


def _digest_into(digest, obj, seen: set, depth: int) -> None:
    """Feed `obj` into `digest`: see [`functional_digest`][]."""
    put = lambda *parts: digest.update(repr(parts).encode())  # noqa: E731
    if depth > 12 or id(obj) in seen:  # a function that reads itself, or a deep graph
        put("seen", type(obj).__qualname__)
        return
    if isinstance(obj, _ATOMS):
        put(type(obj).__name__, obj)
        return
    if isinstance(obj, jax.Array) and jax.dtypes.issubdtype(obj.dtype, jax.dtypes.prng_key):
        put("key", str(jax.random.key_impl(obj)))
        obj = jax.random.key_data(obj)
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(obj)
        put("array", a.dtype.str, a.shape)
        if a.dtype.hasobject:  # its bytes are pointers: digest the elements instead
            for x in a.ravel().tolist():
                _digest_into(digest, x, seen, depth + 1)
            return
        digest.update(np.ascontiguousarray(a).tobytes())
        return
    seen = seen | {id(obj)}
    more = lambda x: _digest_into(digest, x, seen, depth + 1)  # noqa: E731
    if isinstance(obj, (tuple, list)):
        put(type(obj).__name__, len(obj))
        for x in obj:
            more(x)
    elif isinstance(obj, dict):
        put("dict", sorted(map(repr, obj)))
        for k in sorted(obj, key=repr):
            more(obj[k])
    elif isinstance(obj, types.ModuleType):
        put("module", obj.__name__)
    elif isinstance(obj, types.CodeType):
        put("code", obj.co_code, obj.co_names, obj.co_argcount, obj.co_kwonlyargcount)
        for c in obj.co_consts:
            more(c)
    elif isinstance(obj, functools.partial):
        put("partial")
        more((obj.func, obj.args, obj.keywords))
    elif isinstance(obj, types.MethodType):
        put("method")
        more((obj.__func__, obj.__self__))
    elif isinstance(obj, types.FunctionType):
        code = obj.__code__
        cells = [c.cell_contents for c in obj.__closure__ or () if _filled(c)]
        names = _global_names(code)
        read = {k: obj.__globals__[k] for k in sorted(names) if k in obj.__globals__}
        put("function")
        more((code, obj.__defaults__, obj.__kwdefaults__, cells, read))
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):  # an eqx.Module
        put("dataclass", type(obj).__module__, type(obj).__qualname__)
        for f in dataclasses.fields(obj):
            put(f.name)
            more(getattr(obj, f.name, None))
    elif hasattr(obj, "__wrapped__"):  # jax.jit, functools.wraps
        put("wrapped", type(obj).__qualname__)
        more(obj.__wrapped__)
    else:  # a builtin, a ufunc, or an object we cannot see into: its kind
        put("other", type(obj).__module__, type(obj).__qualname__, getattr(obj, "__name__", ""))


def _filled(cell) -> bool:
    try:
        cell.cell_contents  # noqa: B018 - an empty cell raises
    except ValueError:
        return False
    return True


def _global_names(code: types.CodeType) -> set[str]:
    """The names a function's code and its nested code read (globals among them)."""
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _global_names(c)
    return names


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
