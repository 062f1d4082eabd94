"""The results of a Monte Carlo run, and their assembly from the accumulated sums."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._custom_types import Scalar, is_concrete, on_device
from .._errors import SolveError
from ._chunks import ChunkSums, Shifts
from ._layout import Layout
from ._statistics import Estimate, estimate
from ._tables import StageTable


class SavedPaths(eqx.Module):
    """A few full paths on the simulation grid (for plotting).

    **Fields:** `t` `(T+1,)`, `x` `(saved, T+1, n)`, `u` `(saved, T, m)` (the control
    applied on each step), for the first `saved` = `save_paths` paths of the run.
    Where the stages have different numbers of controls, `m` is the largest, and a
    stage with $m_k < m$ controls has NaN in `u[:, j, m_k:]` on its steps `j` (no
    control there, rather than a zero one).
    """

    t: Float[Array, " T1"]
    x: Float[Array, "saved T1 n"]
    u: Float[Array, "saved T m"]


class MonteCarlo(eqx.Module):
    """Monte Carlo estimates from [`stochplan_jax.monte_carlo`][].

    **Fields:**

    - `times`: $(t_0, \\ldots, t_N)$.
    - `mean`, `mean_stderr`: the sample mean of $X(t_k)$ and its standard error,
      `(N+1, n)`; `cov`: the sample covariance, `(N+1, n, n)`; `var_stderr`: the
      standard error of its diagonal.
    - `output_mean`, `output_mean_stderr`, `output_cov`, `output_var_stderr`: the same
      for the constrained output $C_k X(t_{k+1})$, one entry per stage (None without a
      constraint); `residuals`: $C_k \\bar X(t_{k+1}) - \\alpha_k$.
    - `cost_mean`, `cost_stderr`, `cost_var`: the per-path cost: the penalties plus the
      running cost, by the trapezoidal rule on the step grid (`EulerMaruyama`; the
      re-planning policy, whose gain is unbounded at a waypoint, by the left-point
      rule) or integrated with the state by the SDE solver (`DiffraxEngine`).
    - `functionals`: `{name: (mean, stderr)}` of each path functional.
    - `step_sizes`: the step used on each stage, `(N,)`; `steps`: the number of steps.
    - `n_paths`, `antithetic`, `engine`: how the estimate was made; `chunks`: the number
      of chunks; `resumed_chunks`: how many of them came from a checkpoint.
    - `paths`: [`stochplan_jax.SavedPaths`][], or None.

    With antithetic variates a pair of paths is one sample: the standard errors are
    computed over pairs.
    """

    times: Float[Array, " N1"]
    mean: Float[Array, "N1 n"]
    mean_stderr: Float[Array, "N1 n"]
    cov: Float[Array, "N1 n n"]
    var_stderr: Float[Array, "N1 n"]
    output_mean: tuple
    output_mean_stderr: tuple
    output_cov: tuple
    output_var_stderr: tuple
    residuals: tuple
    cost_mean: Scalar
    cost_stderr: Scalar
    cost_var: Scalar
    functionals: dict
    step_sizes: Float[Array, " N"]
    paths: SavedPaths | None
    steps: tuple[int, ...] = eqx.field(static=True)
    n_paths: int = eqx.field(static=True)
    antithetic: bool = eqx.field(static=True)
    engine: str = eqx.field(static=True)
    chunks: int = eqx.field(static=True)
    resumed_chunks: int = eqx.field(static=True)


class RunRecord(eqx.Module):
    """How a run was made: what [`assemble`][] needs besides the sums (all static)."""

    layout: Layout = eqx.field(static=True)
    steps: tuple[int, ...] = eqx.field(static=True)
    functionals: tuple = eqx.field(static=True)  # ((name, functional), ...)
    engine: str = eqx.field(static=True)
    resumed_chunks: int = eqx.field(static=True)


def _output(e: Estimate, n: int, stage):
    if stage.constraint is None:
        return None
    return tuple(
        on_device(x) for x in (e.mean[n:], e.mean_stderr[n:], e.cov[n:, n:], e.var_stderr[n:])
    )


def _functional_values(problem, functionals, sc: Estimate) -> dict:
    """`{name: (mean, stderr)}`, each functional's entries cut from the scalars (after the cost)."""
    values, offset = {}, 1
    for name, f in functionals:
        shape = jax.eval_shape(lambda f=f: f.value(f.init(problem.t0, problem.x0))).shape
        size = math.prod(shape)
        sl = slice(offset, offset + size)
        values[name] = (
            on_device(sc.mean[sl].reshape(shape)),
            on_device(sc.mean_stderr[sl].reshape(shape)),
        )
        offset += size
    return values


def assemble(
    problem,
    tables: tuple[StageTable, ...],
    total: ChunkSums,
    shifts: Shifts,
    record: RunRecord,
    saved: SavedPaths | None,
) -> MonteCarlo:
    """The [`MonteCarlo`][] result from a run's accumulated sums.

    **Arguments:**

    - `problem`: the problem simulated.
    - `tables`: its stage tables (for the step sizes).
    - `total`: the sums over all units; `shifts`: their shift (the run's first path's quantities).
    - `record`: how the run was made.
    - `saved`: the saved paths, or None.

    **Returns:**

    The [`MonteCarlo`][].
    """
    # the estimates are made on the host (numpy: no small program compiled per shape)
    # and handed back as device arrays; a run being differentiated stays in jnp
    xp = np if all(is_concrete(x) for x in jax.tree.leaves(total)) else jnp
    n = problem.n
    q = record.layout.units_per_path
    wp = [estimate(s, q, c, xp) for s, c in zip(total.waypoints, shifts.waypoints, strict=True)]
    sc = estimate(total.scalars, q, shifts.scalars, xp)
    outputs = [_output(e, n, stage) for e, stage in zip(wp[1:], problem.stages, strict=True)]

    def stacked(get):
        return on_device(xp.stack([get(e) for e in wp]))

    if xp is np:
        _check_finite(wp, sc, problem, int(np.asarray(total.scalars.units)))
    return MonteCarlo(
        times=problem.times,
        mean=stacked(lambda e: e.mean[:n]),
        mean_stderr=stacked(lambda e: e.mean_stderr[:n]),
        cov=stacked(lambda e: e.cov[:n, :n]),
        var_stderr=stacked(lambda e: e.var_stderr[:n]),
        output_mean=tuple(o and o[0] for o in outputs),
        output_mean_stderr=tuple(o and o[1] for o in outputs),
        output_cov=tuple(o and o[2] for o in outputs),
        output_var_stderr=tuple(o and o[3] for o in outputs),
        residuals=tuple(
            None
            if s.constraint is None
            else on_device(xp.asarray(o[0]) - xp.asarray(s.constraint.alpha))
            for o, s in zip(outputs, problem.stages, strict=True)
        ),
        cost_mean=on_device(sc.mean[0]),
        cost_stderr=on_device(sc.mean_stderr[0]),
        cost_var=on_device(sc.cov[0, 0]),
        functionals=_functional_values(problem, record.functionals, sc),
        step_sizes=on_device(xp.stack([xp.asarray(t.h) for t in tables])),
        paths=saved,
        steps=record.steps,
        n_paths=record.layout.n_paths,
        antithetic=q == 2,
        engine=record.engine,
        chunks=record.layout.n_chunks,
        resumed_chunks=record.resumed_chunks,
    )


def _check_finite(wp: list[Estimate], sc: Estimate, problem, units: int) -> None:
    """Refuse estimates that came out infinite or NaN (their sums overflowed float64, or
    paths diverged): an error naming the first of them, never a NaN in the result.

    One unit has no spread, so its standard errors and variances are NaN by design
    (see `estimate`): only the means are checked then.
    """
    named = []  # (what, values, whether a spread: NaN by design with one unit)
    n = problem.n
    for k, e in enumerate(wp):
        where = f"at the waypoint time times[{k}]"
        named += [
            (f"the mean of the state {where}", e.mean[:n], False),
            (f"the covariance of the state {where}", e.cov[:n, :n], True),
            (f"the standard errors of the state {where}", e.mean_stderr[:n], True),
        ]
        if k > 0 and problem.stages[k - 1].constraint is not None:
            output = f"stages[{k - 1}]'s constrained output"
            named += [
                (f"the mean of {output}", e.mean[n:], False),
                (f"the covariance of {output}", e.cov[n:, n:], True),
                (f"the standard errors of {output}", e.mean_stderr[n:], True),
            ]
    named += [
        ("the mean cost", sc.mean[:1], False),
        ("the cost's variance and standard error", sc.cov[:1, :1], True),
        ("a functional's mean", sc.mean[1:], False),
        ("a functional's standard error", sc.mean_stderr[1:], True),
    ]
    for what, values, is_spread in named:
        if not (is_spread and units < 2) and not np.all(np.isfinite(np.asarray(values))):
            raise SolveError(
                f"monte_carlo: {what} came out infinite or NaN, although the plan's values "
                "are finite: the simulated values or their squares are beyond what float64 "
                "can carry (a square overflows above about 1e154), or paths diverged (noise "
                "too strong for the feedback, or a step `dt` too large for the dynamics). "
                "Scale the problem (units that bring the state, the control and the "
                "targets near 1), or take a smaller `dt`."
            )
