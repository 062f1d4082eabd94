"""Problem files (JSON or TOML) in, result JSON out. Files are data: no eval, no pickle."""

import json
import math
import os
import re
import reprlib
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ._bounds import ChanceConstraint, SecondMomentBound
from ._checks import increasing_times
from ._custom_types import COSTS, DYNAMICS, NOISE
from ._problem import NOISE_DIMENSIONS_DIFFER, Constraint, Penalty, Problem, Stage

_TOP_KEYS = {"name", "x0", "t0", "dynamics", "cost", "stages", "state_names", "control_names"}
_DYNAMICS_KEYS = set(DYNAMICS)
_COST_KEYS = set(COSTS)
_STAGE_KEYS = {"t", "constraint", "penalty", "bounds", "dynamics", "cost"}
_CONSTRAINT_KEYS = {"C", "alpha"}
_PENALTY_KEYS = {"weight", "C", "beta"}
# a second-moment bound, or (with `radius` and `probability`) a chance constraint, whose
# `bound` is then its method's name
_BOUND_KEYS = {"C", "beta", "bound", "radius", "probability"}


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
    return read_problem(path)[:2]


def read_problem(path: str | os.PathLike) -> tuple[str, Problem, dict]:
    """`(name, problem, labels)`: `labels` holds the file's optional `state_names` and
    `control_names` (lists of strings, or None), which tables, JSON and figures use."""
    data = read_data_file(path, "Problem")
    return labelled_problem_from_dict(data, default_name=Path(path).stem)


def read_data_file(path: Path, kind: str) -> Any:
    """The parsed contents of a `.json` or `.toml` file (`kind` names it in errors).

    **Arguments:**

    - `path`: the file.
    - `kind`: what the file holds, e.g. `"Problem"` or `"Route"`.

    **Returns:**

    The parsed data.
    """
    if not isinstance(path, str | os.PathLike):
        raise ValueError(
            f"`path` must be the {kind} file's path (a str or pathlib.Path); got {path!r}."
        )
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} file `{path}` does not exist (or is not a file).")
    try:
        # checked before reading (a sparse file of 200 GB would fill the memory), and read
        # no further than the limit (a file may grow, or misstate its size)
        size = path.stat().st_size
        if size <= MAX_FILE_BYTES:
            with path.open("rb") as f:
                raw = f.read(MAX_FILE_BYTES + 1)
            size = max(size, len(raw))
    except OSError as e:
        raise ValueError(f"{kind} file `{path}` cannot be read: {e.strerror or e}.") from None
    if size > MAX_FILE_BYTES:
        raise ValueError(
            f"{kind} file `{path}` is {size:,} bytes; a {kind.lower()} file may be at most "
            f"{MAX_FILE_BYTES:,} bytes ({MAX_FILE_BYTES // 2**20} MiB). Give large "
            "time-varying coefficients as functions of time in Python instead."
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{kind} file `{path}` is not UTF-8 text (byte {e.start} is {raw[e.start]:#04x})."
        ) from None
    toml = path.suffix.lower() == ".toml"
    try:
        data = tomllib.loads(text) if toml else json.loads(text, object_pairs_hook=_unique_keys)
    except RecursionError:
        raise ValueError(_too_deep(path, kind)) from None
    except ValueError as e:  # a syntax error, or an integer of more than 4300 digits
        where = _long_integer(text) if "integer string conversion" in str(e) else None
        if where is not None:
            raise ValueError(f"`{path}`, {where}") from None
        raise ValueError(f"`{path}` is not valid {'TOML' if toml else 'JSON'}: {e}") from None
    if _depth(data) > MAX_DEPTH:
        raise ValueError(_too_deep(path, kind))
    return data


# Python reads an integer of at most this many digits (`sys.get_int_max_str_digits`)
_LONG_INTEGER = re.compile(r"(?<![\w.])[+-]?\d(?:_?\d){4300,}")


def _long_integer(text: str) -> str | None:
    """Where the file's first integer too long for Python to read is, and what it is
    (the parsers' own error names neither), or None if there is none."""
    found = _LONG_INTEGER.search(text)
    if found is None:
        return None
    line = text.count("\n", 0, found.start()) + 1
    column = found.start() - text.rfind("\n", 0, found.start())
    before = text[max(text.rfind("\n", 0, found.start()) + 1, found.start() - 40) : found.start()]
    number = found.group()
    digits = len(number) - number.count("_") - (number[0] in "+-")
    return (
        f"line {line}, column {column} (after {before.strip()!r}): an integer of "
        f"{digits:,} digits, beyond any value a problem takes (float64 ends near 1.8e308) "
        "and longer than Python reads (4300 digits)."
    )


def _unique_keys(pairs: list) -> dict:
    """A JSON object, refusing a key given twice (json keeps the last one silently)."""
    data = dict(pairs)
    if len(data) < len(pairs):
        seen = set()
        twice = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise ValueError(f"the key {brief(twice)} appears twice in one object")
    return data


# a problem file nests 6 levels at most (`stages[k].dynamics.G[i][j][a]`)
MAX_DEPTH = 32
# the largest problem or route file read: n = 60 states with a (n, n, n) noise on 100
# stages is about 30 MB of JSON
MAX_FILE_BYTES = 64 * 2**20

_BRIEF = reprlib.Repr()  # Python 3.11's takes no keywords
_BRIEF.maxlevel, _BRIEF.maxlist, _BRIEF.maxdict = 3, 6, 6
_BRIEF.maxstring, _BRIEF.maxother, _BRIEF.maxlong = 60, 60, 40


def brief(value: Any) -> str:
    """`value` as a short text for an error message: its start, and the shape of a long
    nested list (a message never echoes a whole 50 MB value back).

    **Arguments:**

    - `value`: a value read from a file.

    **Returns:**

    Its `repr` if short, else a cut `repr` with the list's shape or the string's length.
    """
    text = _BRIEF.repr(value)
    if "..." not in text:
        return text
    if isinstance(value, str):
        return f"{text} (a string of {len(value):,} characters)"
    if isinstance(value, list):
        try:
            shape = np.shape(np.asarray(value, dtype=object))
        except ValueError:  # ragged
            shape = (len(value),)
        return f"{text} (a list of shape {shape})"
    return text


def _too_deep(path: Path, kind: str) -> str:
    return (
        f"{kind} file `{path}` nests lists or tables too deeply (more than {MAX_DEPTH} "
        "levels; a problem file needs 6)."
    )


def _depth(data: Any) -> int:
    """How deeply lists and dicts nest in `data`, without recursion."""
    deepest, todo = 0, [(data, 1)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, (list, dict)):
            deepest = max(deepest, depth)
            if depth > MAX_DEPTH:
                break
            todo.extend((x, depth + 1) for x in (item.values() if isinstance(item, dict) else item))
    return deepest


class FileErrors:
    """Every error found in one file, in the order of the file, raised together.

    A file with three mistakes is reported in one run: each part of the file is checked
    on its own (`attempt`), the parts that depend on a failed one are skipped, and
    `raise_if_any` raises one `ValueError` that lists them all, the first one first.
    """

    def __init__(self, kind: str):
        self.kind = kind
        self.messages: list[str] = []
        self.failures = 0  # every failed part, repeated messages included

    def add(self, message: str) -> None:
        self.failures += 1
        if message not in self.messages:  # a top-level default is reported once
            self.messages.append(message)

    def attempt(self, build, *args, **kwargs):
        """`build(*args, **kwargs)`, or None after recording its `ValueError`."""
        try:
            return build(*args, **kwargs)
        except ValueError as e:
            self.add(str(e))
            return None

    def raise_if_any(self) -> None:
        if len(self.messages) == 1:
            raise ValueError(self.messages[0])
        if self.messages:
            lines = "\n".join(f"  - {m}" for m in self.messages)
            raise ValueError(f"{self.kind} file has {len(self.messages)} errors:\n{lines}")


def check_keys(data: Any, allowed: set, path: str, errors: FileErrors | None = None) -> dict:
    """`data` as a dict whose keys are all in `allowed`, else an error naming `path`.

    With `errors`, every unknown key is recorded there and left out of the dict returned
    (and a value that is not a table is recorded and read as an empty one).
    """
    where = path or "the top level"
    if not isinstance(data, dict):
        message = f"`{where}` must be a table/object; got {type(data).__name__}."
        if errors is None:
            raise ValueError(message)
        errors.add(message)
        return {}
    prefix = f"{path}." if path else ""
    for key in sorted(set(data) - allowed):
        message = f"Unknown key `{prefix}{key}`; allowed keys at `{where}` are {sorted(allowed)}."
        if errors is None:
            raise ValueError(message)
        errors.add(message)
    return {k: v for k, v in data.items() if k in allowed}


def file_array(value: Any, path: str) -> np.ndarray:
    """A nested list of numbers as a float array, or an error naming the key path."""

    def bad(v) -> bool:
        if isinstance(v, list):
            return any(bad(x) for x in v)
        return isinstance(v, bool) or not isinstance(v, (int, float))

    if bad(value):
        raise ValueError(
            f"`{path}` must be a number or a nested list of numbers; got {brief(value)}."
        )
    try:
        arr = np.asarray(value, dtype=float)
    except OverflowError:  # an integer beyond the float range, e.g. 400 digits
        raise ValueError(f"`{path}` must be finite; got a number too large for a float.") from None
    except ValueError:
        raise ValueError(
            f"`{path}` must be a rectangular nested list; got {brief(value)}."
        ) from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{path}` must be finite; got {brief(value)}.")
    return arr


def file_names(message: str) -> str:
    """A library message in the file's key names: a stage's `t1` is the file's `t`."""
    message = re.sub(r"`(stages\[\d+\])\.t1`", r"`\1.t`", message)
    return re.sub(r"`t1`|\bt1 =", lambda m: m.group(0).replace("t1", "t"), message)


def rethrow(path: str, build, *args, **kwargs):
    """`build(*args, **kwargs)`, its `ValueError` prefixed with the file's key `path`."""
    try:
        return build(*args, **kwargs)
    except ValueError as e:
        raise ValueError(f"{path}: {file_names(str(e))}") from None


def file_header(data: dict, default_name: str, errors: FileErrors) -> tuple:
    """The parts shared by problem and route files: `(name, x0, t0, base, stages)`.

    `base` maps each top-level dynamics or cost key to `(value, key path)`, the defaults
    of every stage; `stages` is the raw list of stage dicts (empty after an error). Errors
    go to `errors`; a part in error is None.
    """
    data = check_keys(data, _TOP_KEYS, "", errors)
    name = data.get("name", default_name)
    if not isinstance(name, str):
        errors.add(f"`name` must be a string; got {brief(name)}.")
    for key in ("x0", "stages"):
        if key not in data:
            errors.add(f"Missing required key `{key}`.")
    x0 = errors.attempt(file_array, data["x0"], "x0") if "x0" in data else None
    t0 = errors.attempt(file_array, data.get("t0", 0.0), "t0")
    dynamics = check_keys(data.get("dynamics", {}), _DYNAMICS_KEYS, "dynamics", errors)
    cost = check_keys(data.get("cost", {}), _COST_KEYS, "cost", errors)
    base = {k: (v, f"dynamics.{k}") for k, v in dynamics.items()}
    base |= {k: (v, f"cost.{k}") for k, v in cost.items()}
    stages = data.get("stages", [])
    if "stages" in data and (not isinstance(stages, list) or not stages):
        errors.add(f"`stages` must be a non-empty list; got {brief(stages)}.")
        stages = []
    return name, x0, t0, base, stages


def problem_from_dict(data: dict, default_name: str = "problem") -> tuple[str, Problem]:
    """Build `(name, problem)` from the parsed contents of a problem file.

    Every error of the file is reported at once, each with its key path (`stages[1].t`),
    in the order of the file.
    """
    return labelled_problem_from_dict(data, default_name)[:2]


def labelled_problem_from_dict(data: dict, default_name: str = "problem") -> tuple:
    """`(name, problem, labels)` from the parsed contents of a problem file."""
    errors = FileErrors("Problem")
    name, x0, t0, base, stages = file_header(data, default_name, errors)
    built = [_stage_from_dict(s, base, f"stages[{k}]", errors) for k, s in enumerate(stages)]
    check_times(t0, stages, errors)
    errors.raise_if_any()
    problem = errors.attempt(rethrow, "problem", Problem, x0, t0, tuple(built))
    errors.raise_if_any()
    labels = file_labels(data, problem.n, problem.stages[0].m, errors)
    errors.raise_if_any()
    return name, problem, labels


def file_labels(data: Any, n: int, m: int, errors: FileErrors) -> dict:
    """The file's optional `state_names` and `control_names`, each checked to be a list
    of `n` (`m`) strings; None where not given or in error (recorded in `errors`)."""
    labels = {}
    for key, size in {"state_names": n, "control_names": m}.items():
        names = data.get(key) if isinstance(data, dict) else None
        ok = isinstance(names, list) and all(isinstance(x, str) for x in names)
        if names is not None and not (ok and len(names) == size):
            errors.add(
                f"`{key}` must be a list of {size} strings (one per component); got {brief(names)}."
            )
        labels[key] = names
    return labels


def check_times(t0, stages: list, errors: FileErrors) -> None:
    """The stage times `stages[k].t` strictly increasing after `t0`, where they parse."""
    times = [("t0", t0)] + [
        (f"stages[{k}].t", s.get("t") if isinstance(s, dict) else None)
        for k, s in enumerate(stages)
    ]
    known = []
    for key, t in times:
        number = isinstance(t, (int, float, np.ndarray)) and not isinstance(t, bool)
        if number and np.shape(t) == () and _finite(t):  # else: reported as malformed
            known.append((key, float(t)))
    increasing = increasing_times([t for _, t in known])
    for (before, a), (key, b), ok in zip(known[:-1], known[1:], increasing, strict=True):
        if not ok:
            errors.add(
                f"problem: Stage times must be strictly increasing: `{key}` = {b} must be "
                f"> `{before}` = {a}."
            )


def _finite(t) -> bool:
    try:
        return bool(np.isfinite(float(t)))
    except (OverflowError, TypeError, ValueError):
        return False


def stage_arrays(data: dict, base: dict, path: str, errors: FileErrors) -> tuple[dict, dict]:
    """A stage's dynamics and cost: the file's defaults, then the stage's overrides.

    Returns `(fields, arrays)`: each key's `(value, key path)` (to name the key in a later
    error) and its array (None where in error, recorded in `errors`).
    """
    fields = dict(base)
    for group, keys in (("dynamics", _DYNAMICS_KEYS), ("cost", _COST_KEYS)):
        local = check_keys(data.get(group, {}), keys, f"{path}.{group}", errors)
        fields |= {k: (v, f"{path}.{group}.{k}") for k, v in local.items()}
    for key in ("A", "B"):
        if key not in fields:
            errors.add(
                f"Missing `{path}.dynamics.{key}`: give `dynamics.{key}` at the top level "
                "or in the stage."
            )
    arrays = {k: errors.attempt(file_array, v, where) for k, (v, where) in fields.items()}
    return fields, arrays


def stage_error(e: ValueError, fields: dict, path: str) -> str:
    """A stage's construction error, attributed to the file key its value came from.

    A value from the top-level `dynamics` or `cost` is that key's error (`dynamics.G`),
    not the stage's; a stage's own key is named in full (`stages[1].cost.R`).
    """
    message = file_names(str(e))
    if message.startswith(NOISE_DIMENSIONS_DIFFER):
        # two fields, each maybe from another part of the file: name each by its key
        for key in NOISE:
            if key in fields:
                message = message.replace(f"`{key}` ", f"`{fields[key][1]}` ")
        return f"{path}: {message}"
    named = re.match(r"`(\w+)`", str(e))
    key = named.group(1) if named else None
    if key in fields:
        return f"{fields[key][1]}: {message}"
    if key == "t1":
        return f"{path}.t: {message}"
    return f"{path}: {message}"


def _stage_from_dict(data: Any, base: dict, path: str, errors: FileErrors) -> Stage | None:
    before = errors.failures
    data = check_keys(data, _STAGE_KEYS, path, errors)
    if "t" not in data:
        errors.add(f"Missing required key `{path}.t` (the stage's end time).")
    fields, arrays = stage_arrays(data, base, path, errors)
    constraint = penalty = None
    if "constraint" in data:
        c = check_keys(data["constraint"], _CONSTRAINT_KEYS, f"{path}.constraint", errors)
        for key in ("C", "alpha"):
            if key not in c:
                errors.add(f"Missing required key `{path}.constraint.{key}`.")
        parts = {k: errors.attempt(file_array, v, f"{path}.constraint.{k}") for k, v in c.items()}
        if len(parts) == 2 and all(v is not None for v in parts.values()):
            constraint = errors.attempt(
                rethrow, f"{path}.constraint", Constraint, parts["C"], parts["alpha"]
            )
    if "penalty" in data:
        pen = check_keys(data["penalty"], _PENALTY_KEYS, f"{path}.penalty", errors)
        if "weight" not in pen:
            errors.add(f"Missing required key `{path}.penalty.weight`.")
        opt = {k: errors.attempt(file_array, v, f"{path}.penalty.{k}") for k, v in pen.items()}
        if "weight" in opt and all(v is not None for v in opt.values()):
            weight = opt.pop("weight")
            penalty = errors.attempt(rethrow, f"{path}.penalty", Penalty, weight, **opt)
    bounds = bounds_from_list(data["bounds"], path, errors) if "bounds" in data else ()
    t1 = errors.attempt(file_array, data["t"], f"{path}.t") if "t" in data else None
    failed = errors.failures > before
    arrays = {k: v for k, v in arrays.items() if v is not None}
    if "A" not in arrays or "B" not in arrays:
        return None  # nothing more to check without the dynamics
    # the rest of the stage is checked even when a part failed: a stand-in end time, and
    # no constraint or penalty where those failed (each failure is recorded already)
    try:
        stage = Stage(
            0.0 if t1 is None else t1,
            constraint=constraint,
            penalty=penalty,
            bounds=tuple(b for b in bounds if b is not None),
            **arrays,
        )
    except ValueError as e:
        errors.add(stage_error(e, fields, path))
        return None
    return None if failed else stage


def bounds_from_list(data: Any, path: str, errors: FileErrors) -> list:
    """A stage's `bounds`: a list of tables, each a second-moment bound (`C`, `beta`,
    `bound` a number or a matrix) or, with `radius` and `probability`, a chance
    constraint (`bound`: "markov", "cantelli" or "gaussian", default "markov"). A bound
    in error is None (its error recorded)."""
    if not isinstance(data, list):
        errors.add(f"`{path}.bounds` must be a list of tables; got {brief(data)}.")
        return []
    out = []
    for j, table in enumerate(data):
        where = f"{path}.bounds[{j}]"
        table = check_keys(table, _BOUND_KEYS, where, errors)
        chance = "radius" in table or "probability" in table
        needed = ("C", "beta", "radius", "probability") if chance else ("C", "beta", "bound")
        missing = [k for k in needed if k not in table]
        for key in missing:
            errors.add(f"Missing required key `{where}.{key}`.")
        if missing:
            out.append(None)
            continue
        if chance:
            method = table.get("bound", "markov")
            parts = {k: errors.attempt(file_array, table[k], f"{where}.{k}") for k in needed}
            build = ChanceConstraint
            args = (*parts.values(), method)
        else:
            parts = {k: errors.attempt(file_array, table[k], f"{where}.{k}") for k in needed}
            build, args = SecondMomentBound, tuple(parts.values())
        if any(v is None for v in parts.values()):
            out.append(None)
            continue
        out.append(errors.attempt(rethrow, where, build, *args))
    return out


def _tolist(x) -> Any:
    return None if x is None else np.asarray(x).tolist()


def result_dict(name: str, plan, moments, labels: dict | None = None) -> dict:
    """The result JSON of `stochplan solve`: value, expected cost and per-stage moments.

    **Arguments:**

    - `name`: the problem's name.
    - `plan`: a [`stochplan_jax.Plan`][].
    - `moments`: its [`stochplan_jax.Moments`][].
    - `labels`: optional `state_names` and `control_names` (from the problem file),
      written beside the vectors they name.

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
        **{k: list(v) for k, v in (labels or {}).items() if v is not None},
        "stages": stages,
        **({} if plan.bounds is None else {"bounds": bounds_dict(plan.bounds, plan.problem)}),
    }


# what each kind of bound promises, as the result JSON and the CLI say it
GUARANTEES = {
    "second moment": "a bound on the second moment itself",
    "markov": "a guarantee for any distribution (Markov's inequality)",
    "cantelli": "a guarantee for any distribution (Cantelli's inequality)",
    "gaussian": "an approximation (the Gaussian quantile), not a guarantee",
}


def bounds_dict(report, problem=None) -> dict:
    """The `"bounds"` block of the result JSON: each bound's multiplier, second moment
    and bound, whether it is active and what its probability rests on (with `problem`,
    a chance constraint's radius and promised probability too); the dual value, the gap
    and the search's iterations.

    **Arguments:**

    - `report`: a plan's [`stochplan_jax.BoundsReport`][].
    - `problem`: the plan's [`stochplan_jax.Problem`][], or None.

    **Returns:**

    A JSON-serialisable dict.
    """
    entries = []
    for i, label in enumerate(report.labels):
        method = report.methods[i]
        entries.append(
            {
                "where": label,
                "method": method,
                "guarantee": GUARANTEES[method],
                "bound": _tolist(report.bounds[i]),
                "second_moment": _tolist(report.second_moments[i]),
                "multiplier": _tolist(report.multipliers[i]),
                "active": bool(report.active[i]),
            }
        )
        if problem is not None and method != "second moment":
            k, j = (int(v) for v in re.findall(r"\d+", label))
            bound = problem.stages[k].bounds[j]
            entries[-1]["radius"] = float(bound.radius)
            entries[-1]["probability"] = float(bound.probability)
    return {
        "dual_value": float(report.dual_value),
        "gap": float(report.gap),
        "iterations": int(report.iterations),
        "entries": entries,
    }


_CHANCE_PLACE = re.compile(r"stages\[\d+\]\.bounds\[\d+\]")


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
    # the chance constraints' events (the run adds them under their places)
    chance = {k: v for k, v in mc.functionals.items() if _CHANCE_PLACE.fullmatch(k)}
    if chance:
        out["chance"] = [
            {"where": k, "probability": float(m), "stderr": float(se)}
            for k, (m, se) in chance.items()
        ]
    units = mc.n_paths // (2 if mc.antithetic else 1)
    if units < 2:  # no spread from one sample: null, with the reason beside it
        for entry in [out, *stages]:
            for k in _SPREAD_KEYS & set(entry):
                entry[k] = None
        for entry in out.get("chance", []):
            entry["stderr"] = None
        out["null_values"] = (
            "the standard errors, variances and covariances need at least 2 sampling units "
            f"(paths, or antithetic pairs); this run has {units}"
        )
    if exact is not None:
        se = out["cost_stderr"]
        ok = se is not None and math.isfinite(se) and se > 0
        out["cost_z"] = (float(mc.cost_mean) - float(exact.expected_cost)) / se if ok else None
    return out


# the entries of a Monte Carlo block that measure a spread (undefined for one sample)
_SPREAD_KEYS = {"mean_stderr", "var", "var_stderr", "cov", "output_var", "cost_stderr", "cost_var"}


def write_json_atomic(data: dict, path: str | os.PathLike) -> None:
    """Write `data` as strict JSON to `path`, replacing it safely (never half a file).

    A value that is not finite (NaN, infinity: strict parsers reject them) is written
    as `null`, and a top-level `"non_finite"` entry lists where and why. The file is
    written by `_output.write_file`: through a symlink, in place to a
    device, atomically (keeping the mode) to a regular file.

    **Arguments:**

    - `data`: a JSON-serialisable dict.
    - `path`: the file.

    **Returns:**

    Nothing; an `OSError` names `path`.
    """
    from ._output import write_file

    nulled: list[str] = []
    clean = _finite_json(data, "", nulled)
    if nulled:
        clean["non_finite"] = {
            "reason": "not finite (NaN or infinity), written as null",
            "keys": sorted(set(nulled)),
        }
    text = json.dumps(clean, indent=2, allow_nan=False) + "\n"
    write_file(path, text.encode())


def _finite_json(value: Any, where: str, nulled: list[str]) -> Any:
    """`value` with every non-finite float replaced by None; `nulled` gets their keys."""
    if isinstance(value, dict):
        return {
            k: _finite_json(v, f"{where}.{k}" if where else str(k), nulled)
            for k, v in value.items()
        }
    if isinstance(value, (list, tuple)):
        return [_finite_json(v, where, nulled) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        nulled.append(where)  # the key, not each entry of its list
        return None
    return value
