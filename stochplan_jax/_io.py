"""Problem files (JSON or TOML) in, result JSON out. Files are data: no eval, no pickle."""

import json
import math
import os
import re
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ._problem import Constraint, Penalty, Problem, Stage

_TOP_KEYS = {"name", "x0", "t0", "dynamics", "cost", "stages"}
_DYNAMICS_KEYS = {"A", "B", "G"}
_COST_KEYS = {"Q", "S", "R", "q", "r", "rho"}
_STAGE_KEYS = {"t", "constraint", "penalty", "dynamics", "cost"}
_CONSTRAINT_KEYS = {"C", "alpha"}
_PENALTY_KEYS = {"weight", "C", "beta"}


def load_problem(path: str | os.PathLike) -> Problem:
    """Read a problem file (`.json`, or `.toml` with the same structure).

    **Arguments:**

    - `path`: the file's path.

    **Returns:**

    The [`stochplan_jax.Problem`][]; its name, if any, is not part of it (see
    [`stochplan_jax.read_problem_file`][]).
    """
    return read_problem_file(path)[1]


def read_problem_file(path: str | os.PathLike) -> tuple[str, Problem]:
    """Like [`stochplan_jax.load_problem`][], returning `(name, problem)`."""
    path = Path(path)
    return problem_from_dict(read_data_file(path, "Problem"), default_name=path.stem)


def read_data_file(path: Path, kind: str) -> Any:
    """The parsed contents of a `.json` or `.toml` file (`kind` names it in errors).

    **Arguments:**

    - `path`: the file.
    - `kind`: what the file holds, e.g. `"Problem"` or `"Route"`.

    **Returns:**

    The parsed data.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{kind} file `{path}` does not exist (or is not a file).")
    text = path.read_text()
    if path.suffix.lower() == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"`{path}` is not valid TOML: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"`{path}` is not valid JSON: {e}") from None


def check_keys(data: Any, allowed: set, path: str) -> dict:
    """`data` as a dict whose keys are all in `allowed`, else an error naming `path`."""
    where = path or "the top level"
    if not isinstance(data, dict):
        raise ValueError(f"`{where}` must be a table/object; got {type(data).__name__}.")
    unknown = sorted(set(data) - allowed)
    if unknown:
        prefix = f"{path}." if path else ""
        raise ValueError(
            f"Unknown key `{prefix}{unknown[0]}`; allowed keys at `{where}` are {sorted(allowed)}."
        )
    return data


def file_array(value: Any, path: str) -> np.ndarray:
    """A nested list of numbers as a float array, or an error naming the key path."""

    def bad(v) -> bool:
        if isinstance(v, list):
            return any(bad(x) for x in v)
        return isinstance(v, bool) or not isinstance(v, (int, float))

    if bad(value):
        raise ValueError(f"`{path}` must be a number or a nested list of numbers; got {value!r}.")
    try:
        arr = np.asarray(value, dtype=float)
    except ValueError:
        raise ValueError(f"`{path}` must be a rectangular nested list; got {value!r}.") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{path}` must be finite; got {value!r}.")
    return arr


def rethrow(path: str, build, *args, **kwargs):
    """`build(*args, **kwargs)`, its `ValueError` prefixed with the file's key `path`."""
    try:
        return build(*args, **kwargs)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def file_header(data: dict, default_name: str) -> tuple:
    """The parts shared by problem and route files: `(name, x0, t0, base, stages)`.

    `base` maps each top-level dynamics or cost key to `(value, key path)`, the defaults
    of every stage; `stages` is the raw, non-empty list of stage dicts.
    """
    check_keys(data, _TOP_KEYS, "")
    name = data.get("name", default_name)
    if not isinstance(name, str):
        raise ValueError(f"`name` must be a string; got {name!r}.")
    for key in ("x0", "stages"):
        if key not in data:
            raise ValueError(f"Missing required key `{key}`.")
    x0 = file_array(data["x0"], "x0")
    t0 = file_array(data.get("t0", 0.0), "t0")
    dynamics = check_keys(data.get("dynamics", {}), _DYNAMICS_KEYS, "dynamics")
    cost = check_keys(data.get("cost", {}), _COST_KEYS, "cost")
    base = {k: (v, f"dynamics.{k}") for k, v in dynamics.items()}
    base |= {k: (v, f"cost.{k}") for k, v in cost.items()}
    stages = data["stages"]
    if not isinstance(stages, list) or not stages:
        raise ValueError(f"`stages` must be a non-empty list; got {stages!r}.")
    return name, x0, t0, base, stages


def problem_from_dict(data: dict, default_name: str = "problem") -> tuple[str, Problem]:
    """Build `(name, problem)` from the parsed contents of a problem file."""
    name, x0, t0, base, stages = file_header(data, default_name)
    built = tuple(_stage_from_dict(s, base, f"stages[{k}]") for k, s in enumerate(stages))
    return name, rethrow("problem", Problem, x0, t0, built)


def stage_arrays(data: dict, base: dict, path: str) -> tuple[dict, dict]:
    """A stage's dynamics and cost: the file's defaults, then the stage's overrides.

    Returns `(fields, arrays)`: each key's `(value, key path)` (to name the key in a later
    error) and its array.
    """
    fields = dict(base)
    for group, keys in (("dynamics", _DYNAMICS_KEYS), ("cost", _COST_KEYS)):
        local = check_keys(data.get(group, {}), keys, f"{path}.{group}")
        fields |= {k: (v, f"{path}.{group}.{k}") for k, v in local.items()}
    for key in ("A", "B"):
        if key not in fields:
            raise ValueError(
                f"Missing `{path}.dynamics.{key}`: give `dynamics.{key}` at the top level "
                "or in the stage."
            )
    return fields, {k: file_array(v, where) for k, (v, where) in fields.items()}


def _stage_from_dict(data: Any, base: dict, path: str) -> Stage:
    check_keys(data, _STAGE_KEYS, path)
    if "t" not in data:
        raise ValueError(f"Missing required key `{path}.t` (the stage's end time).")
    fields, arrays = stage_arrays(data, base, path)
    constraint = penalty = None
    if "constraint" in data:
        c = check_keys(data["constraint"], _CONSTRAINT_KEYS, f"{path}.constraint")
        for key in ("C", "alpha"):
            if key not in c:
                raise ValueError(f"Missing required key `{path}.constraint.{key}`.")
        constraint = rethrow(
            f"{path}.constraint",
            Constraint,
            file_array(c["C"], f"{path}.constraint.C"),
            file_array(c["alpha"], f"{path}.constraint.alpha"),
        )
    if "penalty" in data:
        pen = check_keys(data["penalty"], _PENALTY_KEYS, f"{path}.penalty")
        if "weight" not in pen:
            raise ValueError(f"Missing required key `{path}.penalty.weight`.")
        opt = {k: file_array(pen[k], f"{path}.penalty.{k}") for k in ("C", "beta") if k in pen}
        penalty = rethrow(
            f"{path}.penalty", Penalty, file_array(pen["weight"], f"{path}.penalty.weight"), **opt
        )
    t1 = file_array(data["t"], f"{path}.t")
    try:
        return Stage(t1, constraint=constraint, penalty=penalty, **arrays)
    except ValueError as e:
        # name the key the value came from: `cost.Q` at the top level, `stages[1].t`, ...
        named = re.match(r"`(\w+)`", str(e))
        key = named.group(1) if named else None
        where = fields[key][1] if key in fields else f"{path}.t" if key == "t1" else path
        raise ValueError(f"{path} ({where}): {e}" if where != path else f"{path}: {e}") from None


def _tolist(x) -> Any:
    return None if x is None else np.asarray(x).tolist()


def result_dict(name: str, plan, moments) -> dict:
    """The result JSON of `stochplan solve`: value, expected cost and per-stage moments.

    **Arguments:**

    - `name`: the problem's name.
    - `plan`: a [`stochplan_jax.Plan`][].
    - `moments`: its [`stochplan_jax.Moments`][].

    **Returns:**

    A JSON-serialisable dict.
    """
    stages = []
    for k, stage in enumerate(plan.problem.stages):
        stages.append(
            {
                "t": float(stage.t1),
                "mean": _tolist(moments.mean[k + 1]),
                "cov": _tolist(moments.cov[k + 1]),
                "constraint_residual": _tolist(moments.residuals[k]),
                "output_variance": _tolist(moments.output_variance[k]),
                "running_cost": float(moments.running_cost[k]),
                "penalty_cost": float(moments.penalty_cost[k]),
                "energy": float(moments.energy[k]),
            }
        )
    value, cost = float(plan.value), float(moments.expected_cost)
    return {
        "name": name,
        "formulation": plan.formulation,
        "value": value,
        "expected_cost": cost,
        "relative_identity_error": abs(cost - value) / max(abs(value), math.ulp(1.0)),
        "t0": float(plan.problem.t0),
        "x0": _tolist(plan.problem.x0),
        "stages": stages,
    }


def monte_carlo_dict(mc, seed: int, dt: float, exact=None) -> dict:
    """The `"monte_carlo"` block of the result JSON.

    **Arguments:**

    - `mc`: a [`stochplan_jax.MonteCarlo`][].
    - `seed`: the seed of its key; `dt`: the nominal step asked for.
    - `exact`: the [`stochplan_jax.Moments`][] to compare with (adds z-scores), or None.

    **Returns:**

    A JSON-serialisable dict.
    """
    stages = []
    for k in range(len(mc.steps)):
        entry = {
            "t": float(mc.times[k + 1]),
            "steps": mc.steps[k],
            "step_size": float(mc.step_sizes[k]),
            "mean": _tolist(mc.mean[k + 1]),
            "mean_stderr": _tolist(mc.mean_stderr[k + 1]),
            "var": _tolist(np.diag(np.asarray(mc.cov[k + 1]))),
            "var_stderr": _tolist(mc.var_stderr[k + 1]),
            "cov": _tolist(mc.cov[k + 1]),
            "constraint_residual": _tolist(mc.residuals[k]),
            "output_var": None
            if mc.output_cov[k] is None
            else _tolist(np.diag(np.asarray(mc.output_cov[k]))),
        }
        stages.append(entry)
    out = {
        "paths": mc.n_paths,
        "dt": dt,
        "seed": seed,
        "engine": mc.engine,
        "antithetic": mc.antithetic,
        "chunks": mc.chunks,
        "resumed_chunks": mc.resumed_chunks,
        "cost_mean": float(mc.cost_mean),
        "cost_stderr": float(mc.cost_stderr),
        "cost_var": float(mc.cost_var),
        "stages": stages,
    }
    if exact is not None:
        out["cost_z"] = (float(mc.cost_mean) - float(exact.expected_cost)) / float(mc.cost_stderr)
    return out


def write_json_atomic(data: dict, path: str | os.PathLike) -> None:
    """Write JSON to `path` through a temporary file and a rename, never half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
