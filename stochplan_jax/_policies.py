"""The policies a plan can be run with, as strategy objects: `Optimal` and `Replanning`.

[`stochplan_jax.moments`][] and [`stochplan_jax.monte_carlo`][] take one as
`policy=...`, as diffrax takes `adjoint=BacksolveAdjoint()`: the object carries the
policy's parameters, its closed loop on a stage and the traits by which those two read
it, so that a policy written from `AbstractPolicy` alone runs in both.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax

from ._augmented import Coefficients
from ._checks import concrete_numpy
from ._closed_loop import ClosedLoop, optimal_loop, replanning_loop
from ._custom_types import Scalar
from ._solution import Plan, StageSolution


class AbstractPolicy(eqx.Module):
    """A feedback policy derived from a [`stochplan_jax.Plan`][].

    A policy is known by its closed loop on each stage, in the state
    $z = (x, \\lambda, 1)$ or, without a held multiplier, $z = \\hat x = (x, 1)$.
    [`stochplan_jax.moments`][] and [`stochplan_jax.monte_carlo`][] read a policy
    through this class alone: its two traits, `loop`, `check` and `waypoint_cutoff`.

    **Class attributes:**

    - `name`: the policy's name in files, tables and checkpoints (`"optimal"`,
      `"replanning"`).
    - `holds_multiplier`: True if the policy is the plan's feedback in
      $z = (x, \\lambda, 1)$, the multiplier computed from $\\hat X(t_k)$ at each
      segment start (`plan.stages[k].multiplier_map`) and held; False if it reads the
      current state alone, $z = \\hat x$ on every stage (each stage then starts a
      segment, with no multiplier).
    - `bounded_gain`: True if `loop` stays bounded up to each stage's end. False (as
      for `Replanning`, whose gain grows like $1/(t_{k+1} - t)$ before a constrained
      waypoint): only a fixed grid that reads the gain at each step's left end keeps it
      finite, so the Monte Carlo run needs an engine with `supports_replanning`,
      its tables carry no stage-end cost (the left-point rule throughout) and no
      continuous-time policy, and the moments stop short of a constrained waypoint by
      `waypoint_cutoff()`.
    """

    name: eqx.AbstractClassVar[str]
    holds_multiplier: eqx.AbstractClassVar[bool]
    bounded_gain: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def loop(self, sol: StageSolution, c: Coefficients, offset: Scalar) -> ClosedLoop:
        """The policy's closed loop on one stage at time $t = t_k + $ `offset`.

        **Arguments:**

        - `sol`: the stage's solution (dense).
        - `c`: the stage's coefficients at $t$.
        - `offset`: $t - t_k$, the time since the stage's start: a time within a stage
          is carried so, not as the absolute $t$, whose digits a large $t_k$ would
          round away (`sol._dense_at` reads the plan at it).

        **Returns:**

        The closed loop, a `ClosedLoop` (drift, control and running cost in $z$).
        """

    @abc.abstractmethod
    def check(self, plan: Plan) -> None:
        """Raise a `ValueError` if this policy cannot run on `plan`.

        **Arguments:**

        - `plan`: the plan whose policy is evaluated.
        """

    @abc.abstractmethod
    def waypoint_cutoff(self) -> float | Scalar | None:
        """Where the moments stop integrating this policy before a constrained waypoint.

        **Returns:**

        None to integrate each stage to its end; else $\\delta \\in (0, 0.5)$: on a
        stage that ends at a constrained waypoint, [`stochplan_jax.moments`][]
        integrates the policy over $[t_k, t_{k+1} - \\delta L]$ ($L = t_{k+1} - t_k$)
        and holds the plan's multiplier re-solved from the state there for the last
        $\\delta L$. A grid simulation needs none: it reads `loop` at each step's left
        end, at most one step before the waypoint, where a gain that is unbounded only
        at the waypoint itself is finite (see `bounded_gain`).
        """


class Optimal(AbstractPolicy):
    """The plan's own, optimal policy (the default).

    Stagewise plan: the multiplier $\\lambda_k$ is computed from the realised $X(t_k)$ at
    each constrained waypoint and held until the next. Precommitted plan: $\\lambda$ is
    computed once at $t_0$ and stage $k$ uses its first $p_k$ entries.
    """

    name: ClassVar[str] = "optimal"
    holds_multiplier: ClassVar[bool] = True
    bounded_gain: ClassVar[bool] = True

    def loop(self, sol: StageSolution, c: Coefficients, offset: Scalar) -> ClosedLoop:
        return optimal_loop(sol, c, offset)

    def check(self, plan: Plan) -> None:
        pass

    def waypoint_cutoff(self) -> None:
        return None


class Replanning(AbstractPolicy):
    """The multiplier re-solved from the current state at every instant.

    $\\lambda(t) = W(t)^{-1} \\hat N(t)^T \\hat x(t)$: the paper's "equivalent feedback
    form", for stagewise plans only. Without noise it is the optimal policy; with noise
    it is *not optimal*: it pins $C X(t_{k+1})$ itself near $\\alpha_{k+1}$, with a gain
    that grows like $1/(t_{k+1} - t)$, at a higher expected cost.

    **Arguments:**

    - `cutoff`: $\\delta \\in (0, 0.5)$, used by [`stochplan_jax.moments`][]: each stage
      that ends at a constrained waypoint is integrated over $[t_k, t_{k+1} - \\delta L]$
      ($L = t_{k+1} - t_k$), where $W > 0$, and the multiplier re-solved there is held
      for the last $\\delta L$. When noise acts on the pinned outputs at the waypoint,
      the expected energy of this policy diverges like $\\log(1/\\delta)$ as
      $\\delta \\to 0$ (a Brownian-bridge effect), so report it with its $\\delta$.
      Default $10^{-2}$ (the one default: `compare_policies` and `stochplan compare`
      use it too). [`stochplan_jax.monte_carlo`][] does not use it: a simulation on a
      grid evaluates the gain at each step's left end, at most one step before the
      waypoint, where it is finite; its step `dt` plays the cutoff's part (report the
      run with its `dt`).
    """

    cutoff: float | Scalar = 1e-2
    name: ClassVar[str] = "replanning"
    holds_multiplier: ClassVar[bool] = False
    bounded_gain: ClassVar[bool] = False

    def __check_init__(self):
        if isinstance(self.cutoff, jax.core.Tracer):
            return  # checked at run time, where the moments use it (`checked_cutoff`)
        try:
            value = None if isinstance(self.cutoff, str | bool) else concrete_numpy(self.cutoff)
        except (TypeError, ValueError):
            value = None
        if value is None or not (value.shape == () and 0.0 < value < 0.5):
            raise ValueError(f"`cutoff` must be in (0, 0.5); got {self.cutoff!r}.")

    def checked_cutoff(self) -> float | Scalar:
        """The cutoff, for the moments to use.

        **Returns:**

        `cutoff`, checked at run time with `eqx.error_if` if it is traced (a concrete
        one was checked when the policy was built).
        """
        c = self.cutoff
        if not isinstance(c, jax.core.Tracer):
            return c
        return eqx.error_if(c, ~((0.0 < c) & (c < 0.5)), "`cutoff` must be in (0, 0.5).")

    def waypoint_cutoff(self) -> float | Scalar:
        return self.checked_cutoff()

    def loop(self, sol: StageSolution, c: Coefficients, offset: Scalar) -> ClosedLoop:
        return replanning_loop(sol, c, offset)

    def check(self, plan: Plan) -> None:
        if plan.formulation != "stagewise":
            raise ValueError(
                "`policy=Replanning()` re-solves the stagewise multiplier from the current "
                f"state; it needs a stagewise plan, got a {plan.formulation} one."
            )


def check_policy(policy: AbstractPolicy, plan: Plan) -> None:
    """A clear error for a `policy` argument that is not a policy or does not fit `plan`.

    **Arguments:**

    - `policy`: the `policy` argument received.
    - `plan`: the plan it is to run on.
    """
    if not isinstance(policy, AbstractPolicy):
        raise ValueError(
            "`policy` must be a policy (a `stochplan_jax.AbstractPolicy`, such as "
            f"`stochplan_jax.Optimal()` or `stochplan_jax.Replanning(cutoff)`); got {policy!r}."
        )
    policy.check(plan)
