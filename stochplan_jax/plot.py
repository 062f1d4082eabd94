"""Figures for the paper's examples (matplotlib is imported here only).

The layouts follow the paper's Figures 1 and 2. Every function takes the results of the
library's own API (a plan, its exact moments, a Monte Carlo run with saved paths) and
returns a `matplotlib.figure.Figure`; nothing is recomputed here, except the portfolio's
closed-form reference curves (its frontier and the density of its terminal wealth).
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


def _ellipse(ax, mean, cov, color, label=None, ls="-"):
    """The 2-sigma ellipse of a planar normal with this mean and covariance."""
    vals, vecs = np.linalg.eigh(np.asarray(cov))
    angle = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    pts = np.asarray(mean)[:, None] + vecs @ (2 * np.sqrt(np.clip(vals, 0, None))[:, None] * circle)
    ax.plot(pts[0], pts[1], color=color, lw=1.2, ls=ls, label=label)
    return pts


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
    fig, axes = plt.subplots(2, 2, figsize=(10, 10.5))
    start, goal = (
        np.asarray(problem.x0)[[0, 2]],
        np.asarray(problem.stages[-1].constraint.alpha)[[0, 2]],
    )
    saved = mc.paths
    x, u, t = np.asarray(saved.x[path]), np.asarray(saved.u[path]), np.asarray(saved.t)

    def draw_map(ax):
        for i, wall in enumerate(example.walls):
            wall = np.asarray(wall)
            label = "walls (drawn only: not constraints of the planner)" if i == 0 else None
            ax.plot(wall[:, 0], wall[:, 1], color="0.3", lw=2, label=label)
        line = np.linspace(-2.0, 0.0, 2)  # across the corridor's corner
        ax.plot(line, -line, ":", color="tab:purple", lw=1.2, label="switching line x + y = 0")
        ax.plot(*start, "o", color="tab:green", ms=8, label="start (-5, 1)")
        ax.plot(*goal, "*", color="tab:red", ms=12, label="goal (-1, 5)")
        ax.set_xlim(-6.2, 0.8)
        ax.set_ylim(-0.8, 6.2)
        ax.set_aspect("equal")
        ax.set_xlabel("x position (m)")
        ax.set_ylabel("y position (m)")

    # the legends go below the maps, where they hide neither the goal nor an ellipse
    below = {"loc": "upper center", "bbox_to_anchor": (0.5, -0.13), "ncol": 2, "fontsize": 7}
    ax = axes[0, 0]
    draw_map(ax)
    ax.set_title("Map: corridor, start and goal")
    ax.legend(**below)

    ax = axes[0, 1]
    draw_map(ax)
    ax.plot(x[:, 0], x[:, 2], color="tab:blue", lw=1.2, label="one realised path")
    i3 = int(np.argmin(np.abs(t - float(problem.stages[0].t1))))
    ax.plot(x[i3, 0], x[i3, 2], "s", color="tab:blue", ms=6, label="position at t = 3")
    ax.set_title("One realisation of the optimal path")
    ax.legend(**below)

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
        label=f"mean of the {k_paths} saved paths (of {mc.n_paths})",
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
    extent = [ax.get_xlim(), ax.get_ylim()]
    for k in range(1, len(problem.stages) + 1):
        m = np.asarray(mc.mean[k])[pos]
        c = np.asarray(mc.cov[k])[np.ix_(pos, pos)]
        mc_label = f"2-sigma ellipse, all {mc.n_paths} MC paths" if k == 1 else None
        pts = _ellipse(ax, m, c, "tab:orange", label=mc_label)
        exact = np.asarray(mom.cov[k])[np.ix_(pos, pos)]
        label = "exact 2-sigma ellipse" if k == 1 else None
        pts = np.hstack([pts, _ellipse(ax, np.asarray(mom.mean[k])[pos], exact, "k", label, ":")])
        t_k = float(problem.stages[k - 1].t1)
        ax.annotate(
            f"t = {t_k:g} {example.time_unit}",
            (pts[0].max(), pts[1].mean()),
            xytext=(4, 0),
            textcoords="offset points",
            fontsize=8,
            va="center",
        )
        extent = [
            (min(extent[0][0], pts[0].min() - 0.3), max(extent[0][1], pts[0].max() + 1.2)),
            (min(extent[1][0], pts[1].min() - 0.3), max(extent[1][1], pts[1].max() + 0.3)),
        ]
    ax.set_xlim(*extent[0])
    ax.set_ylim(*extent[1])  # the whole of every ellipse, the goal's included
    ax.set_title(f"Mean path, 2-sigma ellipses ({mc.n_paths} paths)")
    ax.legend(**below)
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
    ax.set_title("One realisation of the cash value Y = V - P")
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
        label="+- 2 standard errors (sample std)",
    )
    ax.plot(t, m / scale, color="tab:blue", lw=1, label=f"mean of the {k} saved paths")
    ts = np.asarray(mom.ts)
    ey = np.asarray(mom.ts_mean)[:, 1] - np.asarray(mom.ts_mean)[:, 0]
    ax.plot(ts, ey / scale, "--", color="k", lw=1, label="exact E{Y(t)}")
    times = np.asarray(problem.times)[1:]
    # every path of the run at the waypoints (the saved ones are a subset)
    ym = [float(mc.output_mean[j][0]) for j in range(len(times))]
    yse = [float(mc.output_mean_stderr[j][0]) for j in range(len(times))]
    ax.errorbar(
        times,
        np.asarray(ym) / scale,
        yerr=2 * np.asarray(yse) / scale,
        fmt="s",
        ms=4,
        color="tab:purple",
        capsize=3,
        label=f"all {mc.n_paths} paths at t_k, +- 2 SE",
    )
    targets = [float(s.constraint.alpha[0]) for s in problem.stages]
    ax.plot(times, np.asarray(targets) / scale, "o", color="tab:red", label="targets")
    ax.set_title(f"Estimate of E{{Y(t)}} ({mc.n_paths} paths, {k} saved)")
    ax.set_xlabel(f"time t ({example.time_unit})")
    ax.set_ylabel("E{Y} (thousands)")
    ax.legend(fontsize=7, loc="upper left")
    # where the exact mean leaves the band, say why on the figure
    # on the exact grid (a coarse grid's interpolation would miss the curvature)
    gap = np.abs(ey - np.interp(ts, t, m)) - 2 * np.interp(ts, t, se)
    outside = gap > 1e-3 * np.abs(ey).max()  # not the Euler bias of the first steps
    if outside.any():
        ax.text(
            0.02,
            0.30,
            f"exact mean outside the band on {100 * outside.mean():.0f}% of the grid\n"
            f"(t in [{ts[outside].min():.0f}, {ts[outside].max():.0f}]): Y is heavy-tailed\n"
            "(near log-normal), so the sample std and SE\nunderestimate the spread",
            transform=ax.transAxes,
            ha="left",
            va="bottom",
            fontsize=7,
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
    ax.plot(t, m, color="tab:green", lw=1, label=f"mean of the {k} saved paths (of {mc.n_paths})")
    ax.plot(ts, mean[:, 0], "--", color="k", lw=1, label="exact E{X(t)}")
    targets = [float(s.constraint.alpha[0]) + off[0] for s in problem.stages]
    ax.plot(times, targets, "o", color="tab:red", label="targets")
    ax.set_title(f"Estimate of the expected biomass E{{X(t)}} ({mc.n_paths} paths)")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel(X_label)
    lo, hi = min(targets + [float(mean[:, 0].min())]), float((mean[:, 0] + 2 * std[:, 0]).max())
    ax.set_ylim(lo - 0.7 * (hi - lo), hi + 0.05 * (hi - lo))  # room below for the legend
    ax.legend(loc="lower left", fontsize=8, ncol=2)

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
    _band(ax, ts, mean[:, 1], 2 * std[:, 1], "0.7", "exact E{S} +- 2 std")
    ax.plot(
        t, xs[:, :, 1].mean(axis=0), color="tab:brown", lw=1, label=f"mean of the {k} saved paths"
    )
    ax.plot(ts, mean[:, 1], "--", color="k", lw=1, label="exact E{S(t)}")
    ax.set_title("Substrate: mean and spread (unconstrained)")
    ax.set_xlabel(f"time t ({unit})")
    ax.set_ylabel(S_label)
    ax.legend(fontsize=8)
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


def _terminal_density(x, z: float, rho: float, market: dict) -> np.ndarray:
    """The exact density of the efficient strategy's terminal wealth $x(T)$.

    $x(T) = \\gamma - e^{rT} D(T)$ with $D$ the geometric Brownian motion of
    [`stochplan_jax.examples.portfolio_hit_probability`][]: $\\log D(T)$ is normal with
    mean $\\log D_0 - \\frac32 \\rho T$ and variance $\\rho T$, where
    $\\gamma = (z - x_0 e^{(r - \\rho)T}) / (1 - e^{-\\rho T})$ bounds the wealth above
    and $D_0 = \\gamma e^{-rT} - x_0$.
    """
    r, T, x0 = market["r"], market["T"], market["x0"]
    gamma = (z - x0 * np.exp((r - rho) * T)) / (-np.expm1(-rho * T))
    gap = np.clip(gamma - np.asarray(x), 1e-300, None)  # e^{rT} D(T)
    mu = np.log(np.exp(r * T) * (gamma * np.exp(-r * T) - x0)) - 1.5 * rho * T
    s2 = rho * T
    pdf = np.exp(-((np.log(gap) - mu) ** 2) / (2 * s2)) / (gap * np.sqrt(2 * np.pi * s2))
    return np.where(np.asarray(x) < gamma, pdf, 0.0)


def portfolio_figure(example, mom, mc, frontier, path: int = 0):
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
    ax.plot(
        np.sqrt(f.value),
        f.z,
        "o",
        color="tab:blue",
        ms=7,
        mfc="none",
        mew=1.5,
        label="solver: sqrt(plan.value)",
    )
    ax.errorbar(
        mc_sd,
        f.mc_mean,
        xerr=2 * sd_se,
        yerr=2 * f.mc_mean_se,
        fmt="s",
        ms=3,
        color="tab:orange",
        capsize=3,
        label=f"Monte Carlo, {f.n_paths} paths each, +- 2 SE",
    )
    ax.plot(
        0.0, riskless, "D", color="tab:green", ms=6, label=f"riskless: x0 e^(rT) = {riskless:.4g}"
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
    bx.plot(
        np.sqrt(f.mid_value),
        f.z,
        "o",
        color="tab:purple",
        ms=7,
        mfc="none",
        mew=1.5,
        label="with E{x(T/2)} = sqrt(x0 z): solver",
    )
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
    gamma = (z_target - x0 * np.exp((r - f.rho) * T)) / (-np.expm1(-f.rho * T))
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
    density = _terminal_density(grid_x, z_target, f.rho, market)
    cx.plot(grid_x, density, color="k", lw=1, label="exact density")
    cx.axvline(z_target, color="tab:blue", lw=1, label=f"target mean z = {z_target:g}")
    cx.axvline(gamma, color="0.4", ls=":", lw=1, label=f"upper bound gamma = {gamma:.4g}")
    cx.set_xlim(lo, gamma + 0.05 * (gamma - lo))
    cx.set_title(f"(c) Terminal wealth and the target (z = {z_target:g})", fontsize=10)
    cx.set_xlabel("terminal wealth x(T)")
    cx.set_ylabel("density")
    cx.legend(fontsize=7, loc="upper left")
    dx.errorbar(
        f.z,
        f.hit,
        yerr=2 * f.hit_se,
        fmt="s",
        ms=4,
        color="tab:orange",
        capsize=3,
        label=f"Monte Carlo (dt = {f.dt:g}), +- 2 SE",
    )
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


def figure(example, mom, mc, path: int = 0, *, frontier=None):
    """The figure of a worked example, by its name.

    **Arguments:**

    - `example`: a [`stochplan_jax.examples.Example`][].
    - `mom`, `mc`, `path`: as for [`stochplan_jax.plot.robot_figure`][].
    - `frontier`: the portfolio's [`stochplan_jax.demo.Frontier`][] (required for
      `"portfolio"`, ignored otherwise).

    **Returns:**

    A matplotlib `Figure`.
    """
    draw = {
        "robot": robot_figure,
        "investment": investment_figure,
        "chemostat": chemostat_figure,
        "portfolio": portfolio_figure,
    }
    if example.name not in draw:
        raise ValueError(f"`example.name` must be one of {sorted(draw)}; got {example.name!r}.")
    if example.name == "portfolio":
        if frontier is None:
            raise ValueError(
                "`frontier` must be given for the portfolio (`stochplan_jax.demo.frontier()`)."
            )
        return portfolio_figure(example, mom, mc, frontier, path)
    return draw[example.name](example, mom, mc, path)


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
