"""Figures of any plan, and of the paper's examples (matplotlib is imported here only).

The general plots take any plan (or its problem, or an
[`stochplan_jax.examples.Example`][]), its exact moments on a time grid and optionally a
Monte Carlo run: [`stochplan_jax.plot.mean_path_plot`][] (the mean path in two outputs
with covariance ellipses and the targets), [`stochplan_jax.plot.time_plot`][] (outputs
and controls against time with bands) and [`stochplan_jax.plot.overview_figure`][]
(both). They are labelled from the state and control names (a problem file's
`state_names` and `control_names`, an example's labels, or `x1`, `u1`, ...) and their
limits hold every path, ellipse and target drawn.

The worked examples' figures follow the paper's Figures 1 and 2 and are built on the
general plots where they draw the same thing, adding only what is particular to the
example (the robot's corridor, the investment's cash value). Nothing is recomputed
here, except the portfolio's closed-form reference curves (its frontier and the density
of its terminal wealth).
"""

from typing import Any, NamedTuple

import numpy as np

MISSING_MATPLOTLIB = (
    "the figures need matplotlib, which is not installed; it comes with the `demo` extra: "
    "pip install 'stochplan_jax[demo]' (from the repository: pip install '.[demo]')"
)


def require_matplotlib() -> None:
    """Import matplotlib, or fail at once with the install command (before any work).

    **Raises:**

    `ModuleNotFoundError` naming the `demo` extra when matplotlib is not installed.
    """
    _pyplot()


def _pyplot():
    try:
        import matplotlib
    except ImportError as e:  # the core installs without it: name the extra that has it
        raise ModuleNotFoundError(MISSING_MATPLOTLIB, name="matplotlib") from e

    matplotlib.use("Agg")  # files only: works on machines without a display
    import matplotlib.pyplot as plt

    return plt


def close(fig) -> None:
    """Release a figure's memory (pyplot keeps every figure it made until closed).

    **Arguments:**

    - `fig`: a matplotlib `Figure` from this module.
    """
    _pyplot().close(fig)


class _Source(NamedTuple):
    """What a plot reads from its first argument (a plan, a problem or an example)."""

    problem: Any
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    state_offset: np.ndarray
    control_offset: np.ndarray
    time_unit: str


def _names(names, size: int, arg: str, what: str, prefix: str) -> tuple[str, ...]:
    """`names` checked to be `size` strings; `prefix1, prefix2, ...` when None."""
    if names is None:
        return tuple(f"{prefix}{i + 1}" for i in range(size))
    try:
        out = tuple(names) if not isinstance(names, str) else None
    except TypeError:
        out = None
    if out is None or len(out) != size or not all(isinstance(x, str) for x in out):
        raise ValueError(f"`{arg}` must be {size} strings, one per {what}; got {names!r}.")
    return out


def _source(plan, state_names=None, control_names=None) -> _Source:
    from ._problem import Problem
    from ._solution import Plan
    from .examples import Example

    unit, offsets = "", (None, None)
    if isinstance(plan, Example):
        problem, unit = plan.problem, plan.time_unit
        state_names = plan.state_labels if state_names is None else state_names
        control_names = plan.control_labels if control_names is None else control_names
        offsets = (plan.state_offset, plan.control_offset)
    elif isinstance(plan, Plan):
        problem = plan.problem
    elif isinstance(plan, Problem):
        problem = plan
    else:
        raise ValueError(
            "`plan` must be a stochplan_jax.Plan, a Problem or an examples.Example; "
            f"got {type(plan).__name__}."
        )
    n, m = problem.n, problem.stages[0].m
    return _Source(
        problem,
        _names(state_names, n, "state_names", "state", "x"),
        _names(control_names, m, "control_names", "control", "u"),
        np.zeros(n) if offsets[0] is None else np.asarray(offsets[0], dtype=float),
        np.zeros(m) if offsets[1] is None else np.asarray(offsets[1], dtype=float),
        unit,
    )


def _combination(row, names) -> str:
    """A linear output as text: `-P + V`, `x + 2 y`."""
    terms = []
    for a, name in zip(row, names, strict=True):
        if abs(a) <= 1e-12 * np.abs(row).max():
            continue
        size = "" if np.isclose(abs(a), 1.0) else f"{abs(a):.3g} "
        sign = "-" if a < 0 else "+"
        terms.append(f"{sign} {size}{name}" if terms else f"{'-' if a < 0 else ''}{size}{name}")
    return " ".join(terms) or "0"


def _short(name: str) -> str:
    """A label without its trailing unit: `x position (m)` -> `x position`."""
    head, paren, _ = name.rpartition(" (")
    return head if paren and name.endswith(")") and head else name


def _indices(values, size: int, arg: str, what: str) -> list[int]:
    """`values` checked to be indices in `0..size-1`."""
    from ._checks import as_index

    try:
        idx = [as_index(v) for v in values]
    except TypeError:
        idx = [None]
    if not all(i is not None and 0 <= i < size for i in idx):
        raise ValueError(f"`{arg}` must be {what} indices in 0..{size - 1}; got {values!r}.")
    return idx


def _rows(outputs, n: int, names, output_names, arg: str = "outputs"):
    """`(rows, labels)`: the outputs as the rows of a `(q, n)` matrix, and their names."""
    bad = ValueError(
        f"`{arg}` must be state indices in 0..{n - 1} or a (q, {n}) matrix whose rows are "
        f"outputs; got {outputs!r}."
    )
    nested = isinstance(outputs, np.ndarray) and outputs.ndim != 1
    if (
        isinstance(outputs, list | tuple | range | np.ndarray)
        and not nested
        and not any(isinstance(v, list | tuple | np.ndarray) for v in outputs)
    ):
        try:
            idx = _indices(outputs, n, arg, "state")
        except ValueError:
            raise bad from None
        rows, labels = np.eye(n)[idx].reshape(len(idx), n), tuple(names[i] for i in idx)
    else:
        try:
            rows = np.asarray(outputs, dtype=float)
        except (TypeError, ValueError):
            raise bad from None
        if rows.ndim != 2 or rows.shape[1] != n or not np.isfinite(rows).all():
            raise bad
        labels = tuple(_combination(r, names) for r in rows)
    if output_names is not None:
        labels = _names(output_names, rows.shape[0], "output_names", "output", "y")
    return rows, labels


def _check_results(problem, mom, mc) -> None:
    """`mom` (with a grid) and `mc` (or None) must be the results of this problem."""
    from ._moments import Moments
    from ._monte_carlo._results import MonteCarlo

    N1, n = len(problem.stages) + 1, problem.n
    if not isinstance(mom, Moments) or np.shape(mom.mean) != (N1, n):
        what = type(mom).__name__ if not isinstance(mom, Moments) else np.shape(mom.mean)
        raise ValueError(
            f"`mom` must be the Moments of this problem (mean ({N1}, {n})); got {what}."
        )
    if mom.ts is None:
        raise ValueError(
            "`mom` must hold the moments on a time grid, from `moments(plan, ts)`; got "
            "`mom.ts` None."
        )
    if mc is not None and (not isinstance(mc, MonteCarlo) or np.shape(mc.mean) != (N1, n)):
        what = type(mc).__name__ if not isinstance(mc, MonteCarlo) else np.shape(mc.mean)
        raise ValueError(
            f"`mc` must be None or the MonteCarlo of this problem (mean ({N1}, {n})); got {what}."
        )


def _positive(value, arg: str) -> float:
    from ._checks import is_nonnegative_real

    if not is_nonnegative_real(value) or value == 0:
        raise ValueError(f"`{arg}` must be a positive number; got {value!r}.")
    return float(value)


def _count(value, arg: str) -> int:
    from ._checks import as_index

    k = as_index(value)
    if k is None or k < 0:
        raise ValueError(f"`{arg}` must be an integer >= 0; got {value!r}.")
    return k


def _target(stage, row, off: float) -> float | None:
    """The value of the output `row @ x` that stage's constraint fixes, or None.

    The output is fixed when `row` lies in the row space of the constraint's `C`:
    `row = w @ C` gives `row @ E{X} = w @ alpha`.
    """
    if stage.constraint is None:
        return None
    C, alpha = np.asarray(stage.constraint.C), np.asarray(stage.constraint.alpha)
    w = np.linalg.lstsq(C.T, row, rcond=None)[0]
    if np.linalg.norm(C.T @ w - row) > 1e-9 * max(1.0, np.linalg.norm(row)):
        return None
    return float(w @ alpha) + off


def _plane_target(stage, rows, off):
    """What stage's constraint fixes in the plane of two outputs.

    **Returns:** `("point", (y1, y2))`, `("line", (a, b, v))` for the line
    $a y_1 + b y_2 = v$ (one combination is fixed), or None.
    """
    if stage.constraint is None:
        return None
    C = np.asarray(stage.constraint.C)
    basis = np.linalg.svd(C, full_matrices=False)[2]  # C has full row rank
    outside = rows.T - basis.T @ (basis @ rows.T)  # the parts outside C's row space
    _, s, vt = np.linalg.svd(outside)
    rank = int(np.sum(s > 1e-9 * max(1.0, np.linalg.norm(rows))))
    if rank == 0:
        return "point", tuple(_target(stage, r, o) for r, o in zip(rows, off, strict=True))
    if rank == 1:
        v = vt[-1] / vt[-1][np.argmax(np.abs(vt[-1]))]  # the largest coefficient is 1
        a, b = v if v[0] >= 0 else -v  # x + y, not -x - y
        return "line", (a, b, _target(stage, a * rows[0] + b * rows[1], a * off[0] + b * off[1]))
    return None


def _ellipse_points(mean, cov, sigma: float) -> np.ndarray:
    """The `sigma`-ellipse of a planar normal, as `(2, 200)` points."""
    vals, vecs = np.linalg.eigh(np.asarray(cov))
    angle = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    half = sigma * np.sqrt(np.clip(vals, 0, None))[:, None]
    return np.asarray(mean)[:, None] + vecs @ (half * circle)


def _span(values, margin: float = 0.05, right: float = 0.0) -> tuple[float, float]:
    """Limits holding every finite value, with a margin (`right`: more room above)."""
    v = np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in values])
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    width = hi - lo if hi > lo else max(abs(lo), 1.0) * 0.2
    return lo - margin * width, hi + (margin + right) * width


def _axes(ax):
    if ax is None:
        fig, ax = _pyplot().subplots(figsize=(7, 6))
        return fig, ax
    return ax.figure, ax


def _time_label(unit: str) -> str:
    return f"time t ({unit})" if unit else "time t"


def _at(t: float, unit: str) -> str:
    return f"t = {t:g} {unit}" if unit else f"t = {t:g}"


def mean_path_plot(
    plan,
    mom,
    mc=None,
    *,
    outputs=(0, 1),
    sigma: float = 2.0,
    along: int = 6,
    n_paths: int = 10,
    state_names=None,
    output_names=None,
    control_names=None,
    equal_aspect: bool = False,
    ax=None,
):
    """The mean path in the plane of two outputs, with covariance ellipses and targets.

    Draws the exact mean $E\\{y(t)\\}$ of two outputs $y = C X$ on the moments' grid,
    the exact `sigma`-ellipses of $y$ at every waypoint (annotated with their times) and
    at `along` times between them, the start, and what each waypoint constraint fixes in
    this plane: a point (both outputs are constrained) or a line (one combination is,
    as the robot's $E\\{x + y\\} = 0$). With a Monte Carlo run: its `sigma`-ellipses at
    the waypoints (from all its paths) and, when it saved paths, `n_paths` of them and
    the mean of all the saved ones. The limits hold every path, ellipse and target.

    **Arguments:**

    - `plan`: the [`stochplan_jax.Plan`][], its [`stochplan_jax.Problem`][], or an
      [`stochplan_jax.examples.Example`][] (whose labels name the states, and whose
      `state_offset` is added: the physical quantities are drawn).
    - `mom`: the plan's [`stochplan_jax.Moments`][] on a time grid (`moments(plan, ts)`).
    - `mc`: optional [`stochplan_jax.MonteCarlo`][] of the plan (`save_paths=k` for the
      paths).
    - `outputs`: two state indices (default the first two states), or a `(2, n)` matrix
      whose rows are the outputs.
    - `sigma`: the ellipses' size in standard deviations.
    - `along`: how many ellipses to draw along the path between the waypoints.
    - `n_paths`: how many saved paths to draw.
    - `state_names`: a name per state (default: the example's labels, or `x1`, `x2`,
      ...), such as a problem file's `state_names`.
    - `output_names`: a name per output (default: from `state_names`).
    - `control_names`: unused here, but checked and accepted, so that a problem file's
      names pass as they come (`**labels`).
    - `equal_aspect`: one unit is as long on both axes (outputs in the same unit).
    - `ax`: a matplotlib `Axes` to draw in (default: a new figure).

    **Returns:**

    `(fig, ax)`: the matplotlib `Figure` and `Axes`.
    """
    src = _source(plan, state_names, control_names)
    problem = src.problem
    rows, labels = _rows(outputs, problem.n, src.state_names, output_names)
    if rows.shape[0] != 2:
        raise ValueError(f"`outputs` must name two outputs (the plane drawn); got {len(rows)}.")
    sigma, along, n_paths = (
        _positive(sigma, "sigma"),
        _count(along, "along"),
        _count(n_paths, "n_paths"),
    )
    _check_results(problem, mom, mc)
    fig, ax = _axes(ax)
    off = rows @ src.state_offset
    times = np.asarray(problem.times)
    drawn = []  # every point drawn: the limits hold them all
    s = f"{sigma:g}-sigma"
    # Monte Carlo first (underneath): saved paths and their mean
    if mc is not None and mc.paths is not None:
        _plane_paths(ax, mc, rows, off, n_paths, drawn)
    # the exact mean, its ellipses along the path, then at the waypoints
    ey = np.asarray(mom.ts_mean) @ rows.T + off
    ecov = rows @ np.asarray(mom.ts_cov) @ rows.T
    ax.plot(ey[:, 0], ey[:, 1], "--", color="k", lw=1, label="exact mean")
    drawn.append(ey)
    for j, i in enumerate(np.linspace(0, len(ey) - 1, along + 2).round().astype(int)[1:-1]):
        pts = _ellipse_points(ey[i], ecov[i], sigma)  # strictly between the grid's ends
        label = f"exact {s} ellipses along the path" if j == 0 else None
        ax.plot(pts[0], pts[1], color="0.6", lw=0.7, label=label)
        drawn.append(pts.T)
    for k in range(1, len(times)):
        _waypoint_ellipses(
            ax, k, mom, mc, rows, off, sigma, _at(float(times[k]), src.time_unit), drawn
        )
    start = rows @ np.asarray(problem.x0) + off
    ax.plot(*start, "o", color="tab:green", ms=8, label=f"start ({start[0]:.3g}, {start[1]:.3g})")
    drawn.append(start[None])
    _draw_plane_targets(ax, problem, rows, off, labels, src.time_unit, drawn)
    ax.set_xlim(*_span([d[:, 0] for d in drawn], right=0.12))  # room for the times
    ax.set_ylim(*_span([d[:, 1] for d in drawn]))
    if equal_aspect:
        ax.set_aspect("equal", adjustable="box")  # keeps the limits: shrinks the box
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title(f"Mean path, {s} ellipses" + (f" ({mc.n_paths} paths)" if mc is not None else ""))
    ax.legend(fontsize=7, loc="best")
    return fig, ax


def _plane_paths(ax, mc, rows, off, n_paths: int, drawn: list) -> None:
    """`n_paths` saved paths in the plane of `rows`, and the mean of all the saved ones."""
    ys = np.asarray(mc.paths.x) @ rows.T + off
    shown = min(n_paths, ys.shape[0])
    for i in range(shown):
        label = f"{shown} of the saved paths" if i == 0 else None
        ax.plot(ys[i, :, 0], ys[i, :, 1], color="tan", lw=0.6, alpha=0.7, label=label)
        drawn.append(ys[i])
    mean = ys.mean(axis=0)
    label = f"mean of the {ys.shape[0]} saved paths (of {mc.n_paths})"
    ax.plot(mean[:, 0], mean[:, 1], color="tab:orange", lw=1.6, label=label)
    drawn.append(mean)


def _waypoint_ellipses(ax, k: int, mom, mc, rows, off, sigma: float, at: str, drawn) -> None:
    """Waypoint `k`'s exact ellipse (dotted), the run's (dashed), and its time."""
    s = f"{sigma:g}-sigma"
    cov = rows @ np.asarray(mom.cov[k]) @ rows.T
    pts = _ellipse_points(np.asarray(mom.mean[k]) @ rows.T + off, cov, sigma)
    ax.plot(pts[0], pts[1], ":", color="k", lw=1.5, label=f"exact {s} ellipse" if k == 1 else None)
    drawn.append(pts.T)
    if mc is not None:
        cov = rows @ np.asarray(mc.cov[k]) @ rows.T
        mpts = _ellipse_points(np.asarray(mc.mean[k]) @ rows.T + off, cov, sigma)
        label = f"{s} ellipse, all {mc.n_paths} MC paths" if k == 1 else None
        ax.plot(mpts[0], mpts[1], "--", color="tab:blue", lw=1.2, label=label)
        drawn.append(mpts.T)
        pts = np.hstack([pts, mpts])
    kw = {"xytext": (4, 0), "textcoords": "offset points", "fontsize": 8, "va": "center"}
    ax.annotate(at, (pts[0].max(), pts[1].mean()), **kw)


def _draw_plane_targets(ax, problem, rows, off, labels, unit, drawn) -> None:
    """Each waypoint's target in the plane: a star, or a dotted line (not in the limits)."""
    for stage in problem.stages:
        target = _plane_target(stage, rows, off)
        at = _at(float(stage.t1), unit)
        if target is None:
            continue
        kind, value = target
        if kind == "point":
            ax.plot(
                *value,
                "*",
                color="tab:red",
                ms=12,
                label=f"target at {at} ({value[0]:.3g}, {value[1]:.3g})",
            )
            drawn.append(np.asarray(value)[None])
            continue
        a, b, v = value
        foot = v * np.array([a, b]) / (a * a + b * b)  # the line's point nearest the origin
        text = f"{_combination((a, b), [_short(x) for x in labels])} = {v:.3g}"
        ax.axline(
            foot,
            foot + np.array([-b, a]),
            ls=":",
            color="tab:purple",
            lw=1.2,
            label=f"target at {at}: {text}",
        )


def _fit_y(ax, lines, bands, sigma: float) -> None:
    """y-limits holding every line and marker; the bands too, unless they dwarf them.

    A band (a spread, not data) wider than ten times the lines' extent would flatten
    them (heavy tails); then it is cut at the panel's edge and a note says so.
    """
    lo, hi = _span(lines)
    blo, bhi = _span(lines + bands)
    if bands and (bhi - blo) > 10 * (hi - lo):
        width = hi - lo
        ax.set_ylim(lo - 0.25 * width, hi + 0.25 * width)
        ax.text(
            0.99,
            0.02,
            f"the +- {sigma:g} bands reach [{blo:.3g}, {bhi:.3g}]: cut at the panel's edge",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=6.5,
            color="0.3",
        )
    else:
        ax.set_ylim(blo, bhi)


def _saved_band(ax, t, ys, sigma, mc_band, color) -> list:
    """A saved paths' band: their spread (`"spread"`) or their mean's standard error."""
    k = ys.shape[0]
    if mc_band is None or k < 2:
        return []
    half = sigma * ys.std(axis=0, ddof=1)
    label = f"saved paths: mean +- {sigma:g} std"
    if mc_band == "stderr":
        half = half / np.sqrt(k)
        label = f"+- {sigma:g} standard errors ({k} saved paths)"
    mean = ys.mean(axis=0)
    ax.fill_between(t, mean - half, mean + half, color=color, alpha=0.25, lw=0, label=label)
    return [mean - half, mean + half]


def _waypoint_lines(ax, times) -> None:
    for i, t in enumerate(times[1:]):
        label = "waypoint times" if i == 0 else None
        ax.axvline(float(t), color="0.8", lw=0.8, zorder=0, label=label)


def _draw_saved(ax, t, ys, n_paths, mc) -> None:
    shown = min(n_paths, ys.shape[0])
    for i in range(shown):
        label = f"{shown} of the saved paths" if i == 0 else None
        ax.plot(t, ys[i], color="tan", lw=0.5, alpha=0.7, label=label)
    label = f"mean of the {ys.shape[0]} saved paths (of {mc.n_paths})"
    ax.plot(t, ys.mean(axis=0), color="tab:orange", lw=1.2, label=label)


def _waypoint_estimates(ax, mc, row, off, sigma) -> list:
    """All the run's paths at the waypoints, with error bars where the SE is known."""
    times = np.asarray(mc.times)[1:]
    mean = np.asarray(mc.mean)[1:] @ row + off
    unit = np.flatnonzero(row)
    if len(unit) == 1 and row[unit[0]] == 1:  # a state: the run's own standard errors
        se = np.asarray(mc.mean_stderr)[1:, unit[0]]
    elif not mc.antithetic:  # the sample variance of the output, over independent paths
        se = np.sqrt(
            np.clip(np.einsum("i,kij,j->k", row, np.asarray(mc.cov)[1:], row), 0, None) / mc.n_paths
        )
    else:
        se = np.zeros_like(mean)
    label = f"all {mc.n_paths} paths at t_k, +- {sigma:g} SE"
    ax.errorbar(
        times, mean, yerr=sigma * se, fmt="s", ms=4, color="tab:purple", capsize=3, label=label
    )
    return [mean - sigma * se, mean + sigma * se]


def _output_panel(ax, src, mom, mc, row, off, sigma, exact_band, mc_band, n_paths) -> None:
    ts = np.asarray(mom.ts)
    mean = np.asarray(mom.ts_mean) @ row + off
    std = np.sqrt(np.clip(np.einsum("i,tij,j->t", row, np.asarray(mom.ts_cov), row), 0, None))
    lines, bands = [mean], []
    _waypoint_lines(ax, np.asarray(src.problem.times))
    if exact_band:
        label = f"exact mean +- {sigma:g} std"
        ax.fill_between(ts, mean - sigma * std, mean + sigma * std, color="0.8", lw=0, label=label)
        bands += [mean - sigma * std, mean + sigma * std]
    saved = None if mc is None else mc.paths
    if saved is not None:
        t, ys = np.asarray(saved.t), np.asarray(saved.x) @ row + off
        bands += _saved_band(ax, t, ys, sigma, mc_band, "tab:orange")
        _draw_saved(ax, t, ys, n_paths, mc)
        lines += [ys[: min(n_paths, len(ys))], ys.mean(axis=0)]
    ax.plot(ts, mean, "--", color="k", lw=1, label="exact mean")
    if mc is not None:
        lines += _waypoint_estimates(ax, mc, row, off, sigma)
    targets = [(float(s.t1), _target(s, row, off)) for s in src.problem.stages]
    targets = [(t, v) for t, v in targets if v is not None]
    if targets:
        ax.plot(*zip(*targets, strict=True), "o", color="tab:red", ms=6, label="targets", zorder=3)
        lines.append(np.array([v for _, v in targets]))
    _fit_y(ax, lines, bands, sigma)


def _control_panel(ax, src, mc, j, sigma, mc_band, n_paths) -> None:
    saved = mc.paths
    t = np.asarray(saved.t)[:-1]  # the control applied on each step
    ys = np.asarray(saved.u)[:, :, j] + src.control_offset[j]
    _waypoint_lines(ax, np.asarray(src.problem.times))
    bands = _saved_band(ax, t, ys, sigma, mc_band, "tab:orange")
    _draw_saved(ax, t, ys, n_paths, mc)
    _fit_y(ax, [ys[: min(n_paths, len(ys))], ys.mean(axis=0)], bands, sigma)


def time_plot(
    plan,
    mom,
    mc=None,
    *,
    outputs=None,
    controls=None,
    sigma: float = 2.0,
    exact_band: bool = True,
    mc_band: str | None = "spread",
    n_paths: int = 5,
    state_names=None,
    control_names=None,
    output_names=None,
    axes=None,
):
    """Outputs (or states) and controls against time, with bands, waypoints and targets.

    One panel per output: the exact mean on the moments' grid with its exact
    $\\pm$ `sigma` standard-deviation band, the waypoint times, the targets the
    constraints set (where they fix that output) and, with a Monte Carlo run, the
    run's estimates at the waypoints ($\\pm$ `sigma` standard errors) and, from its
    saved paths, `n_paths` of them, their mean and a band. One panel per control, from
    the saved paths only (the exact moments hold no moments of the control). The
    limits hold every line and marker; a band wider than ten times them is cut at the
    panel's edge, with a note.

    **Arguments:**

    - `plan`, `mom`, `mc`, `state_names`, `output_names`: as for
      [`stochplan_jax.plot.mean_path_plot`][].
    - `outputs`: state indices, or a `(q, n)` matrix whose rows are outputs (default:
      every state).
    - `controls`: control indices (default: every control when `mc` has saved paths,
      none otherwise); they need `mc` with saved paths.
    - `sigma`: the bands' half-width, in standard deviations or standard errors.
    - `exact_band`: draw the exact band.
    - `mc_band`: the saved paths' band: `"spread"` ($\\pm$ `sigma` sample standard
      deviations: the spread, against the exact band), `"stderr"` ($\\pm$ `sigma`
      standard errors of their mean: the precision of the estimate) or None.
    - `n_paths`: how many saved paths to draw in each panel.
    - `control_names`: a name per control (default: the example's labels, or `u1`,
      ...), such as a problem file's `control_names`.
    - `axes`: matplotlib `Axes` to draw in, one per output then one per control
      (default: a new figure, one panel per row).

    **Returns:**

    `(fig, axes)`: the matplotlib `Figure` and the list of `Axes`, outputs first.
    """
    src = _source(plan, state_names, control_names)
    problem = src.problem
    n, m = problem.n, problem.stages[0].m
    rows, labels = _rows(range(n) if outputs is None else outputs, n, src.state_names, output_names)
    sigma, n_paths = _positive(sigma, "sigma"), _count(n_paths, "n_paths")
    if mc_band not in ("spread", "stderr", None):
        raise ValueError(f"`mc_band` must be 'spread', 'stderr' or None; got {mc_band!r}.")
    saved = None if mc is None else getattr(mc, "paths", None)
    if controls is None:
        controls = range(m) if saved is not None else ()
    ctrl = _indices(controls, m, "controls", "control")
    _check_results(problem, mom, mc)
    if ctrl and saved is None:
        got = "mc=None" if mc is None else "a run without saved paths"
        raise ValueError(
            "`controls` are drawn from saved Monte Carlo paths (the exact moments hold no "
            f"moments of the control): pass `mc` from `monte_carlo(..., save_paths=k)`; got {got}."
        )
    count = len(rows) + len(ctrl)
    if count == 0:
        raise ValueError("`outputs` and `controls` are both empty: there is nothing to draw.")
    fig, axes = _axes_list(axes, count)
    off = rows @ src.state_offset
    for ax, row, o, label in zip(axes, rows, off, labels, strict=False):
        _output_panel(ax, src, mom, mc, row, o, sigma, exact_band, mc_band, n_paths)
        ax.set_ylabel(label)
    for ax, j in zip(axes[len(rows) :], ctrl, strict=True):
        _control_panel(ax, src, mc, j, sigma, mc_band, n_paths)
        ax.set_ylabel(src.control_names[j])
    t0, t1 = float(problem.t0), float(problem.stages[-1].t1)
    for i, ax in enumerate(axes):
        ax.set_xlim(t0 - 0.02 * (t1 - t0), t1 + 0.02 * (t1 - t0))
        if i in (0, len(rows)):  # one legend per kind of panel
            ax.legend(fontsize=6.5, loc="best")
    axes[-1].set_xlabel(_time_label(src.time_unit))
    return fig, axes


def _axes_list(axes, count: int):
    if axes is None:
        fig, grid = _pyplot().subplots(
            count, 1, figsize=(7, 1.2 + 1.9 * count), sharex=True, squeeze=False
        )
        return fig, list(grid[:, 0])
    axes = list(np.ravel(np.asarray(axes, dtype=object)))
    if len(axes) != count:
        raise ValueError(
            f"`axes` must be {count} matplotlib Axes (one per output, then one per "
            f"control); got {len(axes)}."
        )
    return axes[0].figure, axes


def overview_figure(
    plan, mom, mc=None, *, plane=(0, 1), sigma: float = 2.0, state_names=None, control_names=None
):
    """The general figure of a plan: its mean path in a plane, its states and controls.

    On the left, [`stochplan_jax.plot.mean_path_plot`][] in the plane of two states (for
    a problem with two states or more); on the right, [`stochplan_jax.plot.time_plot`][]
    of every state and, when `mc` has saved paths, every control.
    [`stochplan_jax.plot.figure`][] draws it for a problem that is not a worked example.

    **Arguments:**

    - `plan`, `mom`, `mc`, `sigma`, `state_names`: as for
      [`stochplan_jax.plot.mean_path_plot`][].
    - `plane`: the two state indices of the left panel.
    - `control_names`: as for [`stochplan_jax.plot.time_plot`][].

    **Returns:**

    The matplotlib `Figure`.
    """
    src = _source(plan, state_names, control_names)
    n, m = src.problem.n, src.problem.stages[0].m
    if n >= 2:
        _rows(plane, n, src.state_names, None, "plane")  # checked: its name in the error
    panels = n + (m if mc is not None and mc.paths is not None else 0)
    plt = _pyplot()
    fig = plt.figure(figsize=(13 if n >= 2 else 7, max(5.5, 1.2 + 1.6 * panels)))
    grid = fig.add_gridspec(panels, 2 if n >= 2 else 1, width_ratios=[1.15, 1] if n >= 2 else None)
    names = {"state_names": state_names, "control_names": control_names}
    column = 1 if n >= 2 else 0
    first = fig.add_subplot(grid[0, column])
    axes = [first] + [fig.add_subplot(grid[i, column], sharex=first) for i in range(1, panels)]
    time_plot(plan, mom, mc, sigma=sigma, axes=axes, **names)
    if n >= 2:
        ax = fig.add_subplot(grid[:, 0])
        mean_path_plot(plan, mom, mc, outputs=plane, sigma=sigma, ax=ax, **names)
    fig.tight_layout()
    return fig


def robot_figure(example, mom, mc, path: int = 0):
    """The paper's Figure 2 layout for the mobile robot.

    **Arguments:**

    - `example`: the robot's [`stochplan_jax.examples.Example`][]
      (`examples.example("robot")`), for its problem and corridor.
    - `mom`: its exact [`stochplan_jax.Moments`][] on a time grid (`ts=...`).
    - `mc`: a [`stochplan_jax.MonteCarlo`][] run with `save_paths >= 1`.
    - `path`: which saved path to show as the realisation.

    **Returns:**

    A matplotlib `Figure` with four panels: the map (corridor, start, goal, switching
    line), one realised path, its controls, and
    [`stochplan_jax.plot.mean_path_plot`][] of the position with the corridor: the
    exact mean and 2-sigma ellipses against the Monte Carlo ones.
    """
    plt = _pyplot()
    problem = example.problem
    fig, axes = plt.subplots(2, 2, figsize=(10, 10.5))
    rows, unit = np.eye(problem.n)[[0, 2]], example.time_unit  # the plane (x, y)
    start = rows @ np.asarray(problem.x0)
    saved = mc.paths
    x, u, t = np.asarray(saved.x[path]), np.asarray(saved.u[path]), np.asarray(saved.t)
    walls = [np.asarray(w) for w in example.walls]

    def draw_walls(ax):
        for i, wall in enumerate(walls):
            label = "walls (drawn only: not constraints of the planner)" if i == 0 else None
            ax.plot(wall[:, 0], wall[:, 1], color="0.3", lw=2, label=label)

    def draw_map(ax, path_xy=None):
        draw_walls(ax)
        drawn = [start[None], *walls] + ([] if path_xy is None else [path_xy])
        # the switching line (stage 1) and the goal (stage 2), read from the constraints
        _draw_plane_targets(ax, problem, rows, np.zeros(2), ("x", "y"), unit, drawn)
        ax.plot(*start, "o", color="tab:green", ms=8, label=f"start ({start[0]:g}, {start[1]:g})")
        ax.set_xlim(*_span([d[:, 0] for d in drawn]))
        ax.set_ylim(*_span([d[:, 1] for d in drawn]))
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(example.state_labels[0])
        ax.set_ylabel(example.state_labels[2])

    # the legends go below the maps, where they hide neither the goal nor an ellipse
    below = {"loc": "upper center", "bbox_to_anchor": (0.5, -0.13), "ncol": 2, "fontsize": 7}
    ax = axes[0, 0]
    draw_map(ax)
    ax.set_title("Map: corridor, start and goal")
    ax.legend(**below)

    ax = axes[0, 1]
    draw_map(ax, x @ rows.T)
    ax.plot(x[:, 0], x[:, 2], color="tab:blue", lw=1.2, label="one realised path")
    t1 = float(problem.stages[0].t1)
    i1 = int(np.argmin(np.abs(t - t1)))
    ax.plot(x[i1, 0], x[i1, 2], "s", color="tab:blue", ms=6, label=f"position at {_at(t1, unit)}")
    ax.set_title("One realisation of the optimal path")
    ax.legend(**below)

    ax = axes[1, 0]
    for j, ls in zip(range(u.shape[1]), ("-", "--", ":", "-."), strict=False):
        ax.plot(t[:-1], u[:, j], ls, color="k", lw=1, label=example.control_labels[j])
    for tk in np.asarray(problem.times)[1:-1]:
        ax.axvline(float(tk), color="0.6", lw=0.8, label=f"waypoint {_at(float(tk), unit)}")
    ax.set_xlabel(_time_label(unit))
    ax.set_ylabel("control (m/s^2)")
    ax.set_title("Controls of that realisation")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    mean_path_plot(example, mom, mc, outputs=(0, 2), along=4, n_paths=0, ax=ax)
    draw_walls(ax)
    # the walls too (decoration: drawn after the general plot, which fits its own data)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    wx, wy = _span([w[:, 0] for w in walls]), _span([w[:, 1] for w in walls])
    ax.set_xlim(min(x0, wx[0]), max(x1, wx[1]))
    ax.set_ylim(min(y0, wy[0]), max(y1, wy[1]))
    ax.set_aspect("equal", adjustable="box")
    ax.legend(**below)
    fig.tight_layout()
    return fig


def _monte_carlo_points(
    ax, x, y, se, label: str, *, ms: float, capsize: float = 3, x_se=None
) -> None:
    """Draw Monte Carlo estimates as orange squares with bars of two standard errors.

    **Arguments:**

    - `ax`: the matplotlib axes.
    - `x`, `y`: the points.
    - `se`: the standard errors of `y`; `x_se`: those of `x` (None: no horizontal bars).
    - `label`: the legend's text, to which `", +- 2 SE"` is added.
    - `ms`, `capsize`: the size of the markers and of the bars' caps.

    **Returns:**

    None: the points are drawn on `ax`.
    """
    ax.errorbar(
        x,
        y,
        xerr=None if x_se is None else 2 * x_se,
        yerr=2 * se,
        fmt="s",
        ms=ms,
        color="tab:orange",
        capsize=capsize,
        label=f"{label}, +- 2 SE",
    )


def _plane_gates(problem, rows) -> list:
    """The chance constraints that are balls in the plane of `rows`: `(k, label, bound)`
    each, with `label` its place `"stages[k].bounds[j]"` (its Monte Carlo key)."""
    from ._bounds import ChanceConstraint

    out = []
    for k, stage in enumerate(problem.stages):
        for j, bound in enumerate(stage.bounds):
            C = np.asarray(bound.C)
            if isinstance(bound, ChanceConstraint) and C.shape == rows.shape:
                if np.allclose(C, rows) and bound.bound != "cantelli":
                    out.append((k, f"stages[{k}].bounds[{j}]", bound))
    return out


def gates_figure(example, mom, mc, path: int = 0):
    """The robot through its gates: the chance constraints at the waypoints.

    **Arguments:**

    - `example`: the gates' [`stochplan_jax.examples.Example`][]
      (`examples.example("gates")`), for its problem, its chance constraints and its
      corridor.
    - `mom`: its exact [`stochplan_jax.Moments`][] on a time grid (`ts=...`).
    - `mc`: its [`stochplan_jax.MonteCarlo`][] run with `save_paths >= 1`; its
      functionals hold each chance constraint's event (`monte_carlo` adds them).
    - `path`: unused (every saved path is drawn at the gates).

    **Returns:**

    A matplotlib `Figure` with two panels: (a) the position plane, the
    [`stochplan_jax.plot.mean_path_plot`][] of the plan with saved sample paths, the
    corridor, each gate as a circle of its radius about its centre, and the saved paths'
    positions at each gate's time; (b) per gate, the promised probability against the
    Monte Carlo probability of passing within the radius, with 2-standard-error bars.
    """
    plt = _pyplot()
    problem = example.problem
    rows, unit = np.eye(problem.n)[[0, 2]], example.time_unit
    gates = _plane_gates(problem, rows)
    if not gates:
        raise ValueError(
            "`example` has no chance constraint on the position (x, y): no gate to draw."
        )
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 6.4), width_ratios=(1.25, 1))
    mean_path_plot(example, mom, mc, outputs=(0, 2), along=2, n_paths=20, ax=ax)
    walls = [np.asarray(w) for w in example.walls]
    drawn = [np.column_stack([ax.get_xlim(), ax.get_ylim()])]
    for i, wall in enumerate(walls):
        label = "walls (drawn only: not constraints of the planner)" if i == 0 else None
        ax.plot(wall[:, 0], wall[:, 1], color="0.3", lw=2, label=label)
        drawn.append(wall)
    angle = np.linspace(0.0, 2 * np.pi, 241)
    t = np.asarray(mc.paths.t)
    ys = np.asarray(mc.paths.x) @ rows.T
    colours = ("tab:green", "tab:cyan", "tab:olive", "tab:pink")
    times = np.asarray(problem.times)
    for g, (k, _, bound) in enumerate(gates):
        c, r = np.asarray(bound.beta, dtype=float), float(bound.radius)
        p, colour = float(bound.probability), colours[g % len(colours)]
        circle = np.column_stack([c[0] + r * np.cos(angle), c[1] + r * np.sin(angle)])
        at = _at(float(times[k + 1]), unit)
        ax.plot(
            circle[:, 0],
            circle[:, 1],
            color=colour,
            lw=2.2,
            label=f"gate at {at}: radius {r:g} about ({c[0]:g}, {c[1]:g}), P >= {p:g}",
        )
        i = int(np.argmin(np.abs(t - float(times[k + 1]))))
        ax.plot(
            ys[:, i, 0],
            ys[:, i, 1],
            ".",
            color=colour,
            ms=3,
            alpha=0.8,
            label=f"the {ys.shape[0]} saved paths at {at}",
        )
        drawn += [circle, ys[:, i]]
    ax.set_xlim(*_span([d[:, 0] for d in drawn], margin=0.02))
    ax.set_ylim(*_span([d[:, 1] for d in drawn], margin=0.02))
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"(a) Mean path and the gates ({mc.n_paths} paths)")
    ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)

    xs = np.arange(len(gates))
    est = np.array([float(mc.functionals[label][0]) for _, label, _ in gates])
    se = np.array([float(mc.functionals[label][1]) for _, label, _ in gates])
    promised = np.array([float(b.probability) for _, _, b in gates])
    _monte_carlo_points(bx, xs, est, se, f"Monte Carlo, {mc.n_paths} paths", ms=6, capsize=4)
    bx.plot(
        xs,
        promised,
        "_",
        ms=40,
        mew=2.5,
        color="tab:red",
        label="promised (Markov: for any distribution)",
    )
    bx.set_xticks(
        xs, [f"gate {g + 1}\n{_at(float(times[k + 1]), unit)}" for g, (k, _, _) in enumerate(gates)]
    )
    bx.set_xlim(-0.6, len(gates) - 0.4)
    low = float(min(promised.min(), (est - 3 * se).min()))
    bx.set_ylim(max(0.0, low - 0.05), 1.0 + 0.25 * (1.0 - low))  # room for the legend
    bx.axhline(1.0, color="0.7", lw=0.8)
    bx.set_ylabel("P(|(x, y)(t_k) - c_k| < r_k)")
    bx.set_title("(b) Each gate's probability: promised and by Monte Carlo")
    bx.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return fig


def _where(ts, mask) -> str:
    """The times where `mask` holds, as runs of neighbours: `t = 20`, `t in [18, 30]`.

    A run whose ends print alike at three digits is one time (`t = 29.7`), never a
    degenerate interval `[29.7, 29.7]`.
    """
    idx = np.flatnonzero(mask)
    if not idx.size:
        return "nowhere"
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    parts = []
    for run in runs[:3]:
        a, b = f"{ts[run[0]]:.3g}", f"{ts[run[-1]]:.3g}"
        parts.append(f"t = {a}" if a == b else f"t in [{a}, {b}]")
    return ", ".join(parts) + (f" and {len(runs) - 3} more" if len(runs) > 3 else "")


def _readable(ax, keep, t, m, half) -> str:
    """Limit a panel's y-range to `keep` (+ margin) where the band `m +- half` dwarfs it.

    A few extreme saved paths of the investment (Y is near log-normal) can throw the
    mean of the saved paths and its band far out for a while; they are then cut at the
    panel's edge, instead of flattening the exact mean, the targets and the run's
    estimates at the waypoints.

    **Returns:**

    A note saying where the band leaves the panel and how far it goes ("" if it stays).
    """
    lo, hi = _span(keep, margin=0.1)
    full_lo, full_hi = _span([*keep, m - half, m + half], margin=0.1)
    if full_hi - full_lo <= 1.5 * (hi - lo):  # readable as it is
        return ""
    ax.set_ylim(lo, hi)
    far = (m + half > hi) | (m - half < lo)
    return (
        f"the saved paths' mean and band leave the panel at\n{_where(t, far)} "
        f"(they reach [{(m - half)[far].min():.3g}, {(m + half)[far].max():.3g}]:\n"
        "a few extreme paths)"
    )


def investment_figure(example, mom, mc, path: int = 0):
    """The paper's Figure 1 layout for the home investment.

    **Arguments:**

    - `example`: the investment's [`stochplan_jax.examples.Example`][]
      (`examples.example("investment")`).
    - `mom`: its exact [`stochplan_jax.Moments`][] on a time grid (`ts=...`).
    - `mc`: a [`stochplan_jax.MonteCarlo`][] run with `save_paths >= 2`.
    - `path`: which saved path to show as the realisation.

    **Returns:**

    A matplotlib `Figure`: one realised $Y = V - P$; the Monte Carlo estimate of
    $E\\{Y(t)\\}$ ([`stochplan_jax.plot.time_plot`][] of the output $Y$: the mean of the
    saved paths with a 2-standard-error band, the run's estimates at the waypoints)
    against the exact mean and the targets, its y-range limited to those where a few
    extreme paths would flatten them (a note says where and how far the band goes); the
    controls $u_1$ (solid) and $u_2$ (dashed); and $P$ (solid) and $V$ (dashed).
    """
    plt = _pyplot()
    problem = example.problem
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    saved = mc.paths
    t = np.asarray(saved.t)
    xs = np.asarray(saved.x)
    Y = xs[:, :, 1] - xs[:, :, 0]
    scale = 1e3
    ax = axes[0, 0]
    ax.plot(t, Y[path] / scale, color="tab:blue", lw=1)
    ax.set_title("One realisation of the cash value Y = V - P")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("Y (thousands)")

    ax = axes[0, 1]
    k = Y.shape[0]
    # the general plot of the output Y = V - P (in thousands): the saved paths' mean with
    # its standard-error band, the exact mean, the run's estimates at t_k, the targets
    rows = np.array([[-1.0, 1.0]]) / scale
    time_plot(
        example,
        mom,
        mc,
        outputs=rows,
        controls=(),
        exact_band=False,
        mc_band="stderr",
        n_paths=0,
        output_names=["E{Y} (thousands)"],
        axes=[ax],
    )
    ax.set_title(f"Estimate of E{{Y(t)}} ({mc.n_paths} paths, {k} saved)")
    ax.legend(fontsize=7, loc="upper left")
    ts = np.asarray(mom.ts)
    ey = (np.asarray(mom.ts_mean) @ rows.T)[:, 0]
    m, se = Y.mean(axis=0) / scale, Y.std(axis=0, ddof=1) / np.sqrt(k) / scale
    times = np.asarray(problem.times)[1:]
    est = np.array([float(mc.output_mean[j][0]) for j in range(len(times))]) / scale
    est_se = np.array([float(mc.output_mean_stderr[j][0]) for j in range(len(times))]) / scale
    targets = np.array([float(st.constraint.alpha[0]) for st in problem.stages]) / scale
    notes = [_readable(ax, [ey, targets, est - 2 * est_se, est + 2 * est_se], t, m, 2 * se)]
    # where the exact mean leaves the band, say where and why on the figure, on the exact
    # grid (a coarse grid's interpolation would miss the curvature); a 2-SE band misses
    # about 5% of the times by chance, so only a larger share is worth a note
    gap = np.abs(ey - np.interp(ts, t, m)) - 2 * np.interp(ts, t, se)
    outside = gap > 1e-3 * np.abs(ey).max()  # not the Euler bias of the first steps
    if outside.mean() > 0.1:
        notes.append(
            f"the exact mean is outside the band on {outside.sum()} of {len(ts)} grid "
            f"times\n({_where(ts, outside)}): Y is heavy-tailed (near\nlog-normal), "
            f"so the {k} saved paths' sample std and SE\nunderestimate the spread"
        )
    if any(notes):
        ax.text(
            0.02,
            0.64,
            "\n".join(n for n in notes if n),
            transform=ax.transAxes,
            ha="left",
            va="top",
            fontsize=6.5,
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0},
        )

    ax = axes[1, 0]
    u = np.asarray(saved.u[path])
    ax.plot(t[:-1], u[:, 0] / scale, "-", color="k", lw=1, label="u1 (amortisation)")
    ax.plot(t[:-1], u[:, 1] / scale, "--", color="k", lw=1, label="u2 (investment)")
    ax.set_title("Controls of that realisation")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("rate (thousands per year)")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    ax.plot(t, xs[path, :, 0] / scale, "-", color="k", lw=1, label="P (principal)")
    ax.plot(t, xs[path, :, 1] / scale, "--", color="k", lw=1, label="V (home value)")
    ax.axhline(0.0, color="0.6", lw=0.8)
    if xs[path].min() < 0:
        ax.text(
            0.02,
            0.03,
            "P < 0 or V < 0: the model is linear and has no\npositivity constraint "
            "(P < 0 is a prepayment, V < 0\nhas no physical meaning)",
            transform=ax.transAxes,
            fontsize=7,
            va="bottom",
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0},
        )
    ax.set_title("P and V of that realisation")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("value (thousands)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def chemostat_figure(example, mom, mc, path: int = 0):
    """The investment-style layout for the chemostat, in physical units.

    **Arguments:**

    - `example`: the chemostat's [`stochplan_jax.examples.Example`][]
      (`examples.example("chemostat")`), for its operating point.
    - `mom`: its exact [`stochplan_jax.Moments`][] on a time grid (`ts=...`).
    - `mc`: a [`stochplan_jax.MonteCarlo`][] run with `save_paths >= 2`.
    - `path`: which saved path to show as the realisation.

    **Returns:**

    A matplotlib `Figure`: one realised biomass and substrate; the Monte Carlo estimate
    of $E\\{X(t)\\}$ (mean of the saved paths with a 2-standard-error band) against the
    exact mean, its exact $\\pm 2\\sigma$ band and the targets; that realisation's
    dilution rate; and the substrate's mean and spread, exact and Monte Carlo (the last
    two of [`stochplan_jax.plot.time_plot`][], in physical units).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    saved = mc.paths
    t = np.asarray(saved.t)
    xs = np.asarray(saved.x) + np.asarray(example.state_offset)
    unit = example.time_unit
    X_label, S_label = example.state_labels[:2]

    ax = axes[0, 0]
    ax.plot(t, xs[path, :, 0], color="tab:green", lw=1, label=X_label)
    ax.plot(t, xs[path, :, 1], color="tab:brown", lw=1, label=S_label)
    ax.set_title("One realisation")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel("concentration (g/L)")
    ax.legend(fontsize=8)

    ax = axes[0, 1]
    k = xs.shape[0]
    # the general plot of the biomass: exact mean and band, the saved paths' mean with its
    # standard-error band, the run's estimates at t_k, the targets
    time_plot(example, mom, mc, outputs=(0,), controls=(), mc_band="stderr", n_paths=0, axes=[ax])
    ax.set_title(f"Estimate of the expected biomass E{{X(t)}} ({mc.n_paths} paths)", fontsize=10)
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo - 0.25 * (hi - lo), hi)  # room below for the legend, right of the dip
    ax.legend(loc="lower right", fontsize=6.5)

    ax = axes[1, 0]
    # D - D* on a symmetric log scale: the small feedback corrections and the large
    # moves near the waypoint are both visible (a linear axis flattens the former)
    dev = np.asarray(saved.u[path])[:, 0]
    mean_dev = np.asarray(saved.u).mean(axis=0)[:, 0]
    small = 1e-3 * float(np.abs(np.concatenate([dev, mean_dev])).max()) or 1e-6
    ax.plot(t[:-1], dev, color="k", lw=0.8, label="that realisation")
    ax.plot(t[:-1], mean_dev, color="tab:orange", lw=1, label=f"mean of the {k} saved paths")
    ax.axhline(0.0, color="0.6", lw=0.8, label=f"steady state D* = {example.control_offset[0]:g}")
    ax.set_yscale("symlog", linthresh=small)
    ax.set_title("Control: the dilution rate, D - D* (symmetric log scale)")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel("D - D* (1/h)")
    ax.legend(fontsize=8, loc="upper left")

    ax = axes[1, 1]
    # the general plot of the substrate: exact band against the saved paths' spread
    time_plot(example, mom, mc, outputs=(1,), controls=(), n_paths=0, axes=[ax])
    ax.set_title("Substrate: mean and spread (unconstrained)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _path_spread(mc, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(t, mean, std)` of state `j` over a run's saved paths."""
    t, x = np.asarray(mc.paths.t), np.asarray(mc.paths.x)[:, :, j]
    return t, x.mean(axis=0), x.std(axis=0, ddof=1)


def _nominal_curve(plan, j: int) -> tuple[np.ndarray, np.ndarray]:
    """A nonlinear plan's nominal state `j` at its knots, every stage, `(t, x)`."""
    problem, nominal = plan.problem, plan.nominal
    t = [np.asarray(nominal.times(problem, k)) for k in range(len(problem.stages))]
    x = [np.asarray(nominal.xs[k])[:, j] for k in range(len(problem.stages))]
    return np.concatenate(t), np.concatenate(x)


# the nonlinear demos' plans: colour and legend name
_NONLINEAR_STYLE = {
    "linearised": ("tab:orange", "linearised plan (at the steady state)"),
    "nonlinear": ("tab:orange", "nonlinear plan (nominal on the waypoints)"),
    "corrected": ("tab:blue", "nonlinear plan, mean-corrected"),
}


def chemostat_nonlinear_figure(example, result):
    """The chemostat's linearised and mean-corrected nonlinear plans on the nonlinear
    Monod model.

    **Arguments:**

    - `example`: the chemostat's [`stochplan_jax.examples.Example`][], for its labels.
    - `result`: the [`stochplan_jax.demo.NonlinearDemo`][] of
      [`stochplan_jax.demo.nonlinear_chemostat`][] (its runs `"linearised"` and
      `"corrected"` with saved paths).

    **Returns:**

    A matplotlib `Figure`, the biomass $X$ and the substrate $S$ against time: for
    each plan the mean of its saved paths $\\pm 2$ standard deviations (their spread)
    and the mean of all its paths at each waypoint $\\pm 2$ standard errors; the
    corrected plan's nominal (noise-free, aimed at the shifted targets) and the
    targets of $E\\{X(t_k)\\}$.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    problem, unit = result.problem, example.time_unit
    for j, ax in enumerate(axes):
        drawn = []
        for label in ("linearised", "corrected"):
            color, name = _NONLINEAR_STYLE[label]
            mc = result.runs[label]
            t, mean, std = _path_spread(mc, j)
            count = mc.paths.x.shape[0]
            ax.fill_between(t, mean - 2 * std, mean + 2 * std, color=color, alpha=0.2, lw=0)
            ax.plot(
                t, mean, color=color, lw=1.3, label=f"{name}: {count} saved paths, mean +- 2 std"
            )
            times = np.asarray(mc.times)[1:]
            m, se = np.asarray(mc.mean)[1:, j], np.asarray(mc.mean_stderr)[1:, j]
            ax.errorbar(
                times,
                m,
                yerr=2 * se,
                fmt="o",
                ms=4,
                color=color,
                capsize=3,
                label=f"mean of all {mc.n_paths} paths at t_k, +- 2 SE",
            )
            drawn += [mean - 2 * std, mean + 2 * std]
        t, x = _nominal_curve(result.plans["corrected"], j)
        ax.plot(t, x, "--", color="k", lw=0.8, label="the corrected plan's nominal (no noise)")
        if j == 0:
            for k, stage in enumerate(problem.stages):
                ax.plot(
                    float(stage.t1),
                    float(stage.constraint.alpha[0]),
                    "x",
                    color="tab:red",
                    ms=10,
                    mew=2,
                    label="targets of E{X(t_k)}" if k == 0 else None,
                )
        _waypoint_lines(ax, np.asarray(_times(problem)))
        lo, hi = _span(drawn + [x], right=0.35 if j == 0 else 0.3)
        ax.set_ylim(lo, hi)
        ax.set_xlabel(_time_label(unit))
        ax.set_ylabel(example.state_labels[j])
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_title(
        "Biomass: the linearised plan overshoots the dip, the corrected plan meets it", fontsize=10
    )
    axes[1].set_title("Substrate (unconstrained)", fontsize=10)
    fig.suptitle(
        f"The nonlinear Monod chemostat: {result.n_paths} paths per plan, the same for both, "
        f"dt = {result.dt:g} {unit}",
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def _times(problem) -> list[float]:
    """$(t_0, t_1, \\ldots, t_N)$ of a problem, linear or nonlinear."""
    return [float(problem.t0), *(float(s.t1) for s in problem.stages)]


def unicycle_figure(example, result):
    """The unicycle's plan before and after the mean correction, on its nonlinear SDE.

    **Arguments:**

    - `example`: the unicycle's [`stochplan_jax.examples.Example`][], for its labels.
    - `result`: the [`stochplan_jax.demo.NonlinearDemo`][] of
      [`stochplan_jax.demo.nonlinear_unicycle`][] (its runs `"nonlinear"` and
      `"corrected"` with saved paths).

    **Returns:**

    A matplotlib `Figure` with three panels: the plane, with the corrected plan's
    saved paths, the mean of its saved paths, the nominal of the uncorrected plan (on
    the waypoints) and the waypoints; the controls against time (the nominal and the
    mean of the saved paths $\\pm 2$ standard deviations); and each waypoint's miss of
    the mean, $E\\{(p_x, p_y)(t_k)\\}$ - waypoint, before and after the correction, with
    bars of 2 standard errors (all paths).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    problem, unit = result.problem, example.time_unit
    corrected, before = result.runs["corrected"], result.runs["nonlinear"]
    waypoints = np.array([np.asarray(s.constraint.alpha) for s in problem.stages])

    ax = axes[0]
    x = np.asarray(corrected.paths.x)
    shown = min(x.shape[0], 50)
    for i in range(shown):
        ax.plot(
            x[i, :, 0], x[i, :, 1], color="0.75", lw=0.5, label="saved paths" if i == 0 else None
        )
    for label, run in (("nonlinear", before), ("corrected", corrected)):
        color, name = _NONLINEAR_STYLE[label]
        xs = np.asarray(run.paths.x)
        ax.plot(
            *xs.mean(axis=0)[:, :2].T,
            color=color,
            lw=1.3,
            label=f"{name}: mean of {xs.shape[0]} saved paths",
        )
    nominal = np.concatenate(
        [np.asarray(result.plans["nonlinear"].nominal.xs[k]) for k in range(len(problem.stages))]
    )
    ax.plot(nominal[:, 0], nominal[:, 1], "--", color="k", lw=0.9, label="nominal (no noise)")
    ax.plot(*waypoints.T, "x", color="tab:red", ms=10, mew=2, label="waypoints at t = 1, 2, 3 s")
    ax.plot(
        *np.asarray(problem.x0)[:2], "o", color="tab:green", ms=7, label="start, heading along x"
    )
    ax.set_xlim(*_span([x[:shown, :, 0].ravel(), waypoints[:, 0]]))
    ax.set_ylim(*_span([x[:shown, :, 1].ravel(), waypoints[:, 1]], right=0.3))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(example.state_labels[0])
    ax.set_ylabel(example.state_labels[1])
    ax.set_title(f"Paths of the corrected plan ({shown} of {corrected.n_paths} shown)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")

    ax = axes[1]
    u = np.asarray(corrected.paths.u)
    t = np.asarray(corrected.paths.t)[:-1]
    plan = result.plans["corrected"]
    for j, color in zip(range(u.shape[2]), ("tab:purple", "tab:cyan"), strict=True):
        mean, std = u[:, :, j].mean(axis=0), u[:, :, j].std(axis=0, ddof=1)
        ax.fill_between(t, mean - 2 * std, mean + 2 * std, color=color, alpha=0.2, lw=0)
        ax.plot(
            t,
            mean,
            color=color,
            lw=1.2,
            label=f"{example.control_labels[j]}: saved paths' mean +- 2 std",
        )
        for k in range(len(problem.stages)):
            ts = np.asarray(plan.nominal.times(problem, k))
            ax.plot(
                ts,
                np.asarray(plan.nominal.us[k])[:, j],
                "--",
                color=color,
                lw=0.9,
                label="its nominal" if k == 0 else None,
            )
    _waypoint_lines(ax, np.asarray(_times(problem)))
    ax.set_xlabel(_time_label(unit))
    ax.set_ylabel("control")
    ax.set_title("Controls of the corrected plan", fontsize=10)
    ax.legend(fontsize=7)

    ax = axes[2]
    ks = np.arange(1, len(problem.stages) + 1)
    for offset, (label, run) in zip(
        (-0.12, 0.12), (("nonlinear", before), ("corrected", corrected)), strict=True
    ):
        color, name = _NONLINEAR_STYLE[label]
        miss = np.array([np.asarray(r) for r in run.residuals])
        se = np.array([np.asarray(s) for s in run.output_mean_stderr])
        for i, marker in enumerate(("o", "s")):
            ax.errorbar(
                ks + offset + 0.06 * (2 * i - 1),
                miss[:, i],
                yerr=2 * se[:, i],
                fmt=marker,
                color=color,
                ms=5,
                capsize=3,
                label=f"{name}: {('p_x', 'p_y')[i]}",
            )
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xticks(ks, [f"t = {float(s.t1):g} {unit}" for s in problem.stages])
    ax.set_ylabel("miss of the mean, E{p(t_k)} - waypoint (m)")
    ax.set_title(
        f"Miss of the mean at each waypoint ({corrected.n_paths} paths, +- 2 SE)", fontsize=10
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _portfolio_market(problem) -> dict:
    """The market of a portfolio problem, read back from its last stage (`A`, `B`, `H`)."""
    stage = problem.stages[-1]
    r = float(np.asarray(stage.A)[0, 0])
    return {
        "r": r,
        "b": np.asarray(stage.B)[0] + r,
        "sigma": np.asarray(stage.H)[:, 0, :],
        "T": float(stage.t1),
        "x0": float(np.asarray(problem.x0)[0]),
    }


def _terminal_density(x, z: float, kappa: float, market: dict) -> np.ndarray:
    """The exact density of the efficient strategy's terminal wealth $x(T)$.

    $x(T) = \\gamma - e^{rT} D(T)$ with $D$ the geometric Brownian motion of
    [`stochplan_jax.examples.portfolio_hit_probability`][]: $\\log D(T)$ is normal with
    mean $\\log D_0 - \\frac32 \\kappa T$ and variance $\\kappa T$, where
    $\\gamma = (z - x_0 e^{(r - \\kappa)T}) / (1 - e^{-\\kappa T})$ bounds the wealth above
    and $D_0 = \\gamma e^{-rT} - x_0$.
    """
    r, T, x0 = market["r"], market["T"], market["x0"]
    gamma = (z - x0 * np.exp((r - kappa) * T)) / (-np.expm1(-kappa * T))
    gap = np.clip(gamma - np.asarray(x), 1e-300, None)  # e^{rT} D(T)
    mu = np.log(np.exp(r * T) * (gamma * np.exp(-r * T) - x0)) - 1.5 * kappa * T
    s2 = kappa * T
    pdf = np.exp(-((np.log(gap) - mu) ** 2) / (2 * s2)) / (gap * np.sqrt(2 * np.pi * s2))
    return np.where(np.asarray(x) < gamma, pdf, 0.0)


def _solver_points(ax, variance, z, color: str, label: str) -> None:
    """Draw the solver's plans in the frontier's plane, as open circles.

    **Arguments:**

    - `ax`: the matplotlib axes, standard deviation across and mean up.
    - `variance`: the plans' `plan.value`, their $\\mathrm{Var}\\,x(T)$.
    - `z`: their targets $E\\{x(T)\\}$.
    - `color`, `label`: the circles' colour and legend text.

    **Returns:**

    None: the circles are drawn on `ax`.
    """
    ax.plot(np.sqrt(variance), z, "o", color=color, ms=7, mfc="none", mew=1.5, label=label)


def portfolio_figure(example, mom, mc, frontier, path: int = 0, *, shortfall=None):
    """The efficient frontier, the two-waypoint frontier and the terminal wealth.

    **Arguments:**

    - `example`: the portfolio's [`stochplan_jax.examples.Example`][]
      (`examples.example("portfolio")`), whose target $z$ the histogram shows.
    - `mom`: its exact [`stochplan_jax.Moments`][] (unused: the closed form is the
      reference; the argument keeps the signature of the other figures).
    - `mc`: its [`stochplan_jax.MonteCarlo`][] run with saved paths.
    - `frontier`: the [`stochplan_jax.demo.Frontier`][] of
      [`stochplan_jax.demo.frontier`][].
    - `path`: unused (the histogram takes every saved path).

    **Returns:**

    A matplotlib `Figure` with three panels: (a) the efficient frontier, standard
    deviation of $x(T)$ against $E\\{x(T)\\} = z$: the closed form as a line, the solver's
    $\\sqrt{\\text{plan.value}}$ and the Monte Carlo estimates with 2-standard-error bars;
    (b) the stagewise frontier with the intermediate waypoint
    $E\\{x(T/2)\\} = \\sqrt{x_0 z}$ beside the single-target one (the solver against the
    composed closed form, and the best intermediate target); (c) the histogram of the
    saved paths' $x(T)$ against its exact density, and the Monte Carlo probability of
    reaching the discounted target by $T$ against its continuous-time value and Li and
    Zhou's lower bound 0.8072.
    """
    from . import examples

    plt = _pyplot()
    market = _portfolio_market(example.problem)
    r, T, x0 = market["r"], market["T"], market["x0"]
    z_target = float(np.asarray(example.problem.stages[-1].constraint.alpha)[0])
    riskless = x0 * np.exp(r * T)
    fig = plt.figure(figsize=(15, 5.6))
    grid = fig.add_gridspec(2, 3)
    ax, bx = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[:, 1])
    cx, dx = fig.add_subplot(grid[0, 2]), fig.add_subplot(grid[1, 2])
    f = frontier
    line = np.linspace(riskless, 1.04 * f.z.max() - 0.04 * riskless, 200)
    single = np.sqrt(examples.portfolio_frontier(line, **market)[0])
    mc_sd = np.sqrt(f.mc_var)
    sd_se = f.mc_var_se / (2 * mc_sd)  # the delta method: SE of the standard deviation

    # (a) the efficient frontier: closed form, solver, Monte Carlo
    ax.plot(single, line, color="k", lw=1.2, label="closed form (Zhou & Li 2000)")
    _solver_points(ax, f.value, f.z, "tab:blue", "solver: sqrt(plan.value)")
    label = f"Monte Carlo, {f.n_paths} paths each"
    _monte_carlo_points(ax, mc_sd, f.mc_mean, f.mc_mean_se, label, ms=3, x_se=sd_se)
    ax.plot(
        0.0, riskless, "D", color="tab:green", ms=6, label=f"riskless: x0 e^(rT) = {riskless:.4g}"
    )
    if shortfall is not None:
        sh, lv, eps = shortfall, shortfall.level, shortfall.epsilon
        ax.plot(
            np.sqrt(eps / (1 - eps)) * (line - lv),
            line,
            "--",
            color="tab:red",
            lw=1,
            label=f"Cantelli: P(x(T) <= {lv:g}) <= {eps:g} left of this line",
        )
        ax.plot(
            np.sqrt(sh.value),
            sh.z,
            "*",
            color="tab:red",
            ms=13,
            label=f"shortfall plan z = {sh.z:.4g}: P(x(T) <= {lv:g}) = {sh.mc:.4f} "
            f"+- {sh.mc_se:.4f} (MC)",
        )
    ax.set_xlabel("standard deviation of terminal wealth x(T)")
    ax.set_ylabel("expected terminal wealth E{x(T)} = z")
    ax.set_title(f"(a) Efficient frontier (3 stocks, T = {T:g} {example.time_unit})")
    ax.set_xlim(left=-0.02 * single.max())
    ax.legend(fontsize=8, loc="lower right")

    # (b) the frontier with an intermediate waypoint E x(T/2) = sqrt(x0 z)
    composed = examples.portfolio_frontier(line, **market, z_mid=np.sqrt(x0 * line))[0]
    best = examples.portfolio_frontier(
        line, **market, z_mid=examples.portfolio_best_mid(line, **market)
    )[0]
    bx.plot(single, line, color="k", lw=1.2, label="one target E{x(T)} = z (closed form)")
    bx.plot(
        np.sqrt(composed),
        line,
        color="tab:purple",
        lw=1.2,
        label="with E{x(T/2)} = sqrt(x0 z): composed closed form",
    )
    _solver_points(bx, f.mid_value, f.z, "tab:purple", "with E{x(T/2)} = sqrt(x0 z): solver")
    bx.plot(
        np.sqrt(best),
        line,
        "--",
        color="tab:red",
        lw=1,
        label="with the best E{x(T/2)} (closed form)",
    )
    bx.set_xlabel("standard deviation of terminal wealth x(T)")
    bx.set_ylabel("expected terminal wealth E{x(T)} = z")
    bx.set_title(f"(b) Two waypoints, t = {T / 2:g} and {T:g} (stagewise)")
    bx.set_xlim(left=-0.02 * np.sqrt(composed).max())
    bx.legend(fontsize=8, loc="lower right")

    # (c) the terminal wealth of the example's target, and the hitting probability
    xT = np.asarray(mc.paths.x)[:, -1, 0]
    gamma = (z_target - x0 * np.exp((r - f.kappa) * T)) / (-np.expm1(-f.kappa * T))
    # bins over the bulk: the left tail is long (an affine image of a log-normal); the
    # density stays normalised over all saved paths
    lo = float(np.quantile(xT, 0.005))
    edges = np.linspace(lo, max(gamma, float(xT.max())), 41)
    counts, _ = np.histogram(xT, edges)
    label = f"x(T), {xT.shape[0]} saved paths (of {mc.n_paths})"
    cx.stairs(
        counts / (xT.shape[0] * np.diff(edges)),
        edges,
        fill=True,
        color="tab:orange",
        alpha=0.6,
        label=label,
    )
    grid_x = np.linspace(lo, gamma, 400)
    density = _terminal_density(grid_x, z_target, f.kappa, market)
    cx.plot(grid_x, density, color="k", lw=1, label="exact density")
    cx.axvline(z_target, color="tab:blue", lw=1, label=f"target mean z = {z_target:g}")
    cx.axvline(gamma, color="0.4", ls=":", lw=1, label=f"upper bound gamma = {gamma:.4g}")
    cx.set_xlim(lo, gamma + 0.05 * (gamma - lo))
    cx.set_title(f"(c) Terminal wealth and the target (z = {z_target:g})", fontsize=10)
    cx.set_xlabel("terminal wealth x(T)")
    cx.set_ylabel("density")
    cx.legend(fontsize=7, loc="upper left")
    _monte_carlo_points(dx, f.z, f.hit, f.hit_se, f"Monte Carlo (dt = {f.dt:g})", ms=4)
    dx.axhline(f.hit_exact, color="k", lw=1, label=f"exact, continuous time: {f.hit_exact:.4f}")
    dx.axhline(0.8072, color="tab:red", ls="--", lw=1, label="Li & Zhou (2006) lower bound 0.8072")
    low, high = float((f.hit - 3 * f.hit_se).min()), float((f.hit + 3 * f.hit_se).max())
    dx.set_ylim(min(0.77, low), max(0.9, high + 0.06))  # room above for the legend
    dx.set_xlabel("target z")
    dx.set_ylabel("P(hit)")
    dx.set_title("P(e^(-rt) x(t) >= e^(-rT) z for some t <= T)", fontsize=9)
    dx.legend(fontsize=6.5, loc="upper right")
    fig.tight_layout()
    return fig


# the worked examples with a figure of their own
_WORKED = ("robot", "gates", "investment", "chemostat", "portfolio")


def _shape(problem) -> tuple:
    """What a figure's layout relies on: n, and each stage's m and constraint rows."""
    rows = [None if s.constraint is None else s.constraint.C.shape[0] for s in problem.stages]
    return problem.n, tuple(s.m for s in problem.stages), tuple(rows)


def _worked_example(example) -> str | None:
    """The worked example's name if `example` is one (its layout fits), else None."""
    from . import examples

    if not isinstance(example, examples.Example) or example.name not in _WORKED:
        return None
    if _shape(example.problem) != _shape(examples.example(example.name).problem):
        return None  # a user's problem under a worked example's name
    return example.name


def figure(example, mom, mc, path: int = 0, *, frontier=None, shortfall=None):
    """The figure of a worked example, or the general figure of any other problem.

    A worked example ([`stochplan_jax.examples.example`][] `"robot"`, `"gates"`,
    `"investment"`, `"chemostat"` or `"portfolio"`, with its problem's structure) gets
    the layout of its own function below; anything else, a user's own Example, Plan or
    Problem included, gets [`stochplan_jax.plot.overview_figure`][].

    **Arguments:**

    - `example`: a [`stochplan_jax.examples.Example`][] (or a Plan or Problem).
    - `mom`, `mc`, `path`: as for [`stochplan_jax.plot.robot_figure`][] (`mc` may be
      None for the general figure; `path` is unused there).
    - `frontier`: the portfolio's [`stochplan_jax.demo.Frontier`][] (required for
      `"portfolio"`, ignored otherwise).
    - `shortfall`: optionally the portfolio's [`stochplan_jax.demo.Shortfall`][]
      (ignored for the other examples).

    **Returns:**

    A matplotlib `Figure`.
    """
    draw = {
        "robot": robot_figure,
        "gates": gates_figure,
        "investment": investment_figure,
        "chemostat": chemostat_figure,
    }
    name = _worked_example(example)
    if name is None:
        return overview_figure(example, mom, mc)
    if name == "portfolio":
        if frontier is None:
            raise ValueError(
                "`frontier` must be given for the portfolio (`stochplan_jax.demo.frontier()`)."
            )
        return portfolio_figure(example, mom, mc, frontier, path, shortfall=shortfall)
    return draw[name](example, mom, mc, path)


def _node_positions(route, plane) -> list[np.ndarray]:
    """Each candidate as a point of the plane: the least-norm state with $C x = \\alpha$."""
    out = []
    for stage in route.stages:
        pinv = np.linalg.pinv(np.asarray(stage.C))
        out.append(np.asarray(stage.candidates) @ pinv.T[:, list(plane)])
    return out


def route_figure(route, result, mc, *, plane=(0, 2), walls=None, gap: float = 0.6):
    """A route problem's graph, the chosen route and Monte Carlo paths (cf. Figure 3).

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `result`: its [`stochplan_jax.RouteResult`][].
    - `mc`: a [`stochplan_jax.RouteMonteCarlo`][] of [`stochplan_jax.reselect_route`][].
    - `plane`: the two state components drawn (default: the robot's $x$, $y$).
    - `walls`: optional `[(x, [gate y, ...]), ...]`, drawn as vertical walls with gaps
      of width `gap` at the gates (as in `examples.robot_route_gates()`).

    **Returns:**

    A matplotlib `Figure` with two panels: the graph (every candidate, every admissible
    edge, the open-loop optimal route) with the saved paths under feedback re-selection
    and under the open-loop route; and the value of each sequence evaluated, with the
    Monte Carlo costs of both policies.
    """
    plt = _pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.5, 1]})
    pos = _node_positions(route, plane)
    x0 = np.asarray(route.x0)[list(plane)]
    for x, ys in walls or ():
        edges = [-np.inf, *sorted(ys), np.inf]
        lo, hi = min(ys) - 1.5, max(ys) + 1.5
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            a, b = max(a + gap / 2, lo), min(b - gap / 2, hi)
            if a < b:
                ax.plot([x, x], [a, b], color="0.3", lw=3, solid_capstyle="butt")
    # the graph's edges: x0 to every first candidate, then the successor lists
    for j in range(len(pos[0])):
        ax.plot(*zip(x0, pos[0][j], strict=True), color="0.75", lw=1, zorder=1)
    for k in range(len(pos) - 1):
        for j in range(len(pos[k])):
            for i in route.successors(k, j):
                ax.plot(*zip(pos[k][j], pos[k + 1][i], strict=True), color="0.75", lw=1, zorder=1)
    ax.plot([], [], color="0.75", lw=1, label="admissible edge")
    t = np.asarray(mc.times)
    # same normals: a path that kept the open-loop route is the same under both policies,
    # so the open-loop version is drawn only for the paths that switched
    switched = np.any(np.asarray(mc.nodes) != np.asarray(result.route)[None], axis=1)
    for p, path in enumerate(np.asarray(mc.paths)):
        ax.plot(
            path[:, plane[0]],
            path[:, plane[1]],
            color="tab:blue",
            lw=0.7,
            alpha=0.7,
            label="MC paths, feedback re-selection" if p == 0 else None,
        )
    for p, path in enumerate(np.asarray(mc.open_loop_paths)[switched]):
        ax.plot(
            path[:, plane[0]],
            path[:, plane[1]],
            "--",
            color="tab:orange",
            lw=0.8,
            label="same paths (switched ones) on the open-loop route" if p == 0 else None,
        )
    best = [x0] + [pos[k][j] for k, j in enumerate(result.route)]
    ax.plot(*np.array(best).T, color="tab:red", lw=2.5, zorder=3, label="optimal open-loop route")
    for k, pts in enumerate(pos):
        ax.plot(
            pts[:, 0],
            pts[:, 1],
            "o",
            color="k",
            ms=6,
            zorder=4,
            label="candidate targets" if k == 0 else None,
        )
        for j, pt in enumerate(pts):
            ax.annotate(f"{k},{j}", pt, textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.plot(*x0, "s", color="tab:green", ms=8, zorder=4, label="start x0")
    ax.set_xlabel(f"state component {plane[0]} (x position, m)")
    ax.set_ylabel(f"state component {plane[1]} (y position, m)")
    ax.set_title(
        f"Graph (stage,candidate), route {list(result.route)}, {len(mc.paths)} paths each; "
        f"t in [{t[0]:g}, {t[-1]:g}]",
        fontsize=10,
    )
    ax.set_aspect("equal")
    ax.legend(loc="lower right", fontsize=7)

    values = np.asarray(result.values)
    order = np.argsort(values)
    labels = ["".join(map(str, np.asarray(result.tails[0].nodes)[i])) for i in order]
    mcs = [
        (mc.feedback_mean, mc.feedback_stderr, "tab:blue", "feedback re-selection, MC"),
        (mc.open_loop_mean, mc.open_loop_stderr, "tab:orange", "open-loop route, MC"),
    ]
    for y, (m, se, c, name) in enumerate(mcs):
        bx.errorbar([m], [y], xerr=[2 * se], fmt="o", color=c, capsize=3, label=f"{name} (+- 2 SE)")
    rows = np.arange(len(order)) + len(mcs)
    bx.barh(rows, values[order], color="0.7", label="exact value J_0(x0; sequence)")
    bx.barh(rows[:1], values[order[:1]], color="tab:red", label="optimal open-loop route (exact)")
    bx.set_yticks(
        np.concatenate([np.arange(len(mcs)), rows]),
        ["feedback MC", "open-loop MC", *labels],
        fontsize=7,
    )
    bx.invert_yaxis()
    lo = min(values.min(), mc.feedback_mean - 3 * mc.feedback_stderr)
    bx.set_xlim(0.9 * lo, 1.02 * values.max())
    bx.set_xlabel("expected cost")
    bx.set_ylabel("node sequence (candidate per stage)")
    bx.set_title(
        f"{result.sequences_evaluated} of {result.sequences_total} sequences "
        f"evaluated ({result.method.name}); {mc.n_paths} MC paths",
        fontsize=10,
    )
    bx.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig
