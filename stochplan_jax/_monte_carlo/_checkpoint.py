"""Checkpoints of a Monte Carlo run: the accumulated sums, saved atomically per chunk."""

import hashlib
import json
import os
import tempfile

import jax
import numpy as np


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


def save(path, sums, next_chunk: int, meta: dict) -> None:
    """Write the sums and the next chunk's index to `path` atomically (temp + rename).

    **Arguments:**

    - `path`: the checkpoint file (`.npz`).
    - `sums`: a pytree of arrays (the accumulated sums).
    - `next_chunk`: the index of the first chunk not yet included.
    - `meta`: the run's fingerprint.
    """
    leaves = [np.asarray(x) for x in jax.tree.leaves(sums)]
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".stochplan-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f,
                meta=np.array(json.dumps(meta, sort_keys=True)),
                next_chunk=np.array(next_chunk),
                **{f"leaf{i}": x for i, x in enumerate(leaves)},
            )
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load(path, sums_like, meta: dict):
    """Read a checkpoint written by [`save`][] for the same run, or None if absent.

    **Arguments:**

    - `path`: the checkpoint file.
    - `sums_like`: a pytree with the structure of the saved sums.
    - `meta`: this run's fingerprint; a checkpoint of another run is an error.

    **Returns:**

    `(sums, next_chunk)`, or None when `path` does not exist.
    """
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as data:
            saved = json.loads(str(data["meta"]))
            next_chunk = int(data["next_chunk"])
            leaves = [data[f"leaf{i}"] for i in range(len(jax.tree.leaves(sums_like)))]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"`checkpoint` {path!s} is not a readable checkpoint: {e}") from None
    if saved != meta:
        diff = sorted(k for k in set(saved) | set(meta) if saved.get(k) != meta.get(k))
        raise ValueError(
            f"`checkpoint` {path!s} belongs to another run (it differs in {', '.join(diff)}); "
            "delete it or pass another file to start afresh."
        )
    treedef = jax.tree.structure(sums_like)
    return jax.tree.unflatten(treedef, leaves), next_chunk
