"""The paper's examples as problems (Sec. 3 and 4, as read in the math notes), and ours.

`robot`, `investment`, `chemostat` and `portfolio` return the [`stochplan_jax.Problem`][] alone;
[`stochplan_jax.examples.example`][] returns it with the metadata a figure or a table
needs (names, units, the operating point, the robot's corridor).
`chemostat(nonlinear=True)` and `unicycle` return a [`stochplan_jax.NonlinearProblem`][] for
[`stochplan_jax.solve_nonlinear`][], and `chemostat_start` and `unicycle_start` their
natural warm starts.
"""

import inspect

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._bounds import ChanceConstraint
from ._monte_carlo._functionals import Event
from ._nonlinear._model import NonlinearProblem, NonlinearStage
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
    return _robot_problem(w1, w2, ((), ()))


# the robot's position (x, y) as an output of its state (x, vx, y, vy)
_POSITION = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0))
# the robot's goal at t = 6: at rest at (-1, 5)
_ROBOT_GOAL = (-1.0, 0.0, 5.0, 0.0)
# the gates of `robot_gates`: the corner (-1, 1), stage 1's penalty centre, at t = 3 and
# the goal's position (-1, 5) at t = 6
ROBOT_GATE_CENTRES = ((-1.0, 1.0), (-1.0, 5.0))
ROBOT_GATE_RADII = (1.0, 1.5)


def _robot_problem(w1: float, w2: float, bounds: tuple) -> Problem:
    """The robot of [`stochplan_jax.examples.robot`][] with `bounds[k]` on stage `k`."""
    A, B, G = _robot_dynamics()
    position = np.array(_POSITION)
    stage1 = Stage(
        3.0,
        A,
        B,
        G=G,
        constraint=Constraint([[1.0, 0, 1.0, 0]], [0.0]),
        penalty=Penalty(w1, position, [-1.0, 1.0]),
        bounds=bounds[0],
    )
    goal = np.array(_ROBOT_GOAL)
    stage2 = Stage(
        6.0,
        A,
        B,
        G=G,
        constraint=Constraint(np.eye(4), goal),
        penalty=Penalty(w2),
        bounds=bounds[1],
    )
    return Problem(jnp.array([-5.0, 0.0, 1.0, 0.0]), 0.0, (stage1, stage2))


def robot_gates(
    radius=ROBOT_GATE_RADII, probability: float = 0.9, w1: float = 7.0, w2: float = 1.0
) -> Problem:
    """The robot of [`stochplan_jax.examples.robot`][] passing each waypoint through a gate.

    At each waypoint the position must lie within `radius` of the gate's centre with
    probability at least `probability`, for any distribution: a Markov
    [`stochplan_jax.ChanceConstraint`][], met through the second-moment bound
    $E|(x, y)(t_k) - c_k|^2 \\le (1 - p)\\,r_k^2$. The gates are centred at the corner
    $(-1, 1)$ at $t = 3$ (stage 1's penalty centre; its constraint keeps the mean on the
    line $x + y = 0$, through the corner) and at the goal $(-1, 5)$ at $t = 6$ (where the
    constraint fixes the mean, so the bound caps $\\mathrm{tr}\\,\\mathrm{Var}$ of the
    position). With the default radii, 1 and 1.5, both bounds are active in the
    precommitted formulation (`solve(problem, formulation="precommitted")`, the exact
    one): the unbounded precommitted plan's second moments, 0.769 and 1.59, exceed the
    bounds 0.1 and 0.225, and it passes within the radii with probabilities of about
    0.74 and 0.88 (by Monte Carlo), below the 0.9 promised here.

    **Arguments:**

    - `radius`: the gates' radii, one for both or a pair `(r_1, r_2)` (m).
    - `probability`: the promised probability $p \\in (0, 1)$ at each gate.
    - `w1`, `w2`: the waypoint weights of [`stochplan_jax.examples.robot`][].

    **Returns:**

    The [`stochplan_jax.Problem`][], with one bound per stage.
    """
    radii = np.broadcast_to(np.asarray(radius, dtype=float), (2,))
    bounds = tuple(
        (ChanceConstraint(np.array(_POSITION), centre, float(r), probability),)
        for centre, r in zip(ROBOT_GATE_CENTRES, radii, strict=True)
    )
    return _robot_problem(w1, w2, bounds)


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
    nonlinear: bool = False,
) -> Problem | NonlinearProblem:
    """A chemostat with a stochastic growth rate, linearised at a steady state (ours),
    or with `nonlinear=True` the Monod model itself.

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
    - `nonlinear`: return the nonlinear Monod model instead (a
      [`stochplan_jax.NonlinearProblem`][], see `_chemostat_nonlinear` below): in
      absolute coordinates, whose deviation problem at the steady state is this
      linearisation.

    **Returns:**

    The [`stochplan_jax.Problem`][] in the state $(x, s)$; with `nonlinear`, the
    [`stochplan_jax.NonlinearProblem`][] in $(X, S)$.
    """
    if not 0 < D_star < mu_max:
        raise ValueError(f"`D_star` must be in (0, mu_max) = (0, {mu_max}); got {D_star}.")
    values = dict(sigma=sigma, mu_max=mu_max, K_s=K_s, yield_=yield_, S_in=S_in, D_star=D_star, r=r)
    if nonlinear:
        return _chemostat_nonlinear(values, weight)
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


def _monod_growth(S, args):
    """The Monod growth rate $\\mu(S) = \\mu_{max} S / (K_s + S)$."""
    return args["mu_max"] * S / (args["K_s"] + S)


def _chemostat_drift(t, x, u, args):
    """$(\\mu(S) X - D X,\\ D (S_{in} - S) - \\mu(S) X / Y)$ at $x = (X, S)$, $u = D$."""
    X, S = x[0], x[1]
    mu, D = _monod_growth(S, args), u[0]
    return jnp.stack([mu * X - D * X, D * (args["S_in"] - S) - mu * X / args["yield_"]])


def _chemostat_diffusion(t, x, u, args):
    """The growth-rate noise $\\sigma \\mu(S) X\\,(1, -1/Y)$ as an `(2, 1)` column."""
    X, S = x[0], x[1]
    share = jnp.stack([jnp.ones_like(X), -1.0 / args["yield_"] * jnp.ones_like(X)])
    return (args["sigma"] * _monod_growth(S, args) * X * share)[:, None]


def _chemostat_cost(t, x, u, args):
    """$r (D - D^*)^2$."""
    return args["r"] * (u[0] - args["D_star"]) ** 2


def _chemostat_nonlinear(values: dict, weight: float) -> NonlinearProblem:
    """The chemostat of [`stochplan_jax.examples.chemostat`][] as the nonlinear Monod
    model itself, in absolute coordinates (`chemostat(nonlinear=True)`).

    State $(X, S)$ (biomass, substrate, g/L) from the steady state $(X^*, S^*)$ of
    $D^*$, control the dilution rate $D$ (1/h):

    $dX = (\\mu(S) X - D X)\\,dt + \\sigma \\mu(S) X\\,dZ$,
    $dS = (D (S_{in} - S) - \\mu(S) X / Y)\\,dt - \\sigma \\mu(S) X / Y\\,dZ$,

    with $\\mu(S) = \\mu_{max} S / (K_s + S)$ (one Brownian motion: the diffusion is the
    `(2, 1)` column $\\sigma \\mu(S) X (1, -1/Y)$). The running cost is
    $r (D - D^*)^2$; stage 1 ($[0, 12]$ h) constrains $E\\{X(12)\\} = X^* - 1$ and stage
    2 ($[12, 24]$ h) $E\\{X(24)\\} = X^*$, each penalising the biomass's variance with
    weight `weight`. Its deviation problem at the steady state (the nominal $D = D^*$,
    [`stochplan_jax.examples.chemostat_start`][]) is `chemostat`'s linearisation: the
    same $A$, $B$, $G$, $G_0$, cost and targets, in the deviations $(X - X^*, S - S^*)$.
    The model's parameters are the problem's `args` (a dict of arrays, so that
    `jax.grad` of a converged value reaches them).

    **Arguments:**

    - `values`: `sigma`, `mu_max`, `K_s`, `yield_`, `S_in`, `D_star`, `r` by name, as
      for [`stochplan_jax.examples.chemostat`][] (checked there).
    - `weight`: the variance-penalty weight at both waypoints.

    **Returns:**

    The [`stochplan_jax.NonlinearProblem`][], state $(X, S)$, control $D$.
    """
    names = ("mu_max", "K_s", "yield_", "S_in", "D_star")
    X, S = _chemostat_operating_point(*(values[k] for k in names))
    x0 = jnp.array([X, S])
    args = {name: jnp.asarray(v, x0.dtype) for name, v in values.items()}
    stages = [
        NonlinearStage(
            t1,
            _chemostat_drift,
            _chemostat_diffusion,
            _chemostat_cost,
            constraint=Constraint([[1.0, 0.0]], [target]),
            penalty=Penalty(weight),
        )
        for t1, target in ((12.0, X - 1.0), (24.0, X))
    ]
    return NonlinearProblem(x0, stages, m=1, args=args)


def chemostat_start(knots_per_stage: int = 33, D_star: float = 0.3):
    """The natural warm start of `chemostat(nonlinear=True)`: the
    constant dilution rate $D^*$, which holds the steady state.

    `solve_nonlinear(problem, nominal=chemostat_start(), max_iterations=0)` is the
    linearised plan ([`stochplan_jax.examples.chemostat`][]'s, as a
    [`stochplan_jax.NonlinearPlan`][] to simulate on the nonlinear SDE); with the default
    `max_iterations` it is the iteration's first nominal.

    **Arguments:**

    - `knots_per_stage`: the knots per stage, as for `solve_nonlinear`.
    - `D_star`: the steady-state dilution rate (1/h).

    **Returns:**

    The nominal control at the knots, shape `(2, knots_per_stage, 1)`.
    """
    return jnp.full((2, knots_per_stage, 1), float(D_star))


# The 3-stock market of `portfolio` (ours; plausible, not fitted to data): a riskless
# rate of 3%/year, mean returns 7, 10 and 13%/year, volatilities 15, 21 and 31%/year
# with correlations 0.29 (1-2), 0.16 (1-3) and 0.29 (2-3). Row i of `sigma` is stock i's
# loading on the three Brownian motions (lower triangular: a Cholesky-like factor).
PORTFOLIO_MARKET = {
    "r": 0.03,
    "b": (0.07, 0.10, 0.13),
    "sigma": ((0.15, 0.0, 0.0), (0.06, 0.20, 0.0), (0.05, 0.08, 0.30)),
    "T": 3.0,
    "x0": 1.0,
}


def _market(r, b, sigma) -> tuple[np.ndarray, np.ndarray, float]:
    """`(b, sigma, kappa)`, checked: $\\kappa = (b - r1)^T (\\sigma\\sigma^T)^{-1} (b - r1)$."""
    b, sigma = np.asarray(b, dtype=float), np.asarray(sigma, dtype=float)
    if b.ndim != 1 or b.shape[0] == 0:
        raise ValueError(f"`b` must be a vector (m,) of mean returns; got shape {b.shape}.")
    m = b.shape[0]
    if sigma.ndim != 2 or sigma.shape[0] != m:
        raise ValueError(
            f"`sigma` must be (m, d) = ({m}, d) to match `b` {b.shape} (row i: stock i's "
            f"volatility loadings); got {sigma.shape}."
        )
    cov = sigma @ sigma.T
    if np.linalg.matrix_rank(cov) < m:
        raise ValueError(
            f"`sigma sigma^T` must be nonsingular (no redundant stock); got rank "
            f"{np.linalg.matrix_rank(cov)} for m = {m}."
        )
    excess = b - r
    return b, sigma, float(excess @ np.linalg.solve(cov, excess))


def _market_arguments(market: dict) -> tuple:
    """The market's arguments `(r, b, sigma, T, x0)` from keywords, defaults filled in.

    **Arguments:**

    - `market`: keyword arguments among `r`, `b`, `sigma`, `T`, `x0`, as for
      [`stochplan_jax.examples.portfolio`][]; those not given take the values of
      `PORTFOLIO_MARKET`.

    **Returns:**

    The tuple `(r, b, sigma, T, x0)`.
    """
    unknown = [name for name in market if name not in PORTFOLIO_MARKET]
    if unknown:
        raise TypeError(
            f"The market's keywords are {', '.join(map(repr, PORTFOLIO_MARKET))}; got "
            f"{', '.join(map(repr, unknown))}."
        )
    return tuple(market.get(name, default) for name, default in PORTFOLIO_MARKET.items())


def portfolio(
    r: float = PORTFOLIO_MARKET["r"],
    b=PORTFOLIO_MARKET["b"],
    sigma=PORTFOLIO_MARKET["sigma"],
    T: float = PORTFOLIO_MARKET["T"],
    x0: float = PORTFOLIO_MARKET["x0"],
    z: float = 1.3,
    z_mid: float | None = None,
) -> Problem:
    """The continuous-time mean-variance portfolio of Zhou and Li (2000), in our 3-stock market.

    Wealth $x$ is held in a riskless asset (rate $r$) and $m$ stocks with mean returns
    $b$ and volatility matrix $\\sigma$ (`(m, d)`; stock $i$ moves by
    $b_i\\,dt + \\sigma_i\\,dW$). The control $u$ is the amount held in each stock
    (shorting and borrowing allowed), so

    $dx = (r x + (b - r\\mathbf{1})^T u)\\,dt + u^T \\sigma\\,dW$:

    one state, $A = r$, $B = (b - r\\mathbf{1})^T$, and the noise is control-dependent,
    $H_j = \\sigma_j$ (row $j$ of $\\sigma$ as a $1 \\times d$ matrix), with no state
    noise. The task: minimise $\\mathrm{Var}\\,x(T)$ subject to $E\\{x(T)\\} = z$; as a
    stage, the constraint $E\\{x(T)\\} = z$ with the penalty $|x(T) - z|^2$ (weight 1) and
    no running cost ($Q = 0$, $R = 0$: the control-noise term
    $\\Lambda(P) = P \\sigma\\sigma^T$ makes the control weight positive definite).
    [`stochplan_jax.examples.portfolio_frontier`][] gives the optimal variance in closed
    form.

    With `z_mid`, a second waypoint $E\\{x(T/2)\\} = z_{mid}$ (a constraint, no penalty)
    comes first; stagewise (the default reading of `solve`), the final target then holds
    given $x(T/2)$, which the single-target closed form does not cover.

    **Arguments:**

    - `r`: the riskless rate (1/year).
    - `b`: the stocks' mean returns, `(m,)` (1/year).
    - `sigma`: the volatility matrix, `(m, d)`, with $\\sigma\\sigma^T$ nonsingular.
    - `T`: the horizon (years).
    - `x0`: the initial wealth.
    - `z`: the target of the expected terminal wealth.
    - `z_mid`: the target of $E\\{x(T/2)\\}$, or None for the single-target problem.

    **Returns:**

    The [`stochplan_jax.Problem`][], state $x$ (wealth), controls $u$ (amounts in each
    stock).
    """
    return _portfolio_problem(r, b, sigma, T, x0, z, z_mid, ())


def _portfolio_problem(r, b, sigma, T, x0, z, z_mid, bounds) -> Problem:
    """The problem of [`stochplan_jax.examples.portfolio`][], `bounds` on its last stage."""
    b, sigma, _ = _market(r, b, sigma)
    if not T > 0:
        raise ValueError(f"`T` must be > 0; got {T}.")
    m = b.shape[0]
    dynamics = {
        "A": [[r]],
        "B": (b - r)[None, :],
        "H": sigma[:, None, :],  # H[j]: the 1 x d noise row that u_j scales
        "R": np.zeros((m, m)),  # no running cost: Var x(T) alone
    }
    final = Stage(
        T, constraint=Constraint([[1.0]], [z]), penalty=Penalty(1.0), bounds=bounds, **dynamics
    )
    stages = (final,)
    if z_mid is not None:
        stages = (Stage(T / 2, constraint=Constraint([[1.0]], [z_mid]), **dynamics), final)
    return Problem(jnp.array([float(x0)]), 0.0, stages)


def portfolio_frontier(
    z,
    r: float = PORTFOLIO_MARKET["r"],
    b=PORTFOLIO_MARKET["b"],
    sigma=PORTFOLIO_MARKET["sigma"],
    T: float = PORTFOLIO_MARKET["T"],
    x0: float = PORTFOLIO_MARKET["x0"],
    z_mid=None,
) -> tuple[np.ndarray, float]:
    """The minimal terminal variance of [`stochplan_jax.examples.portfolio`][], in closed form.

    Zhou and Li (2000):
    $\\mathrm{Var}\\,x(T) = \\frac{e^{-\\kappa T}}{1 - e^{-\\kappa T}} (z - x_0 e^{rT})^2$ with
    $\\kappa = (b - r\\mathbf{1})^T (\\sigma\\sigma^T)^{-1} (b - r\\mathbf{1})$: the efficient
    frontier, a straight line in (standard deviation, mean). With `z_mid` (the stagewise
    two-waypoint problem), the same formula on each half $h = T/2$ composes: with
    $c = e^{-\\kappa h} / (1 - e^{-\\kappa h})$,
    $\\mathrm{Var}\\,x(T) = c\\,[c\\,e^{rT} (z_{mid} - x_0 e^{rh})^2 + (z_{mid} e^{rh} - z)^2]$.

    **Arguments:**

    - `z`: the targets of $E\\{x(T)\\}$ (a scalar or an array).
    - `r`, `b`, `sigma`, `T`, `x0`: the market, as for
      [`stochplan_jax.examples.portfolio`][].
    - `z_mid`: the targets of $E\\{x(T/2)\\}$ (broadcast with `z`), or None.

    **Returns:**

    `(variance, kappa)`: the minimal $\\mathrm{Var}\\,x(T)$ for each `z` (an array of the
    shape of `z`), and $\\kappa$.
    """
    _, _, kappa = _market(r, b, sigma)
    z = np.asarray(z, dtype=float)
    if z_mid is None:
        variance = np.exp(-kappa * T) / (-np.expm1(-kappa * T)) * (z - x0 * np.exp(r * T)) ** 2
        return np.asarray(variance), kappa
    h = T / 2
    c = np.exp(-kappa * h) / (-np.expm1(-kappa * h))
    z_mid = np.asarray(z_mid, dtype=float)
    first = c * np.exp(r * T) * (z_mid - x0 * np.exp(r * h)) ** 2
    return np.asarray(c * (first + (z_mid * np.exp(r * h) - z) ** 2)), kappa


def portfolio_shortfall_target(level: float = 0.9, epsilon: float = 0.05, **market) -> float:
    """The largest target on the efficient frontier whose plan Cantelli's inequality
    guarantees $P(x(T) \\le \\text{level}) \\le \\epsilon$.

    With the mean pinned at $z$, Cantelli gives $P(x(T) \\le \\text{level}) \\le
    \\epsilon$ when $\\mathrm{Var}\\,x(T) \\le \\frac{\\epsilon}{1 - \\epsilon}
    (z - \\text{level})^2$. The efficient plan's standard deviation is
    $c\\,(z - x_0 e^{rT})$ with $c^2 = e^{-\\kappa T} / (1 - e^{-\\kappa T})$
    ([`stochplan_jax.examples.portfolio_frontier`][]), and no plan with $E\\{x(T)\\} = z$
    has less; so the guarantee holds for the targets $z \\le z_{max}$ with
    $c\\,(z_{max} - x_0 e^{rT}) = s\\,(z_{max} - \\text{level})$, $s^2 = \\epsilon / (1 -
    \\epsilon)$ (and for every target above the level where $c \\le s$).

    **Arguments:**

    - `level`: the shortfall level, below the riskless wealth $x_0 e^{rT}$.
    - `epsilon`: the shortfall probability allowed, in $(0, 1)$.
    - `market`: keyword arguments `r`, `b`, `sigma`, `T`, `x0`, the market of
      [`stochplan_jax.examples.portfolio`][] (default: its own).

    **Returns:**

    $z_{max}$ (`inf` where $c \\le s$).
    """
    r, b, sigma, T, x0 = _market_arguments(market)
    _, _, kappa = _market(r, b, sigma)
    if not 0 < epsilon < 1:
        raise ValueError(f"`epsilon` must be in (0, 1); got {epsilon}.")
    riskless = x0 * np.exp(r * T)
    if not level < riskless:
        raise ValueError(
            f"`level` must be below the riskless wealth x0 e^(rT) = {riskless:.6g} (a "
            f"shortfall the riskless plan avoids); got {level}."
        )
    c = np.sqrt(np.exp(-kappa * T) / -np.expm1(-kappa * T))
    s = np.sqrt(epsilon / (1 - epsilon))
    if c <= s:
        return float("inf")
    return float((c * riskless - s * level) / (c - s))


def portfolio_shortfall(
    level: float = 0.9, epsilon: float = 0.05, z: float | None = None, **market
) -> Problem:
    """The portfolio of [`stochplan_jax.examples.portfolio`][] with a shortfall constraint
    on its terminal wealth: $P(x(T) \\le \\text{level}) \\le \\epsilon$.

    A Cantelli [`stochplan_jax.ChanceConstraint`][] at $T$ (the example's only
    waypoint, $T = 3$ years by default), whose constraint pins $E\\{x(T)\\} = z$:
    `ChanceConstraint([[1]], [z], radius=z - level, probability=1 - epsilon,
    bound="cantelli")`, the bound $\\mathrm{Var}\\,x(T) \\le \\frac{\\epsilon}{1 -
    \\epsilon} (z - \\text{level})^2$, a guarantee for any distribution. The objective
    is $\\mathrm{Var}\\,x(T)$ itself, so the bound does not move the plan: the efficient
    plan of target $z$ meets it (an inactive bound, multiplier 0) or no plan does
    (`solve` raises: the bound is infeasible). The constraint selects targets, those up
    to [`stochplan_jax.examples.portfolio_shortfall_target`][]; the default `z` is that
    largest target less $10^{-3}$, where the bound is just inactive (a target exactly at
    it leaves no policy that meets the bound strictly).

    **Arguments:**

    - `level`: the shortfall level (below $x_0 e^{rT}$).
    - `epsilon`: the shortfall probability allowed, in $(0, 1)$.
    - `z`: the target of $E\\{x(T)\\}$, above `level`; None: the largest admissible
      target less $10^{-3}$.
    - `market`: keyword arguments `r`, `b`, `sigma`, `T`, `x0`, as for
      [`stochplan_jax.examples.portfolio_shortfall_target`][].

    **Returns:**

    The [`stochplan_jax.Problem`][], one stage with one bound.
    """
    r, b, sigma, T, x0 = _market_arguments(market)
    if z is None:
        z_max = portfolio_shortfall_target(level, epsilon, **market)
        if not np.isfinite(z_max):
            raise ValueError(
                "Every target above `level` meets the shortfall constraint in this market: "
                "give `z`."
            )
        z = z_max - 1e-3
    if not z > level:
        raise ValueError(
            f"`z` must be above `level` = {level} (the mean above the shortfall); got {z}."
        )
    z = float(z)
    tail = ChanceConstraint([[1.0]], [z], z - level, 1.0 - epsilon, bound="cantelli")
    return _portfolio_problem(r, b, sigma, T, x0, z, None, (tail,))


def portfolio_shortfall_probability(level: float, z, **market) -> np.ndarray:
    """The exact probability $P(x(T) \\le \\text{level})$ under the efficient plan of
    target $z$ (ours).

    As for [`stochplan_jax.examples.portfolio_hit_probability`][], $x(T) = \\gamma -
    e^{rT} D(T)$ with $\\gamma = (z - x_0 e^{(r - \\kappa)T}) / (1 - e^{-\\kappa T})$ and
    $\\log D(T)$ normal with mean $\\log(\\gamma e^{-rT} - x_0) - \\frac32 \\kappa T$ and
    variance $\\kappa T$; so $P(x(T) \\le L) = 1 - \\Phi((\\log(e^{-rT}(\\gamma - L)) -
    \\log(\\gamma e^{-rT} - x_0) + \\frac32 \\kappa T) / \\sqrt{\\kappa T})$ for $L <
    \\gamma$.

    **Arguments:**

    - `level`: the level $L$.
    - `z`: the targets of $E\\{x(T)\\}$, above $x_0 e^{rT}$ (a scalar or an array).
    - `market`: keyword arguments `r`, `b`, `sigma`, `T`, `x0`, as for
      [`stochplan_jax.examples.portfolio_shortfall_target`][].

    **Returns:**

    The probability for each `z` (an array of the shape of `z`).
    """
    from scipy.special import ndtr

    r, b, sigma, T, x0 = _market_arguments(market)
    _, _, kappa = _market(r, b, sigma)
    z = np.asarray(z, dtype=float)
    gamma = (z - x0 * np.exp((r - kappa) * T)) / (-np.expm1(-kappa * T))
    gap = np.clip(gamma - level, 1e-300, None)
    s = np.sqrt(kappa * T)
    u = (np.log(np.exp(-r * T) * gap) - np.log(gamma * np.exp(-r * T) - x0) + 1.5 * kappa * T) / s
    return np.asarray(np.where(level < gamma, 1.0 - ndtr(u), 1.0))


def portfolio_best_mid(
    z,
    r: float = PORTFOLIO_MARKET["r"],
    b=PORTFOLIO_MARKET["b"],
    sigma=PORTFOLIO_MARKET["sigma"],
    T: float = PORTFOLIO_MARKET["T"],
    x0: float = PORTFOLIO_MARKET["x0"],
) -> np.ndarray:
    """The intermediate target $z_{mid}$ that minimises the stagewise two-waypoint variance.

    Minimising the composed variance of [`stochplan_jax.examples.portfolio_frontier`][]
    over $z_{mid}$ gives $z_{mid}^* = q\\,x_0 e^{rh} + (1 - q)\\,z e^{-rh}$ with
    $q = e^{-\\kappa h}$, $h = T/2$, and the variance
    $\\frac{e^{-\\kappa T}}{1 - e^{-\\kappa h}} (z - x_0 e^{rT})^2$: the single-target
    variance times $1 + e^{-\\kappa h}$ (the stagewise reading fixes the final mean given
    $x(T/2)$, a stronger requirement).

    **Arguments:**

    - `z`: the targets of $E\\{x(T)\\}$.
    - `r`, `b`, `sigma`, `T`, `x0`: the market.

    **Returns:**

    $z_{mid}^*$ for each `z`.
    """
    _, _, kappa = _market(r, b, sigma)
    h = T / 2
    q = np.exp(-kappa * h)
    z = np.asarray(z, dtype=float)
    return np.asarray(q * x0 * np.exp(r * h) + (1 - q) * z * np.exp(-r * h))


def portfolio_hit_probability(kappa: float, T: float) -> float:
    """The probability that the efficient strategy's discounted wealth reaches the
    discounted target, $e^{-rt} x(t) \\ge e^{-rT} z$ for some $t \\le T$ (ours).

    Under the efficient feedback the distance $D(t) = e^{-rt}(\\gamma e^{-r(T-t)} - x(t))$
    to the strategy's bliss point $\\gamma$ is a geometric Brownian motion,
    $dD = -\\kappa D\\,dt - D\\,\\theta^T dW$ with $|\\theta|^2 = \\kappa$, and the target is
    reached when $D$ has fallen by the factor $e^{-\\kappa T}$, whatever $z > x_0 e^{rT}$.
    The first-passage law of a drifted Brownian motion then gives
    $\\Phi(\\tfrac12\\sqrt{\\kappa T}) + e^{3\\kappa T}\\,\\Phi(-\\tfrac52\\sqrt{\\kappa T})$,
    continuously monitored. Its minimum over $\\kappa T$ is 0.8105 (at $\\kappa T = 0.587$),
    above the universal bound 0.8072 of Li and Zhou (2006).

    **Arguments:**

    - `kappa`: $\\kappa$ of the market (from [`stochplan_jax.examples.portfolio_frontier`][]).
    - `T`: the horizon.

    **Returns:**

    The probability.
    """
    from scipy.special import ndtr

    s = float(np.sqrt(kappa * T))
    return float(ndtr(0.5 * s) + np.exp(3 * kappa * T) * ndtr(-2.5 * s))


class _DiscountedExcess(eqx.Module):
    """`fn(t, x)` of `portfolio_target_hit`: $e^{-rt} x - e^{-rT} z_k$ for each target.

    All fields are static: a functional is part of the compiled Monte Carlo program's
    identity, so one built for the same targets reuses it.
    """

    r: float = eqx.field(static=True)
    levels: tuple[float, ...] = eqx.field(static=True)

    def __call__(self, t, x):
        return jnp.exp(-self.r * t) * x[0] - jnp.asarray(self.levels, x.dtype)


def portfolio_target_hit(z, r: float = PORTFOLIO_MARKET["r"], T: float = PORTFOLIO_MARKET["T"]):
    """The path functional "the discounted wealth reached the discounted target by $T$".

    An [`stochplan_jax.Event`][] whose value is, per path, one indicator per target
    $z_k$: $e^{-rt} x(t) > e^{-rT} z_k$ at some grid time $t \\le T$. Its Monte Carlo
    mean is the hitting probability of
    [`stochplan_jax.examples.portfolio_hit_probability`][], discretely monitored (lower
    by $O(\\sqrt{dt})$). One functional for several targets lets the runs of a frontier
    share one compiled program: read entry $k$ in the run for $z_k$.

    **Arguments:**

    - `z`: the targets (a scalar or a sequence).
    - `r`, `T`: the riskless rate and the horizon.

    **Returns:**

    The [`stochplan_jax.Event`][], of value shape `(len(z),)`.
    """
    levels = tuple(float(v) * float(np.exp(-r * T)) for v in np.atleast_1d(z))
    return Event(_DiscountedExcess(float(r), levels))


class Example(eqx.Module):
    """A worked example: its problem and the metadata to label and draw it.

    **Fields:**

    - `problem`: the [`stochplan_jax.Problem`][] (the unicycle's: a
      [`stochplan_jax.NonlinearProblem`][]).
    - `name`, `title`: a short name (`"robot"`) and a title naming its source.
    - `time_unit`: the unit of $t$.
    - `state_labels`, `control_labels`: a label with unit for each physical state and
      control (the model's plus its offset).
    - `state_offset`, `control_offset`: what to add to the model's state and control to
      get the physical quantity (the chemostat's operating point; zeros elsewhere).
      The properties `state_names` and `control_names` name the model's own components.
    - `dt`: the Euler–Maruyama step the demo uses (small enough that its O(dt) bias is
      below the Monte Carlo error at $10^4$ paths).
    - `walls`: the map's walls as polylines `((x, y), ...)` (the robot; empty elsewhere).
    - `note`: what a reader of its Monte Carlo numbers should know (may be empty).
    """

    problem: Problem | NonlinearProblem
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

    @property
    def state_names(self) -> tuple[str, ...]:
        """A name for each component of the model's own state, which is what a plan's
        means and covariances are about: the label where the offset is zero, the
        deviation from the operating point elsewhere (`biomass X - 4.85 (g/L)`)."""
        return tuple(map(_deviation, self.state_labels, self.state_offset))

    @property
    def control_names(self) -> tuple[str, ...]:
        """As `state_names`, for the model's control (`dilution rate D - 0.3 (1/h)`)."""
        return tuple(map(_deviation, self.control_labels, self.control_offset))


def _deviation(label: str, offset) -> str:
    """`label` of a physical quantity, as the model's deviation from `offset`."""
    if offset == 0:
        return label
    head, paren, unit = label.rpartition(" (")
    if not (paren and head and label.endswith(")")):  # no unit to keep at the end
        head, unit = label, ""
    sign = "-" if offset > 0 else "+"
    return f"{head} {sign} {abs(offset):.4g}" + (f" ({unit}" if unit else "")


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


# the robot's and the gates' time unit, labels, origins, Monte Carlo step and corridor
_ROBOT_LABELS = (
    "s",
    ("x position (m)", "x velocity (m/s)", "y position (m)", "y velocity (m/s)"),
    ("u1, x acceleration (m/s^2)", "u2, y acceleration (m/s^2)"),
    (0.0,) * 4,
    (0.0,) * 2,
    1e-3,
    robot_corridor(),
)


def example(name: str, **params) -> Example:
    """A worked example with its metadata, by name.

    **Arguments:**

    - `name`: `"robot"`, `"gates"`, `"investment"`, `"chemostat"`, `"portfolio"` or
      `"unicycle"` (a nonlinear problem).
    - `params`: keyword arguments of that builder ([`stochplan_jax.examples.robot`][],
      [`stochplan_jax.examples.robot_gates`][],
      [`stochplan_jax.examples.investment`][], [`stochplan_jax.examples.chemostat`][],
      [`stochplan_jax.examples.portfolio`][], [`stochplan_jax.examples.unicycle`][]).

    **Returns:**

    The [`stochplan_jax.examples.Example`][].
    """
    if name == "robot":
        return Example(robot(**params), "robot", "mobile robot (paper Sec. 4)", *_ROBOT_LABELS)
    if name == "gates":
        return Example(
            robot_gates(**params),
            "gates",
            "mobile robot through gates: a chance constraint at each waypoint (paper Sec. 4; ours)",
            *_ROBOT_LABELS,
            note=(
                "Markov's inequality guarantees each gate's probability for any "
                "distribution, so it is conservative: the Monte Carlo probabilities lie "
                "above the promised ones. Solved in the precommitted formulation, where "
                "the bounds' multipliers are exact (docs/bounds.md)."
            ),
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
            1e-3,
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
    if name == "portfolio":
        problem = portfolio(**params)
        m = problem.stages[0].m
        return Example(
            problem,
            "portfolio",
            "mean-variance portfolio (Zhou & Li 2000; our 3-stock market)",
            "years",
            ("x, wealth",),
            tuple(f"u{j + 1}, amount in stock {j + 1}" for j in range(m)),
            (0.0,),
            (0.0,) * m,
            1e-3,
            note=(
                "The hitting probability is discretely monitored on the Euler grid, so it "
                "lies below the continuous-time value by O(sqrt(dt)); the variances carry "
                "the Euler scheme's O(dt) bias."
            ),
        )
    if name == "unicycle":
        return Example(
            unicycle(**params),
            "unicycle",
            "unicycle with slip proportional to its speed (ours; nonlinear)",
            "s",
            ("x position p_x (m)", "y position p_y (m)", "heading theta (rad)"),
            ("speed v (m/s)", "turn rate omega (rad/s)"),
            (0.0,) * 3,
            (0.0,) * 2,
            1e-3,
            note=(
                "The nominal is noise-free and sits on the waypoints; the mean of the "
                "nonlinear SDE misses them at second order in the noise, which "
                "`correct_mean` removes by shifting the targets."
            ),
        )
    raise ValueError(
        "`name` must be one of 'robot', 'gates', 'investment', 'chemostat', 'portfolio', "
        f"'unicycle'; got {name!r}."
    )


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


# the unicycle's waypoints: (t_k, (p_x, p_y)), those of tests/test_nonlinear.py
UNICYCLE_WAYPOINTS = ((1.0, (1.0, 0.5)), (2.0, (1.5, 1.5)), (3.0, (2.5, 1.5)))


def _unicycle_drift(t, x, u, args):
    """$(v \\cos\\theta, v \\sin\\theta, \\omega)$ at $x = (p_x, p_y, \\theta)$,
    $u = (v, \\omega)$."""
    return jnp.stack([u[0] * jnp.cos(x[2]), u[0] * jnp.sin(x[2]), u[1]])


def _unicycle_diffusion(t, x, u, args):
    """Slip proportional to the speed: $\\sigma v$ times the lateral direction
    $(-\\sin\\theta, \\cos\\theta, 0)$ (noise 1) and the heading $(0, 0, 1)$ (noise 2)."""
    sin, cos = jnp.sin(x[2]), jnp.cos(x[2])
    zero, one = jnp.zeros_like(sin), jnp.ones_like(sin)
    directions = jnp.array([[-sin, zero], [cos, zero], [zero, one]])
    return args["sigma"] * u[0] * directions


def _unicycle_cost(t, x, u, args):
    """$|u|^2 = v^2 + \\omega^2$."""
    return u @ u


def unicycle(sigma: float = 0.05, weight: float = 1.0) -> NonlinearProblem:
    """A unicycle through three position waypoints, with slip proportional to its speed
    (ours).

    State $(p_x, p_y, \\theta)$ (position in m, heading in rad) from rest at the origin
    heading along $x$, control $(v, \\omega)$ (speed in m/s, turn rate in rad/s):

    $dp_x = v \\cos\\theta\\,dt - \\sigma v \\sin\\theta\\,dZ_1$,
    $dp_y = v \\sin\\theta\\,dt + \\sigma v \\cos\\theta\\,dZ_1$,
    $d\\theta = \\omega\\,dt + \\sigma v\\,dZ_2$:

    the wheels slip sideways (noise 1, across the direction of travel) and the heading
    wanders (noise 2), both with an intensity proportional to the speed, so that a
    unicycle at rest does not move. Per metre travelled at speed $v$ the lateral
    displacement gains the variance $\\sigma^2 v$ (m$^2$) and the heading $\\sigma^2 v$
    (rad$^2$). The running cost is $|u|^2 = v^2 + \\omega^2$; stage $k$ ends at
    $t_k = k$ s ($k = 1, 2, 3$) with the constraint $E\\{(p_x, p_y)(t_k)\\} =$
    `UNICYCLE_WAYPOINTS[k]`, $(1, 0.5)$, $(1.5, 1.5)$, $(2.5, 1.5)$ (the deterministic
    unicycle of `tests/test_nonlinear.py`), and the penalty $w |(p_x, p_y)(t_k) -
    \\text{waypoint}|^2$, its variance. The noise intensity is the problem's `args`
    (`{"sigma": ...}`). The natural warm start is straight ahead at unit speed,
    [`stochplan_jax.examples.unicycle_start`][].

    **Arguments:**

    - `sigma`: the slip's intensity $\\sigma$ per unit speed (1/sqrt(m/s) for the
      heading, sqrt(s) for the lateral slip); 0: the deterministic unicycle.
    - `weight`: the variance-penalty weight $w$ at each waypoint (m$^{-2}$); 0: none.

    **Returns:**

    The [`stochplan_jax.NonlinearProblem`][], state $(p_x, p_y, \\theta)$, controls
    $(v, \\omega)$.
    """
    position = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    penalty = Penalty(weight) if weight != 0 else None
    stages = [
        NonlinearStage(
            t1,
            _unicycle_drift,
            _unicycle_diffusion,
            _unicycle_cost,
            constraint=Constraint(position, waypoint),
            penalty=penalty,
        )
        for t1, waypoint in UNICYCLE_WAYPOINTS
    ]
    x0 = jnp.zeros(3)
    return NonlinearProblem(x0, stages, m=2, args={"sigma": jnp.asarray(sigma, x0.dtype)})


def unicycle_start(knots_per_stage: int = 33):
    """The natural warm start of [`stochplan_jax.examples.unicycle`][]: straight ahead
    at unit speed, $(v, \\omega) = (1, 0)$, on every knot.

    **Arguments:**

    - `knots_per_stage`: the knots per stage, as for `solve_nonlinear`.

    **Returns:**

    The nominal control at the knots, shape `(3, knots_per_stage, 2)`.
    """
    return jnp.broadcast_to(jnp.array([1.0, 0.0]), (len(UNICYCLE_WAYPOINTS), knots_per_stage, 2))
