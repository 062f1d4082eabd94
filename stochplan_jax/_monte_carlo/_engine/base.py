"""The Monte Carlo engines: how one chunk of paths is simulated."""

import abc

import diffrax as dfx
import equinox as eqx

from .diffrax import sde_paths
from .euler import simulate_paths


class AbstractEngine(eqx.Module):
    """How [`stochplan_jax.monte_carlo`][] simulates a chunk of paths.

    `simulate(plan, tables, keys, *, paths, block, antithetic, functionals, save)`
    returns the per-path waypoint states, costs and functional values (see
    `stochplan_jax._euler.simulate_paths`). `bytes_per_path` estimates the working
    memory of one path, for the chunk-size check.
    """

    @abc.abstractmethod
    def simulate(self, plan, tables, keys, **kwargs) -> dict:
        """Simulate one chunk of paths."""

    @abc.abstractmethod
    def bytes_per_path(self, n: int, nz: int, d: int, n_waypoints: int, steps: int) -> int:
        """An upper estimate of the working memory of one path, in bytes (float64)."""

    @property
    def name(self) -> str:
        return type(self).__name__


class EulerMaruyama(AbstractEngine):
    """Fixed-step Euler-Maruyama with the policy tabulated on the grid (the default).

    All paths of a chunk advance together, paths on the vectorised axis; the gains,
    drift and cost matrices are computed once per step for all paths, and the normals
    are drawn per step for a whole chunk. Weak order 1 in the step size. Use it for
    throughput: it is the fastest way to simulate many paths.
    """

    def simulate(self, plan, tables, keys, **kwargs):
        x0, t0 = plan.problem.x0, plan.problem.t0
        return simulate_paths(tables, x0, t0, keys, **kwargs)

    def bytes_per_path(self, n, nz, d, n_waypoints, steps):
        return 8 * 4 * (4 * nz + n * n_waypoints + 3 * d + 8)


class DiffraxEngine(AbstractEngine):
    """Each path solved by `diffrax.diffeqsolve` with a `VirtualBrownianTree`.

    Pick it to use another SDE solver (e.g. `diffrax.ItoMilstein()`, or a Stratonovich
    solver such as `diffrax.Heun()`, which gets the Itô correction automatically), an
    adaptive step (`stepsize_controller=diffrax.PIDController(...)`, with a solver that
    has an error estimate), or to differentiate through each path's solve. It is much
    slower per path than [`stochplan_jax.EulerMaruyama`][] and its Brownian paths are
    different draws, so the two engines agree in distribution, not path by path.

    **Arguments:**

    - `solver`: a diffrax SDE solver (default `diffrax.Euler()`).
    - `stepsize_controller`: default `diffrax.ConstantStepSize()` (steps of `dt`).
    - `levy_area`: the Brownian path's Lévy area (some solvers need
      `diffrax.SpaceTimeLevyArea`).
    - `tol_fraction`: the Brownian tree's tolerance, as a fraction of the step.
    - `max_steps_factor`: at most this many steps per grid step.
    """

    solver: dfx.AbstractSolver = dfx.Euler()
    stepsize_controller: dfx.AbstractStepSizeController = dfx.ConstantStepSize()
    levy_area: type = eqx.field(static=True, default=dfx.BrownianIncrement)
    tol_fraction: float = eqx.field(static=True, default=0.5)
    max_steps_factor: int = eqx.field(static=True, default=16)

    def simulate(self, plan, tables, keys, **kwargs):
        return sde_paths(plan, tables, keys, engine=self, **kwargs)

    def bytes_per_path(self, n, nz, d, n_waypoints, steps):
        return 8 * 8 * ((n + 1) * (steps + 8) + 16 * nz * nz + n * n_waypoints)
