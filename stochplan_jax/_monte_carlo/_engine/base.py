"""The contract of a Monte Carlo engine: what it receives, what it returns, its traits.

An engine simulates one group of paths of the closed loop described by a tuple of
[`stochplan_jax.StageTable`][]s. It needs nothing else: a new engine is written from this module and
`_tables.py` alone (see `tests/test_contracts.py`, which defines one and holds every
engine to the exact moments on a problem with every term).
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, Key, PyTree

from .._functionals import AbstractPathFunctional
from .._tables import StageTable


class SimulatedPaths(eqx.Module):
    """What an engine returns for `P` paths (paths on the last axis).

    **Fields:**

    - `waypoints`: the states at $t_0, \\ldots, t_N$, each `(n, P)`.
    - `cost`: each path's cost, `(P,)`: the running cost (by the trapezoidal rule on a
      fixed grid, or integrated with the state) plus the waypoint penalties.
    - `values`: one per functional, the functional's value with paths first.
    - `branches`: for branched tables, the branch each path followed on each stage
      (`(P,)` each); else None.
    - `x`, `u`: with `save`, the state `(steps+1, n, P)` and the control `(steps, m, P)`
      on the tables' grid, `m` the widest stage's number of controls (a stage with
      fewer, $m_k$, has NaN past its $m_k$: see `saved_controls`); else None.
    """

    waypoints: tuple[Float[Array, "n P"], ...]
    cost: Float[Array, " P"]
    values: tuple[PyTree, ...]
    branches: tuple[Int[Array, " P"], ...] | None = None
    x: Float[Array, "T1 n P"] | None = None
    u: Float[Array, "T m P"] | None = None


def saved_controls(us: list, axis: int = 1) -> Float[Array, "..."]:
    """The saved controls of every stage, concatenated along the steps (axis 0).

    The stages may have different numbers of controls $m_k$: each is padded with NaN to
    the widest along `axis` (its controls' axis), so that the concatenation cannot fail
    and no entry looks like a control that a stage does not have.

    **Arguments:**

    - `us`: per stage (or run of stages), its controls, `(steps_k, ..., m_k, ...)`.
    - `axis`: the controls' axis.

    **Returns:**

    The controls of all steps, `(steps, ..., m, ...)`, `m` the widest $m_k$.
    """
    m = max(u.shape[axis] for u in us)

    def pad(u):
        widths = [(0, 0)] * u.ndim
        widths[axis] = (0, m - u.shape[axis])
        return jnp.pad(u, widths, constant_values=jnp.nan)

    return jnp.concatenate([u if u.shape[axis] == m else pad(u) for u in us])


class AbstractEngine(eqx.Module):
    """How [`stochplan_jax.monte_carlo`][] simulates a group of paths.

    An engine is an `eqx.Module` (its options are its fields) with three class-level
    traits and two methods:

    - `supports_replanning`: whether it can run a policy whose gain is unbounded at a
      constrained waypoint (`AbstractPolicy.bounded_gain` False, as the re-planning
      policy's: only fixed left-point steps keep it finite). Such a policy's tables
      have no `policy` (no continuous-time closed loop) and no `cost_end`.
    - `supports_branches`: whether it can follow branched tables (per-path closed
      loops, as the routes' feedback re-selection needs): `reselect_route` refuses an
      engine without it.
    - `blocks_per_device`: how many blocks of paths a chunk gives each CPU device by
      default (32 times more on an accelerator): a fast engine wants wide chunks, a
      memory-hungry one narrow chunks.
    - `supports_nonlinear` (default False, not abstract): whether it simulates tables
      with a `model` (a [`stochplan_jax.NonlinearPlan`][]'s: the model's own drift,
      diffusion and running cost, see [`stochplan_jax.ModelTable`][]); `monte_carlo`
      refuses a nonlinear plan on an engine without it.
    - `simulate(...)`: the paths' waypoint states, costs and functionals.
    - `bytes_per_path(...)`: an upper estimate of one path's working memory, for the
      check that a chunk fits in memory.

    What an engine must simulate: the whole of each table, on every stage. The drift
    $F z$ and the control $U_u z$ in $z = (x, \\lambda, 1)$ (its width `nz` and the
    number of controls `m` may differ from stage to stage); the multiplier computed
    from $\\hat x(t_k)$ by `multiplier_map` at a segment start, else the previous one's
    first entries held; the noise $\\sigma(x, u) = \\sum_i x_i G_i + \\sum_j u_j H_j +
    G_0$, with `G` possibly varying per step and `H` and `G0` wherever they are not
    None (the noise dimension `d` may differ from stage to stage); the running cost
    and each stage's `penalty`; and with `save` the state and control on the grid
    (`saved_controls`). `tests/test_contracts.py` holds an engine to the exact moments
    on a problem with every term; an engine that cannot simulate a term must raise a
    `ValueError` naming it, never ignore it.

    The noise must depend on `keys` and on the path's index within its block only (not
    on how many blocks are simulated together), so that a run's result does not depend
    on its chunk size or device count.
    """

    supports_replanning: eqx.AbstractClassVar[bool]
    supports_branches: eqx.AbstractClassVar[bool]
    blocks_per_device: eqx.AbstractClassVar[int]
    supports_nonlinear: ClassVar[bool] = False

    @abc.abstractmethod
    def simulate(
        self,
        *,
        x0: Float[Array, " n"],
        t0: Float[Array, ""],
        tables: tuple[StageTable, ...],
        keys: Key[Array, " b"],
        block: int,
        antithetic: bool,
        functionals: tuple[AbstractPathFunctional, ...],
        save: bool,
    ) -> SimulatedPaths:
        """Simulate `len(keys) * block` closed-loop paths from `x0` at `t0`.

        **Arguments:**

        - `x0`, `t0`: the initial state and time.
        - `tables`: the policy on each stage (see [`stochplan_jax.StageTable`][]).
        - `keys`: one PRNG key per block of `block` paths.
        - `block`: paths per key.
        - `antithetic`: the second half of each block mirrors the first half's noise.
        - `functionals`: path functionals, updated after every step of the grid.
        - `save`: also return the state and control on the grid.

        **Returns:**

        A [`stochplan_jax.SimulatedPaths`][].
        """

    @abc.abstractmethod
    def bytes_per_path(self, *, n: int, nz: int, d: int, n_waypoints: int, steps: int) -> int:
        """An upper estimate of the working memory of one path, in bytes (float64).

        **Arguments:**

        - `n`, `d`: the state and noise dimensions; `nz`: the width of $z = (x,
          \\lambda, 1)$ at its widest.
        - `n_waypoints`: $N + 1$; `steps`: the most grid steps of one stage.

        **Returns:**

        The estimate in bytes.
        """

    @property
    def name(self) -> str:
        """The engine's class name (recorded in results and checkpoints)."""
        return type(self).__name__
