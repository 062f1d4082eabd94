"""Figures for the paper's examples (matplotlib is imported here only).

The layouts follow the paper's Figures 1 and 2. Every function takes the results of the
library's own API (a plan, its exact moments, a Monte Carlo run with saved paths) and
returns a `matplotlib.figure.Figure`; nothing is recomputed here.
"""

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: works on machines without a display
    import matplotlib.pyplot as plt

    return plt


def close(fig) -> None:
    """Release a figure's memory (pyplot keeps every figure it made until closed).

    **Arguments:**

    - `fig`: a matplotlib `Figure` from this module.
    """
    _pyplot().close(fig)


def _ellipse(ax, mean, cov, color, label=None):
    """The 2-sigma ellipse of a planar normal with this mean and covariance."""
    vals, vecs = np.linalg.eigh(np.asarray(cov))
    angle = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    pts = np.asarray(mean)[:, None] + vecs @ (2 * np.sqrt(np.clip(vals, 0, None))[:, None] * circle)
    ax.plot(pts[0], pts[1], color=color, lw=1.2, label=label)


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
    line), one realised path, its controls, and the Monte Carlo mean path with 2-sigma
    ellipses at the waypoints against the exact mean.
    """
    plt = _pyplot()
    problem = example.problem
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.5))
    start, goal = (
        np.asarray(problem.x0)[[0, 2]],
        np.asarray(problem.stages[-1].constraint.alpha)[[0, 2]],
    )
    saved = mc.paths
    x, u, t = np.asarray(saved.x[path]), np.asarray(saved.u[path]), np.asarray(saved.t)

    def draw_map(ax):
        for i, wall in enumerate(example.walls):
            wall = np.asarray(wall)
            ax.plot(wall[:, 0], wall[:, 1], color="0.3", lw=2, label="walls" if i == 0 else None)
        line = np.linspace(-2.0, 0.0, 2)  # across the corridor's corner
        ax.plot(line, -line, ":", color="tab:purple", lw=1.2, label="switching line x + y = 0")
        ax.plot(*start, "o", color="tab:green", ms=8, label="start (-5, 1)")
        ax.plot(*goal, "*", color="tab:red", ms=12, label="goal (-1, 5)")
        ax.set_xlim(-6.2, 0.8)
        ax.set_ylim(-0.8, 6.2)
        ax.set_aspect("equal")
        ax.set_xlabel("x position (m)")
        ax.set_ylabel("y position (m)")

    ax = axes[0, 0]
    draw_map(ax)
    ax.set_title("Map: corridor, start and goal")
    ax.legend(loc="upper left", fontsize=8)

    ax = axes[0, 1]
    draw_map(ax)
    ax.plot(x[:, 0], x[:, 2], color="tab:blue", lw=1.2, label="one realised path")
    i3 = int(np.argmin(np.abs(t - float(problem.stages[0].t1))))
    ax.plot(x[i3, 0], x[i3, 2], "s", color="tab:blue", ms=6, label="position at t = 3")
    ax.set_title("One realisation of the optimal path")
    ax.legend(loc="upper left", fontsize=8)

    ax = axes[1, 0]
    ax.plot(t[:-1], u[:, 0], "-", color="k", lw=1, label=example.control_labels[0])
    ax.plot(t[:-1], u[:, 1], "--", color="k", lw=1, label=example.control_labels[1])
    ax.axvline(float(problem.stages[0].t1), color="0.6", lw=0.8, label="waypoint t = 3")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("control (m/s^2)")
    ax.set_title("Controls of that realisation")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    draw_map(ax)
    k_paths = saved.x.shape[0]
    mean_path = np.asarray(saved.x).mean(axis=0)
    ax.plot(
        mean_path[:, 0],
        mean_path[:, 2],
        color="tab:orange",
        lw=1.5,
        label=f"mean of {k_paths} Monte Carlo paths",
    )
    ax.plot(
        np.asarray(mom.ts_mean)[:, 0],
        np.asarray(mom.ts_mean)[:, 2],
        "--",
        color="k",
        lw=1,
        label="exact mean E{X(t)}",
    )
    pos = [0, 2]
    for k in range(1, len(problem.stages) + 1):
        m = np.asarray(mc.mean[k])[pos]
        c = np.asarray(mc.cov[k])[np.ix_(pos, pos)]
        _ellipse(ax, m, c, "tab:orange", label="2-sigma ellipse (MC)" if k == 1 else None)
    ax.set_title(f"Expected path; 2-sigma ellipses from {mc.n_paths} paths")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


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
    $E\\{Y(t)\\}$ (the mean of the saved paths, with a 2-standard-error band) against the
    exact mean and the targets; the controls $u_1$ (solid) and $u_2$ (dashed); and $P$
    (solid) and $V$ (dashed).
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
    ax.set_title("One realisation of the cost value Y = V - P")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("Y (thousands)")

    ax = axes[0, 1]
    k = Y.shape[0]
    m, se = Y.mean(axis=0), Y.std(axis=0, ddof=1) / np.sqrt(k)
    ax.fill_between(
        t,
        (m - 2 * se) / scale,
        (m + 2 * se) / scale,
        color="tab:blue",
        alpha=0.25,
        label="+- 2 standard errors",
    )
    ax.plot(t, m / scale, color="tab:blue", lw=1, label=f"mean of {k} Monte Carlo paths")
    ts = np.asarray(mom.ts)
    ey = np.asarray(mom.ts_mean)[:, 1] - np.asarray(mom.ts_mean)[:, 0]
    ax.plot(ts, ey / scale, "--", color="k", lw=1, label="exact E{Y(t)}")
    times = np.asarray(problem.times)[1:]
    targets = [float(s.constraint.alpha[0]) for s in problem.stages]
    ax.plot(times, np.asarray(targets) / scale, "o", color="tab:red", label="targets")
    ax.set_title("Estimate of E{Y(t)}")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("E{Y} (thousands)")
    ax.legend(fontsize=8)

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
    ax.set_title("P and V of that realisation")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("value (thousands)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _band(ax, t, mean, half, color, label):
    ax.fill_between(t, mean - half, mean + half, color=color, alpha=0.25, lw=0, label=label)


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
    dilution rate; and the substrate's mean and spread, exact and Monte Carlo.
    """
    plt = _pyplot()
    problem = example.problem
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    saved = mc.paths
    t, ts = np.asarray(saved.t), np.asarray(mom.ts)
    off = np.asarray(example.state_offset)
    xs = np.asarray(saved.x) + off
    mean = np.asarray(mom.ts_mean) + off
    std = np.sqrt(np.clip(np.diagonal(np.asarray(mom.ts_cov), axis1=1, axis2=2), 0, None))
    times = np.asarray(problem.times)[1:]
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
    m, se = xs[:, :, 0].mean(axis=0), xs[:, :, 0].std(axis=0, ddof=1) / np.sqrt(k)
    _band(ax, ts, mean[:, 0], 2 * std[:, 0], "0.7", "exact E{X} +- 2 std")
    _band(ax, t, m, 2 * se, "tab:green", "+- 2 standard errors")
    ax.plot(t, m, color="tab:green", lw=1, label=f"mean of {k} Monte Carlo paths")
    ax.plot(ts, mean[:, 0], "--", color="k", lw=1, label="exact E{X(t)}")
    targets = [float(s.constraint.alpha[0]) + off[0] for s in problem.stages]
    ax.plot(times, targets, "o", color="tab:red", label="targets")
    ax.set_title("Estimate of the expected biomass E{X(t)}")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel(X_label)
    lo, hi = min(targets + [float(mean[:, 0].min())]), float((mean[:, 0] + 2 * std[:, 0]).max())
    ax.set_ylim(lo - 0.7 * (hi - lo), hi + 0.05 * (hi - lo))  # room below for the legend
    ax.legend(loc="lower left", fontsize=8, ncol=2)

    ax = axes[1, 0]
    D = np.asarray(saved.u[path])[:, 0] + example.control_offset[0]
    ax.plot(t[:-1], D, color="k", lw=1, label="that realisation")
    ax.axhline(example.control_offset[0], color="0.6", lw=0.8, label="steady state D*")
    ax.set_title("Control: the dilution rate")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel(example.control_labels[0])
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    _band(ax, ts, mean[:, 1], 2 * std[:, 1], "0.7", "exact E{S} +- 2 std")
    ax.plot(t, xs[:, :, 1].mean(axis=0), color="tab:brown", lw=1, label="Monte Carlo mean")
    ax.plot(ts, mean[:, 1], "--", color="k", lw=1, label="exact E{S(t)}")
    ax.set_title("Substrate: mean and spread (unconstrained)")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel(S_label)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def figure(example, mom, mc, path: int = 0):
    """The figure of a worked example, by its name.

    **Arguments:**

    - `example`: a [`stochplan_jax.examples.Example`][].
    - `mom`, `mc`, `path`: as for [`stochplan_jax.plot.robot_figure`][].

    **Returns:**

    A matplotlib `Figure`.
    """
    draw = {
        "robot": robot_figure,
        "investment": investment_figure,
        "chemostat": chemostat_figure,
    }
    if example.name not in draw:
        raise ValueError(f"`example.name` must be one of {sorted(draw)}; got {example.name!r}.")
    return draw[example.name](example, mom, mc, path)
