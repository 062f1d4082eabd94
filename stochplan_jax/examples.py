"""The paper's examples as problems (Sec. 3 and 4, as read in the math notes), and ours.

`robot`, `investment` and `chemostat` return the [`stochplan_jax.Problem`][] alone;
[`stochplan_jax.examples.example`][] returns it with the metadata a figure or a table
needs (names, units, the operating point, the robot's corridor).
"""

import inspect

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._problem import Constraint, Penalty, Problem, Stage


def _robot_dynamics(noise: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The robot's planar double integrator: `(A, B, G)`, velocity-proportional noise."""
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    B = np.zeros((4, 2))
    B[1, 0] = B[3, 1] = 1.0
    G = np.zeros((4, 4, 2))
    G[1, 1, 0] = noise  # x_2 drives noise 1 into the x-velocity
    G[3, 3, 1] = noise  # x_4 drives noise 2 into the y-velocity
    return A, B, G


def robot(w1: float = 7.0, w2: float = 1.0) -> Problem:
    """The mobile robot of Sec. 4: a planar double integrator with velocity noise.

    State $(x, \\dot x, y, \\dot y)$ from $(-5, 0, 1, 0)$ at rest. Stage 1 ($[0, 3]$)
    constrains $E\\{x + y\\} = 0$ (the switching line) and penalises
    $w_1 |(x, y) - (-1, 1)|^2$; stage 2 ($[3, 6]$) constrains $E\\{X(6)\\} = (-1, 0, 5, 0)$
    and penalises its variance with weight $w_2$. Noise: $G(x)$ has $x_2$ at (2, 1)
    and $x_4$ at (4, 2).

    **Arguments:**

    - `w1`, `w2`: the waypoint weights (paper: 7 and 1).

    **Returns:**

    The [`stochplan_jax.Problem`][].
    """
    A, B, G = _robot_dynamics()
    position = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    stage1 = Stage(
        3.0,
        A,
        B,
        G=G,
        constraint=Constraint([[1.0, 0, 1.0, 0]], [0.0]),
        penalty=Penalty(w1, position, [-1.0, 1.0]),
    )
    goal = np.array([-1.0, 0, 5.0, 0])
    stage2 = Stage(6.0, A, B, G=G, constraint=Constraint(np.eye(4), goal), penalty=Penalty(w2))
    return Problem(jnp.array([-5.0, 0.0, 1.0, 0.0]), 0.0, (stage1, stage2))


def investment_targets(P0: float = 1e5, horizon: float = 30.0, n_targets: int = 3) -> np.ndarray:
    """The cash-value targets $P_0(e^{\\beta t_k} - 1)$ with $e^{\\beta T} = 3$.

    The paper's curve $2 P_0 (e^{\\beta t} - 1)$ would give $4 P_0$ at $T$, contradicting
    its $E\\{Y(30)\\} = 2 P_0$; $P_0 (e^{\\beta t} - 1)$ satisfies both (math notes 7).
    """
    t = horizon * np.arange(1, n_targets + 1) / n_targets
    beta = np.log(3.0) / horizon
    return P0 * (np.exp(beta * t) - 1.0)


def investment(
    interest: float = 0.075, P0: float = 1e5, weight: float = 0.01, volatility: float = 1.0
) -> Problem:
    """The home-investment problem of Sec. 3 (Problem 3.1).

    States $(P, V)$ (principal, market value), controls $(u_1, u_2)$ (payment rate,
    borrowing for improvements), one shared Brownian motion:
    $dP = (iP + u_2 - u_1)dt + \\sigma P\\,dZ$, $dV = u_2\\,dt + \\sigma V\\,dZ$. The cash
    value $Y = V - P$ must have $E\\{Y(10k)\\}$ on the targets of
    [`stochplan_jax.examples.investment_targets`][], $k = 1, 2, 3$, with variance weight
    `weight` at each.

    **Arguments:**

    - `interest`: the nominal rate $i$.
    - `P0`: the initial principal and home value.
    - `weight`: the variance weight $w_k$.
    - `volatility`: $\\sigma$ (unit per year as printed).

    **Returns:**

    The [`stochplan_jax.Problem`][].
    """
    A = np.array([[interest, 0.0], [0.0, 0.0]])
    B = np.array([[-1.0, 1.0], [0.0, 1.0]])
    G = np.zeros((2, 2, 1))
    G[0, 0, 0] = G[1, 1, 0] = volatility
    C = np.array([[-1.0, 1.0]])
    stages = tuple(
        Stage(10.0 * (k + 1), A, B, G=G, constraint=Constraint(C, [a]), penalty=Penalty(weight))
        for k, a in enumerate(investment_targets(P0))
    )
    return Problem(jnp.array([P0, P0]), 0.0, stages)


def chemostat(
    sigma: float = 0.1,
    mu_max: float = 0.5,
    K_s: float = 0.2,
    yield_: float = 0.5,
    S_in: float = 10.0,
    D_star: float = 0.3,
    r: float = 100.0,
    weight: float = 1.0,
) -> Problem:
    """A chemostat with a stochastic growth rate, linearised at a steady state (ours).

    The paper names the chemostat as an application (Sec. 1) but gives no model; this
    one is our own, built from the standard Monod chemostat: biomass $X$ and substrate
    $S$ (g/L) in a stirred tank fed at dilution rate $D$ (1/h, the control) with feed
    concentration $S_{in}$,

    $dX = (\\mu(S) X - D X)\\,dt + \\sigma \\mu(S) X\\,dZ$,
    $dS = (D (S_{in} - S) - \\mu(S) X / Y)\\,dt - \\sigma \\mu(S) X / Y\\,dZ$,

    with $\\mu(S) = \\mu_{max} S / (K_s + S)$: the growth rate fluctuates by a relative
    white noise of intensity $\\sigma$. At the steady state of $D^*$,
    $S^* = K_s D^* / (\\mu_{max} - D^*)$ and $X^* = Y (S_{in} - S^*)$, the model is
    linearised in the deviations $(x, s) = (X - X^*, S - S^*)$ and $u = D - D^*$. The
    noise $\\sigma(\\mu^* X^* + \\mu^* x + \\mu'(S^*) X^* s)$ has a state-multiplicative
    part (`G`) and a constant part, the additive noise `G0`.

    The task: lower the biomass by 1 g/L in mean at $t = 12$ h, then return it to the
    steady state in mean at $t = 24$ h, penalising its variance at both with weight
    `weight`. The running cost is $r\\,u^2$. Only the biomass is constrained: at first
    order $x + Y s$ relaxes at the rate $D^*$ whatever the control does, so $(x, s)$
    cannot be placed jointly (the solver's Gramian check says so if asked).

    **Arguments:**

    - `sigma`: the relative intensity of the growth-rate noise.
    - `mu_max`, `K_s`, `yield_`, `S_in`: the Monod model (1/h, g/L, g/g, g/L).
    - `D_star`: the steady-state dilution rate (1/h), below `mu_max`.
    - `r`: the weight of $u^2$ in the running cost.
    - `weight`: the variance-penalty weight at both waypoints.

    **Returns:**

    The [`stochplan_jax.Problem`][] in the state $(x, s)$.
    """
    if not 0 < D_star < mu_max:
        raise ValueError(f"`D_star` must be in (0, mu_max) = (0, {mu_max}); got {D_star}.")
    X, S = _chemostat_operating_point(mu_max, K_s, yield_, S_in, D_star)
    mu, dmu = D_star, mu_max * K_s / (K_s + S) ** 2
    A = np.array([[mu - D_star, dmu * X], [-mu / yield_, -D_star - dmu * X / yield_]])
    B = np.array([[-X], [S_in - S]])
    share = np.array([1.0, -1.0 / yield_])  # each equation's share of the noise
    G = sigma * np.einsum("i,a->ia", np.array([mu, dmu * X]), share)[:, :, None]
    G0 = (sigma * mu * X * share)[:, None]  # the noise's constant part, sigma mu(S*) X*
    R = [[r]]
    stage1 = Stage(
        12.0,
        A,
        B,
        G=G,
        G0=G0,
        R=R,
        constraint=Constraint([[1.0, 0.0]], [-1.0]),
        penalty=Penalty(weight),
    )
    # only the biomass: at first order X + Y S relaxes at rate D* whatever u does (the
    # linearised pair (A, B) has a one-dimensional controllable subspace in (x, s))
    stage2 = Stage(
        24.0,
        A,
        B,
        G=G,
        G0=G0,
        R=R,
        constraint=Constraint([[1.0, 0.0]], [0.0]),
        penalty=Penalty(weight),
    )
    return Problem(jnp.zeros(2), 0.0, (stage1, stage2))


class Example(eqx.Module):
    """A worked example: its problem and the metadata to label and draw it.

    **Fields:**

    - `problem`: the [`stochplan_jax.Problem`][].
    - `name`, `title`: a short name (`"robot"`) and a title naming its source.
    - `time_unit`: the unit of $t$.
    - `state_labels`, `control_labels`: a label with unit for each state and control.
    - `state_offset`, `control_offset`: what to add to the model's state and control to
      get the physical quantity (the chemostat's operating point; zeros elsewhere).
    - `dt`: the Euler–Maruyama step the demo uses (small enough that its O(dt) bias is
      below the Monte Carlo error at $10^4$ paths).
    - `walls`: the map's walls as polylines `((x, y), ...)` (the robot; empty elsewhere).
    - `note`: what a reader of its Monte Carlo numbers should know (may be empty).
    """

    problem: Problem
    name: str = eqx.field(static=True)
    title: str = eqx.field(static=True)
    time_unit: str = eqx.field(static=True)
    state_labels: tuple[str, ...] = eqx.field(static=True)
    control_labels: tuple[str, ...] = eqx.field(static=True)
    state_offset: tuple[float, ...] = eqx.field(static=True)
    control_offset: tuple[float, ...] = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    walls: tuple = eqx.field(static=True, default=())
    note: str = eqx.field(static=True, default="")


def robot_corridor() -> tuple:
    """Our reading of the corridor in the paper's Figure 2 (its geometry is not printed).

    An L-shaped corridor of width 2 around the polyline (-5, 1) -> (-1, 1) -> (-1, 5):
    a horizontal leg $y \\in [0, 2]$ for $x \\le 0$ and a vertical leg $x \\in [-2, 0]$
    for $y \\ge 0$. The switching line $x + y = 0$ runs through its corner.

    **Returns:**

    The two walls, each a tuple of `(x, y)` points.
    """
    outer = ((-6.0, 0.0), (0.0, 0.0), (0.0, 6.0))
    inner = ((-6.0, 2.0), (-2.0, 2.0), (-2.0, 6.0))
    return (outer, inner)


def _chemostat_operating_point(mu_max, K_s, yield_, S_in, D_star) -> tuple[float, float]:
    """The steady state $(X^*, S^*)$ of the Monod chemostat at dilution rate $D^*$."""
    S = K_s * D_star / (mu_max - D_star)
    return yield_ * (S_in - S), S


def example(name: str, **params) -> Example:
    """A worked example with its metadata, by name.

    **Arguments:**

    - `name`: `"robot"`, `"investment"` or `"chemostat"`.
    - `params`: keyword arguments of that builder ([`stochplan_jax.examples.robot`][],
      [`stochplan_jax.examples.investment`][], [`stochplan_jax.examples.chemostat`][]).

    **Returns:**

    The [`stochplan_jax.examples.Example`][].
    """
    if name == "robot":
        return Example(
            robot(**params),
            "robot",
            "mobile robot (paper Sec. 4)",
            "s",
            ("x position (m)", "x velocity (m/s)", "y position (m)", "y velocity (m/s)"),
            ("u1, x acceleration (m/s^2)", "u2, y acceleration (m/s^2)"),
            (0.0,) * 4,
            (0.0,) * 2,
            1e-2,
            robot_corridor(),
        )
    if name == "investment":
        return Example(
            investment(**params),
            "investment",
            "home investment (paper Sec. 3)",
            "years",
            ("P, principal ($)", "V, home value ($)"),
            ("u1, amortisation rate ($/year)", "u2, investment rate ($/year)"),
            (0.0, 0.0),
            (0.0, 0.0),
            1e-2,
            note=(
                "With unit volatility per year the state is close to log-normal with a "
                "log-variance that grows like t: sample variances (and their standard "
                "errors) of Y at t = 20 and 30 converge very slowly and are typically "
                "underestimated, so a large |z| on those rows is expected and the exact "
                "moments are the reference (use volatility < 0.3 for a sharp Monte Carlo "
                "check)."
            ),
        )
    if name == "chemostat":
        problem = chemostat(**params)
        bound = inspect.signature(chemostat).bind(**params)
        bound.apply_defaults()
        point = {k: bound.arguments[k] for k in ("mu_max", "K_s", "yield_", "S_in", "D_star")}
        X, S = _chemostat_operating_point(**point)
        return Example(
            problem,
            "chemostat",
            "chemostat with a stochastic growth rate (our model; paper Sec. 1)",
            "h",
            ("biomass X (g/L)", "substrate S (g/L)"),
            ("dilution rate D (1/h)",),
            (X, S),
            (point["D_star"],),
            1e-3,  # the substrate relaxes at ~4/h: Euler's bias is 8 SE at dt = 1e-2
        )
    raise ValueError(f"`name` must be one of 'robot', 'investment', 'chemostat'; got {name!r}.")


def robot_route_gates() -> list[tuple[float, list[float]]]:
    """The gates of [`stochplan_jax.examples.robot_route`][]: `(x, [y, ...])` per wall."""
    return [(-2.5, [-2.0, 0.5, 2.5]), (0.0, [-1.5, 1.5]), (2.5, [-2.0, 0.0, 2.0])]


def robot_route(weight: float = 1.0, goal_weight: float = 0.1, noise: float = 1.0):
    """A robot route through a corridor map with alternative gates (ours; cf. Figure 3).

    The robot of [`stochplan_jax.examples.robot`][] (a planar double integrator whose
    velocity noise is proportional to the velocity, intensity `noise`) starts at rest at
    $(-5, 0)$ and must stop at $(5, 0)$ at $t = 8$. On its way it crosses three walls, at
    $x = -2.5, 0, 2.5$ at $t = 2, 4, 6$, each through one of its gates (the candidates
    $E\\{(x, y)(t_k)\\} = $ gate, with a variance penalty of weight `weight`). Corridors
    join neighbouring gates only: from the low gate of the first wall only the low gate
    of the second is reachable, and so on (see `successors` below); the last stage
    constrains the full state to the goal (one candidate) and penalises its variance with
    weight `goal_weight`.

    **Arguments:**

    - `weight`: the variance-penalty weight at each gate.
    - `goal_weight`: the variance-penalty weight of the full state at the goal.
    - `noise`: the intensity of the velocity-proportional noise.

    **Returns:**

    The [`stochplan_jax.RouteProblem`][].
    """
    from ._routes._problem import RouteProblem, RouteStage

    A, B, G = _robot_dynamics(noise)
    position = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    successors = [[[0], [0, 1], [1]], [[0, 1], [1, 2]], None]
    stages = [
        RouteStage(
            2.0 * (k + 1),
            A,
            B,
            C=position,
            candidates=[[x, y] for y in ys],
            G=G,
            successors=successors[k],
            weight=weight,
        )
        for k, (x, ys) in enumerate(robot_route_gates())
    ]
    goal = [[5.0, 0.0, 0.0, 0.0]]
    stages.append(
        RouteStage(8.0, A, B, C=np.eye(4), candidates=goal, G=G, weight=goal_weight)
    )
    return RouteProblem(jnp.array([-5.0, 0.0, 0.0, 0.0]), 0.0, tuple(stages))
