"""Direct transcriptions of the nonlinear test problems in CasADi, solved by IPOPT:
independent of the library (no code of it), for tests/test_nonlinear.py and
benchmarks/nonlinear.py."""

import numpy as np


def ipopt_transcription(name: str, rate, n: int, m: int, x0, waypoints, M: int, jumps: bool, start):
    """min int |u|^2 dt over `x' = rate(x, u)` from `x0` through the waypoints, in CasADi:
    multiple shooting with one RK4 step per interval (h = 1/M), the control piecewise
    linear between knots (continuous, or with a knot of its own on each side of a
    waypoint where `jumps`), the exact integral of a piecewise-linear control's square.

    `rate(x, u)`: CasADi expressions; `waypoints`: `[(t_k, C_k, target_k), ...]` at whole
    multiples of h, each an equality `C_k x(t_k) = target_k`; `start(t)`: the start's
    state and control at the grid's times `t`, arrays `(n, len(t))` and `(m, len(t))`.
    Returns the IPOPT solver, the start and the number of variables."""
    import casadi as ca

    h, K = 1.0 / M, int(round(waypoints[-1][0] * M))
    x, a, b = ca.SX.sym("x", n), ca.SX.sym("a", m), ca.SX.sym("b", m)
    mid = 0.5 * (a + b)
    k1 = rate(x, a)
    k2 = rate(x + h / 2 * k1, mid)
    k3 = rate(x + h / 2 * k2, mid)
    k4 = rate(x + h * k3, b)
    rk4 = ca.Function("rk4", [x, a, b], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    X = ca.SX.sym("X", n, K + 1)
    if jumps:  # each stage's own knots: the control may jump at a waypoint
        bounds = [0] + [int(round(t * M)) for t, _, _ in waypoints]
        Us = [
            ca.SX.sym(f"U{k}", m, hi - lo + 1)
            for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))
        ]
        U = ca.horzcat(*Us)
        left, right = ca.horzcat(*(u[:, :-1] for u in Us)), ca.horzcat(*(u[:, 1:] for u in Us))
    else:
        U = ca.SX.sym("U", m, K + 1)
        left, right = U[:, :-1], U[:, 1:]
    gaps = rk4.map(K)(X[:, :-1], left, right) - X[:, 1:]
    ends = [
        ca.DM(np.atleast_2d(C)) @ X[:, int(round(t * M))] - ca.DM(target)
        for t, C, target in waypoints
    ]
    g = ca.vertcat(X[:, 0] - ca.DM(x0), ca.vec(gaps), *ends)
    J = h / 3 * ca.sum1(ca.sum2(left**2 + left * right + right**2))
    z = ca.vertcat(ca.vec(X), ca.vec(U))
    options = {"ipopt.tol": 1e-12, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol(name, "ipopt", {"x": z, "f": J, "g": g}, options)
    t = np.arange(K + 1) * h
    X0, _ = start(t)
    _, U0 = start(np.zeros(U.shape[1]))
    return solver, np.concatenate([X0.ravel(order="F"), U0.ravel(order="F")]), z.shape[0]


def unicycle_ipopt(M: int, jumps: bool, gates):
    """The unicycle x = (p_x, p_y, heading), u = (speed, turn rate) from the origin
    through position gates `[(t_k, (p_x, p_y)), ...]` at whole seconds, by
    [`ipopt_transcription`][], from the planner's start (speed 1, turn rate 0, the state
    of that open loop)."""
    import casadi as ca

    def rate(x, u):
        return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])

    def start(t):
        X = np.stack([t, np.zeros_like(t), np.zeros_like(t)])
        return X, np.stack([np.ones_like(t), np.zeros_like(t)])

    position = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    waypoints = [(t, position, np.asarray(g, float)) for t, g in gates]
    return ipopt_transcription("unicycle", rate, 3, 2, np.zeros(3), waypoints, M, jumps, start)


def pendulum_ipopt(M: int, jumps: bool, waypoints, damping: float):
    """The damped pendulum x = (angle, rate), u = torque, x' = (x_2, -sin x_1 - damping
    x_2 + u), from rest hanging down, through `waypoints` `[(t_k, C_k, target_k), ...]`,
    by [`ipopt_transcription`][], from the planner's start (no torque: at rest)."""
    import casadi as ca

    def rate(x, u):
        return ca.vertcat(x[1], -ca.sin(x[0]) - damping * x[1] + u[0])

    def start(t):
        return np.zeros((2, t.shape[0])), np.zeros((1, t.shape[0]))

    return ipopt_transcription("pendulum", rate, 2, 1, np.zeros(2), waypoints, M, jumps, start)
