"""Direct transcriptions of the nonlinear test problems in CasADi, solved by IPOPT:
independent of the library (no code of it), for tests/test_nonlinear.py and
benchmarks/nonlinear.py."""

import numpy as np


def unicycle_ipopt(M: int, jumps: bool, gates):
    """min int |u|^2 dt over the unicycle through the gates, in CasADi: multiple shooting
    with one RK4 step per interval (h = 1/M), the control piecewise linear between knots
    (continuous, or with a knot of its own on each side of a gate where `jumps`), the
    exact integral of a piecewise-linear control's square. Returns the IPOPT solver, the
    start (the planner's: speed 1, turn rate 0, the state of that open loop) and the
    number of variables. `gates`: `[(t_k, (p_x, p_y)), ...]` at whole seconds."""
    import casadi as ca

    h, K = 1.0 / M, int(round(gates[-1][0] * M))
    x, a, b = ca.SX.sym("x", 3), ca.SX.sym("a", 2), ca.SX.sym("b", 2)

    def rate(x, u):
        return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])

    mid = 0.5 * (a + b)
    k1 = rate(x, a)
    k2 = rate(x + h / 2 * k1, mid)
    k3 = rate(x + h / 2 * k2, mid)
    k4 = rate(x + h * k3, b)
    rk4 = ca.Function("rk4", [x, a, b], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    X = ca.SX.sym("X", 3, K + 1)
    if jumps:  # each stage's own knots: the control may jump at a gate
        Us = [ca.SX.sym(f"U{k}", 2, M + 1) for k in range(len(gates))]
        U = ca.horzcat(*Us)
        left, right = ca.horzcat(*(u[:, :-1] for u in Us)), ca.horzcat(*(u[:, 1:] for u in Us))
    else:
        U = ca.SX.sym("U", 2, K + 1)
        left, right = U[:, :-1], U[:, 1:]
    gaps = rk4.map(K)(X[:, :-1], left, right) - X[:, 1:]
    gates = [X[:2, int(round(t * M))] - ca.DM(g) for t, g in gates]
    g = ca.vertcat(X[:, 0], ca.vec(gaps), *gates)
    J = h / 3 * ca.sum1(ca.sum2(left**2 + left * right + right**2))
    z = ca.vertcat(ca.vec(X), ca.vec(U))
    options = {"ipopt.tol": 1e-12, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("unicycle", "ipopt", {"x": z, "f": J, "g": g}, options)
    t = np.arange(K + 1) * h
    X0 = np.stack([t, np.zeros_like(t), np.zeros_like(t)])
    U0 = np.stack([np.ones(U.shape[1]), np.zeros(U.shape[1])])
    return solver, np.concatenate([X0.ravel(order="F"), U0.ravel(order="F")]), z.shape[0]
