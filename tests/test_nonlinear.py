"""The nonlinear planner (`solve_nonlinear`, notes §10): a linear model is its own
deviation problem, the deterministic unicycle meets an independent direct transcription
(scipy's SLSQP on a fine grid), and bad models are refused with the function and the
stage named."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import as_nonlinear, random_problem
from scipy.optimize import minimize
from transcriptions import pendulum_ipopt, unicycle_ipopt

import stochplan_jax as sp

jax.config.update("jax_enable_x64", True)

ROBOT = sp.examples.robot()


def _robot_as_nonlinear():
    """The paper's robot written as a nonlinear model: f = A x + B u, sigma = sum x_i G_i,
    l = |u|^2 (the robot's R = I)."""
    s1, s2 = ROBOT.stages
    A, B, G = np.asarray(s1.A), np.asarray(s1.B), np.asarray(s1.G)

    def drift(t, x, u, args):
        return A @ x + B @ u

    def diffusion(t, x, u, args):
        return jnp.einsum("i,ijk->jk", x, G)

    def cost(t, x, u, args):
        return u @ u

    stages = [
        sp.NonlinearStage(s.t1, drift, diffusion, cost, constraint=s.constraint, penalty=s.penalty)
        for s in (s1, s2)
    ]
    return sp.NonlinearProblem(ROBOT.x0, stages, m=2)


@pytest.mark.extended
def test_a_linear_model_is_its_own_deviation_problem():
    # the deviation problem around any nominal is the problem itself (the affine drift
    # c = f - dxbar/dt makes the linearisation exact), so the first iteration lands on
    # the optimum and the second changes the nominal control by the ODE tolerance only
    plan = sp.solve_nonlinear(_robot_as_nonlinear())
    assert plan.result == sp.RESULTS.successful
    assert plan.iterations == 2
    assert float(plan.history.step[2]) < 1e-8
    np.testing.assert_allclose(plan.value, sp.solve(ROBOT).value, rtol=1e-11)
    # its control is the linear plan's: u = ubar(t) + v(t, x - xbar(t))
    linear = sp.solve(ROBOT)
    x, t = jnp.array([-4.0, 0.3, 1.2, -0.1]), 1.7
    lam = plan.multiplier(0, ROBOT.x0)
    np.testing.assert_allclose(
        plan.control(0, t, x, lam),
        linear.control(0, t, x, linear.multiplier(0, ROBOT.x0)),
        rtol=1e-8,
        atol=1e-8,
    )
    # simulated on the model's own functions (the nonlinear engine path), its paths are
    # the linear plan's with the same noise, to the ODE tolerance of the two plans
    key = jax.random.key(3)
    ours = sp.monte_carlo(plan, key, n_paths=2048, dt=1e-2)
    theirs = sp.monte_carlo(linear, key, n_paths=2048, dt=1e-2)
    np.testing.assert_allclose(ours.cost_mean, theirs.cost_mean, rtol=1e-9)
    np.testing.assert_allclose(ours.mean, theirs.mean, atol=1e-8)
    np.testing.assert_allclose(ours.cov, theirs.cov, atol=1e-8)
    for a, b in zip(ours.residuals, theirs.residuals, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-8)


def _unicycle_drift(t, x, u, args):
    """x = (p_x, p_y, heading), u = (speed, turn rate)."""
    return jnp.array([u[0] * jnp.cos(x[2]), u[0] * jnp.sin(x[2]), u[1]])


def _energy(t, x, u, args):
    return u @ u


GATES = [(1.0, [1.0, 0.5]), (2.0, [1.5, 1.5]), (3.0, [2.5, 1.5])]
POSITION = np.array([[1.0, 0, 0], [0, 1.0, 0]])


def _transcribed_unicycle(M: int) -> float:
    """min int |u|^2 dt subject to the unicycle reaching the gates: the control piecewise
    linear on M intervals per second, RK4, SLSQP (no code of the library)."""
    h = 1.0 / M

    def rate(x, u):
        return jnp.array([u[0] * jnp.cos(x[2]), u[0] * jnp.sin(x[2]), u[1]])

    def step(x, ab):
        a, b = ab
        mid = 0.5 * (a + b)
        k1 = rate(x, a)
        k2 = rate(x + h / 2 * k1, mid)
        k3 = rate(x + h / 2 * k2, mid)
        k4 = rate(x + h * k3, b)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, x[:2]

    target = jnp.array([g for _, g in GATES])

    def gaps(z):
        U = z.reshape(-1, 2)
        _, xs = jax.lax.scan(step, jnp.zeros(3), (U[:-1], U[1:]))
        return (xs[M - 1 :: M] - target).ravel()

    def energy(z):  # the exact integral of a piecewise-linear control's square
        U = z.reshape(-1, 2)
        return h / 3 * jnp.sum(U[:-1] ** 2 + U[:-1] * U[1:] + U[1:] ** 2)

    g, dg = jax.jit(gaps), jax.jit(jax.jacfwd(gaps))
    J, dJ = jax.jit(energy), jax.jit(jax.grad(energy))
    result = minimize(
        lambda z: float(J(z)),
        np.tile([1.0, 0.0], 3 * M + 1),
        jac=lambda z: np.asarray(dJ(z)),
        constraints=[
            dict(type="eq", fun=lambda z: np.asarray(g(z)), jac=lambda z: np.asarray(dg(z)))
        ],
        method="SLSQP",
        options=dict(ftol=1e-15, maxiter=1000),
    )
    assert result.success, result.message
    return float(result.fun)


@pytest.mark.slow
def test_the_deterministic_unicycle_meets_a_direct_transcription():
    stages = [
        sp.NonlinearStage(t, _unicycle_drift, None, _energy, constraint=sp.Constraint(POSITION, g))
        for t, g in GATES
    ]
    problem = sp.NonlinearProblem(jnp.zeros(3), stages, m=2)
    start = jnp.broadcast_to(jnp.array([1.0, 0.0]), (3, 33, 2))  # straight ahead, speed 1
    plan = sp.solve_nonlinear(problem, nominal=start, max_iterations=80)
    assert plan.result == sp.RESULTS.successful
    # the nominal sits on the gates
    for k, (_, gate) in enumerate(GATES):
        np.testing.assert_allclose(POSITION @ plan.nominal.xs[k, -1], gate, atol=1e-7)
    # measured: the planner 6.6391559331; SLSQP with a continuous control 6.6391901
    # (M = 50), 6.6391732 (M = 100): first order, the optimal control jumps at the gates
    np.testing.assert_allclose(plan.value, _transcribed_unicycle(50), rtol=1e-5)
    # IPOPT (CasADi) with a knot on each side of a gate: fourth order, 6.6391559360 at
    # M = 100 (4.4e-10 from its limit); the planner within 1e-8 of it
    solver, z0, _ = unicycle_ipopt(100, True, GATES)
    ipopt = solver(x0=z0, lbg=0, ubg=0)  # every constraint an equality
    assert solver.stats()["success"]
    np.testing.assert_allclose(plan.value, float(ipopt["f"]), rtol=1e-8)
    # the history is a table, one row per accepted nominal
    assert str(plan.history).count("\n") == plan.history.value.shape[0]


PENDULUM_DAMPING = 0.1
# half way up at t = 1.5, upright and at rest at t = 3
SWING = [
    (1.5, np.array([[1.0, 0.0]]), np.array([np.pi / 2])),
    (3.0, np.eye(2), np.array([np.pi, 0.0])),
]


def _pendulum_drift(t, x, u, args):
    """x = (angle from hanging down, its rate), u = (torque,)."""
    return jnp.array([x[1], -jnp.sin(x[0]) - PENDULUM_DAMPING * x[1] + u[0]])


@pytest.mark.slow
def test_the_deterministic_pendulum_swing_meets_a_direct_transcription():
    """The pendulum swung up through a waypoint half way and held upright at rest, from
    no torque at all (the planner's default start): its value equals IPOPT's on a
    transcription whose control may jump at the waypoints, and the nominal sits on the
    waypoints to 1e-9."""
    stages = [
        sp.NonlinearStage(t, _pendulum_drift, None, _energy, constraint=sp.Constraint(C, a))
        for t, C, a in SWING
    ]
    problem = sp.NonlinearProblem(jnp.zeros(2), stages, m=1)
    plan = sp.solve_nonlinear(problem, max_iterations=80, tolerance=1e-10)
    assert plan.result == sp.RESULTS.successful
    for k, (_, C, target) in enumerate(SWING):
        np.testing.assert_allclose(C @ plan.nominal.xs[k, -1], target, rtol=0, atol=1e-9)
    solver, z0, _ = pendulum_ipopt(100, True, SWING, PENDULUM_DAMPING)
    ipopt = solver(x0=z0, lbg=0, ubg=0)
    assert solver.stats()["success"]
    np.testing.assert_allclose(plan.value, float(ipopt["f"]), rtol=1e-6)


def _stage(**changes):
    fields = dict(t1=1.0, drift=_unicycle_drift, diffusion=None, cost=_energy)
    fields |= changes
    t1 = fields.pop("t1")
    return sp.NonlinearStage(t1, **fields)


@pytest.mark.parametrize(
    "changes, message",
    [
        (
            dict(drift=lambda t, x, u, a: x[:2]),
            r"`stages\[0\].drift` must return the state's rate, shape \(3,\)",
        ),
        (
            dict(diffusion=lambda t, x, u, a: 0.1 * x),
            r"`stages\[0\].diffusion` must return an \(n, d\) matrix.*got shape \(3,\) \(a vector: write it as a column",
        ),
        (
            dict(cost=lambda t, x, u, a: u * u),
            r"`stages\[0\].cost` must return a scalar; got shape \(2,\)",
        ),
        (
            dict(drift=lambda t, x, u, a: x @ u),
            r"`stages\[0\].drift` failed when called as `drift\(t, x, u, args\)`",
        ),
    ],
)
def test_a_function_of_the_wrong_shape_is_named_with_its_stage(changes, message):
    with pytest.raises(ValueError, match=message):
        sp.NonlinearProblem(jnp.zeros(3), [_stage(**changes)], m=2)


def test_a_bad_nonlinear_model_is_refused_before_any_work():
    with pytest.raises(ValueError, match=r"`drift` must be a function"):
        sp.NonlinearStage(1.0, None)
    with pytest.raises(ValueError, match=r"`penalty` follows the stage's constraint"):
        sp.NonlinearStage(1.0, _unicycle_drift, penalty=sp.Penalty(1.0))
    with pytest.raises(ValueError, match=r"`m` must be"):
        sp.NonlinearProblem(jnp.zeros(3), [_stage()], m=0)
    with pytest.raises(ValueError, match=r"`stages\[1\].t1` must be after the stage's start 1.0"):
        sp.NonlinearProblem(jnp.zeros(3), [_stage(), _stage(t1=0.5)], m=2)
    with pytest.raises(ValueError, match=r"`stages\[0\]` must be a stochplan_jax.NonlinearStage"):
        sp.NonlinearProblem(jnp.zeros(3), [ROBOT.stages[0]], m=2)
    problem = sp.NonlinearProblem(jnp.zeros(3), [_stage()], m=2)
    with pytest.raises(ValueError, match=r"`problem` must be a stochplan_jax.NonlinearProblem"):
        sp.solve_nonlinear(ROBOT)
    with pytest.raises(ValueError, match=r"`knots_per_stage` must be"):
        sp.solve_nonlinear(problem, knots_per_stage=2)
    with pytest.raises(
        ValueError, match=r"`nominal` must be the control at the knots, shape \(1, 33, 2\)"
    ):
        sp.solve_nonlinear(problem, nominal=jnp.zeros((1, 10, 2)))
    with pytest.raises(ValueError, match=r"`tolerance` must be a finite real number > 0"):
        sp.solve_nonlinear(problem, tolerance=0.0)


def _cubic(**changes):
    """A one-state model with a waypoint, on few knots (cheap to compile)."""
    fields = dict(
        t1=1.0,
        drift=lambda t, x, u, a: u - x**3,
        diffusion=None,
        cost=_energy,
        constraint=sp.Constraint([[1.0]], [0.5]),
    )
    fields |= changes
    t1 = fields.pop("t1")
    x0 = fields.pop("x0", jnp.array([1.0]))
    return sp.NonlinearProblem(x0, [sp.NonlinearStage(t1, **fields)], m=1)


def test_a_drift_that_returns_nan_is_a_result_code_not_a_value():
    # the square root's argument goes negative as the state falls towards 0.5
    problem = _cubic(drift=lambda t, x, u, a: u - x**3 + jnp.sqrt(x - 0.9))
    with pytest.raises(
        sp.SolveError, match=r"first nominal's forward pass.*drift returned infinity or NaN"
    ):
        sp.solve_nonlinear(problem, knots_per_stage=5)
    plan = sp.solve_nonlinear(problem, knots_per_stage=5, throw=False)
    assert plan.result == sp.RESULTS.non_finite_drift


def test_a_cost_not_convex_in_the_control_is_named_with_its_stage():
    problem = _cubic(cost=lambda t, x, u, a: -(u @ u))
    with pytest.raises(
        ValueError,
        match=r"deviation problem of `stages\[0\]`.*`R` must be positive definite.*`damping`",
    ):
        sp.solve_nonlinear(problem, knots_per_stage=5)


@pytest.mark.extended
def test_an_unreachable_waypoint_is_a_singular_gramian():
    # the second state does not move: no control reaches x2 = 1
    problem = _cubic(
        x0=jnp.array([1.0, 0.0]),
        drift=lambda t, x, u, a: jnp.array([u[0] - x[0] ** 3, 0.0 * x[1]]),
        constraint=sp.Constraint([[0.0, 1.0]], [1.0]),
    )
    with pytest.raises(sp.SolveError, match=r"Gramian W\(t_k\) of a constrained stage is singular"):
        sp.solve_nonlinear(problem, knots_per_stage=5)


@pytest.mark.extended
@pytest.mark.parametrize("formulation", ["stagewise", "precommitted"])
def test_a_linear_model_with_every_noise_term_is_solved_in_one_iteration(formulation):
    # a random problem with state-, control-dependent and additive noise, cross terms
    # and two constrained stages: the first iteration's value is `solve`'s, and the
    # second iteration leaves the nominal control where it is (zero feed-forward)
    linear = random_problem(
        5, 3, 2, 2, 2, constraint_ranks=[1, 2], control_noise=True, additive_noise=True
    )
    plan = sp.solve_nonlinear(as_nonlinear(linear), formulation=formulation, knots_per_stage=9)
    assert plan.result == sp.RESULTS.successful
    assert float(plan.history.step[2]) < 1e-8 * (1 + float(jnp.max(jnp.abs(plan.nominal.us))))
    np.testing.assert_allclose(
        plan.value, sp.solve(linear, formulation=formulation).value, rtol=1e-10
    )
