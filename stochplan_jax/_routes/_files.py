"""Route files (`.json` or `.toml`): reading them, and the result JSON of `stochplan route`."""

import os
from pathlib import Path
from typing import Any

from .._io import (
    FileErrors,
    bounds_dict,
    bounds_from_list,
    brief,
    check_keys,
    check_times,
    file_array,
    file_header,
    file_labels,
    read_data_file,
    rethrow,
    stage_arrays,
    stage_error,
)
from ._problem import RouteProblem, RouteStage, sequence_problem
from ._search import Beam

_ROUTE_STAGE_KEYS = {"t", "C", "candidates", "successors", "penalty", "bounds", "dynamics", "cost"}


def load_route(path: str | os.PathLike) -> RouteProblem:
    """Read a route file (`.json`, or `.toml` with the same structure).

    Like a problem file (see [`stochplan_jax.load_problem`][]), but each stage has
    `"t"`, `"C"`, `"candidates"` (a list of targets), optional `"successors"` (per
    candidate, indices into the next stage's candidates), optional
    `"penalty": {"weight": w}`, optional `"bounds"` (a list of bounds, as in a problem
    file: the same for every candidate) and optional `"dynamics"` / `"cost"` overrides.
    The checks and their errors are a problem file's: every error at once, each with its
    key path.

    **Arguments:**

    - `path`: the file's path.

    **Returns:**

    The [`stochplan_jax.RouteProblem`][]; its name, if any, is not part of it (see
    [`stochplan_jax.read_route_file`][]).
    """
    return read_route_file(path)[1]


def read_route_file(path: str | os.PathLike) -> tuple[str, RouteProblem]:
    """Like `load_route`, returning `(name, route)`."""
    data = read_data_file(path, "Route")
    return route_from_dict(data, default_name=Path(path).stem)


def route_from_dict(data: dict, default_name: str = "route") -> tuple[str, RouteProblem]:
    """Build `(name, route)` from the parsed contents of a route file.

    Every error of the file is reported at once, each with its key path
    (`stages[1].t`), in the order of the file, as for a problem file.
    """
    errors = FileErrors("Route")
    name, x0, t0, base, stages = file_header(data, default_name, errors)
    built = [_route_stage_from_dict(s, base, f"stages[{k}]", errors) for k, s in enumerate(stages)]
    check_times(t0, stages, errors)
    errors.raise_if_any()
    route = errors.attempt(rethrow, "route", RouteProblem, x0, t0, tuple(built))
    errors.raise_if_any()
    # the labels a problem file may carry are checked alike (the route keeps none)
    file_labels(data, route.n, route.stages[0].template.m, errors)
    errors.raise_if_any()
    return name, route


def _route_stage_from_dict(data: Any, base: dict, path: str, errors: FileErrors):
    before = errors.failures
    data = check_keys(data, _ROUTE_STAGE_KEYS, path, errors)
    for key in ("t", "C", "candidates"):
        if key not in data:
            errors.add(f"Missing required key `{path}.{key}`.")
    fields, arrays = stage_arrays(data, base, path, errors)
    candidates = data.get("candidates", [])
    if "candidates" in data and (not isinstance(candidates, list) or not candidates):
        errors.add(
            f"`{path}.candidates` must be a non-empty list of targets; got {brief(candidates)}."
        )
        candidates = []
    cands = [
        errors.attempt(file_array, c, f"{path}.candidates[{j}]") for j, c in enumerate(candidates)
    ]
    weight = None
    if "penalty" in data:
        pen = check_keys(data["penalty"], {"weight"}, f"{path}.penalty", errors)
        if "weight" not in pen:
            errors.add(f"Missing required key `{path}.penalty.weight`.")
        else:
            weight = errors.attempt(file_array, pen["weight"], f"{path}.penalty.weight")
    bounds = bounds_from_list(data["bounds"], path, errors) if "bounds" in data else ()
    t1 = errors.attempt(file_array, data["t"], f"{path}.t") if "t" in data else None
    C = errors.attempt(file_array, data["C"], f"{path}.C") if "C" in data else None
    if errors.failures > before:
        return None  # the stage cannot be built; its errors are recorded
    try:
        return RouteStage(
            t1,
            C=C,
            candidates=cands,
            successors=data.get("successors"),
            weight=weight,
            bounds=tuple(bounds),
            **arrays,
        )
    except ValueError as e:
        errors.add(stage_error(e, fields, path))
        return None


def route_result_dict(name: str, result, mc=None, route=None) -> dict:
    """The result JSON of `stochplan route`.

    **Arguments:**

    - `name`: the route problem's name.
    - `result`: a [`stochplan_jax.RouteResult`][].
    - `mc`: a [`stochplan_jax.RouteMonteCarlo`][], or None.
    - `route`: the [`stochplan_jax.RouteProblem`][] searched; with it, `"waypoints"`
      lists each stage's end time, chosen candidate and its target $C_k x = \alpha$.

    **Returns:**

    A JSON-serialisable dict with `"route"`, `"value"`, `"method"` (the method's
    name), `"beam_width"` (None but for `Beam`), `"sequences_total"`,
    `"sequences_evaluated"` and the search's statistics; for a route with bounds,
    `"infeasible"` (the sequences left out) and, with a route chosen, `"bounds"` (its
    bounds' report, as `stochplan solve` writes it).
    """
    method = result.method
    out = {
        "name": name,
        "formulation": "stagewise",
        "route": list(result.route),
        "value": float(result.value),
        "method": method.name,
        "beam_width": method.width if isinstance(method, Beam) else None,
        "sequences_total": result.sequences_total,
        "sequences_evaluated": result.sequences_evaluated,
        "sweeps": result.sweeps,
        "tails_total": list(result.tails_total),
        "survivors": list(result.survivors),
    }
    if result.bounds is not None or result.infeasible:
        out["infeasible"] = [list(seq) for seq in result.infeasible]
    if result.bounds is not None:
        problem = None if route is None else sequence_problem(route, result.route)
        out["bounds"] = bounds_dict(result.bounds, problem)
    if route is not None:
        out["waypoints"] = [
            {"t": float(stage.t1), "candidate": int(j), "target": stage.candidates[j].tolist()}
            for stage, j in zip(route.stages, result.route, strict=True)
        ]
    if mc is not None:
        out["reselection"] = {
            "paths": mc.n_paths,
            "dt": mc.dt,
            "open_loop_value": float(mc.open_loop_value),
            "open_loop_mc": [float(mc.open_loop_mean), float(mc.open_loop_stderr)],
            "feedback_mc": [float(mc.feedback_mean), float(mc.feedback_stderr)],
            "difference": [float(mc.difference_mean), float(mc.difference_stderr)],
            "switched": float(mc.switched),
        }
    return out
