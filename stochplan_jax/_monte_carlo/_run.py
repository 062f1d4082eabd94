"""Monte Carlo simulation of a plan's policy: `monte_carlo`, the entry point.

A run reads top to bottom: its arguments are checked, the paths are laid out in blocks
and chunks (`_layout`), the policy is tabulated on the grid (`_tables`), then chunk after
chunk is simulated by the engine (`_engine`), reduced to sums (`_chunks`,
`_statistics`) relative to the run's first path (which the first chunk hands back) on
one device or a mesh (`_devices`) and, optionally, checkpointed (`_checkpoint`, with
that shift); the sums give the estimates (`_results`). The result does not depend on
the chunk size or the number of devices, up to the rounding of the sums' order.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from .._checks import flag
from .._custom_types import is_concrete
from .._errors import raises_solve_error
from .._nonlinear._iteration import NonlinearPlan
from .._output import check_writable
from .._policies import AbstractPolicy, Optimal
from .._solution import Plan, check_dense, check_plan
from . import _checkpoint
from ._chance import with_chance_functionals
from ._checks import (
    check_devices,
    check_dt,
    check_engine,
    check_functionals,
    check_key,
    check_n_paths,
    check_path,
    check_run_policy,
    check_save_paths,
)
from ._chunks import ChunkSpec, ChunkSums, RunInputs, saved_run, zero_shifts
from ._devices import chunk_runner, host, jitted
from ._engine.base import AbstractEngine
from ._engine.euler import EulerMaruyama
from ._functionals import AbstractPathFunctional
from ._layout import BLOCK, Layout, check_memory, layout
from ._nonlinear import check_nonlinear_run, model_tables, simulated_plan
from ._results import MonteCarlo, RunRecord, SavedPaths, assemble
from ._statistics import zero_sums
from ._tables import grid_steps, stage_steps, stage_tables


@raises_solve_error
def monte_carlo(
    plan: Plan | NonlinearPlan,
    key: PRNGKeyArray,
    *,
    n_paths: int,
    dt: float,
    engine: AbstractEngine = EulerMaruyama(),
    chunk: int | None = None,
    antithetic: bool = False,
    functionals: dict[str, AbstractPathFunctional] | None = None,
    save_paths: int = 0,
    devices: list | None = None,
    checkpoint: str | os.PathLike | None = None,
    restart: bool = False,
    progress: bool = False,
    policy: AbstractPolicy = Optimal(),
) -> MonteCarlo:
    """Simulate the optimal stagewise policy and estimate its statistics by Monte Carlo.

    Each path applies the plan's feedback $u = -K \\hat x - L \\lambda$, with the
    multiplier $\\lambda$ recomputed from the path's own $X(t_k)$ at every segment start
    and held in between. Statistics are reduced on the fly; nothing per path is kept
    beyond a chunk, except `save_paths` full paths if asked.

    **Arguments:**

    - `plan`: a successful plan from `solve(..., dense=True)`, or a converged
      [`stochplan_jax.NonlinearPlan`][] from `solve_nonlinear`: its paths follow the
      nonlinear SDE itself (the model's drift, diffusion and running cost) under the
      plan's control $\\bar u(t) + v(t, X - \\bar x(t))$, and the statistics, residuals
      and penalties are those of the model's state against the problem's targets.
    - `key`: a PRNG key (`jax.random.key(seed)`).
    - `n_paths`: the number of paths.
    - `dt`: the nominal step: stage $k$ takes the whole number of steps nearest to its
      length / `dt` (at least one); `dt` may not exceed a stage's length.
    - `engine`: [`stochplan_jax.EulerMaruyama`][] (default, fast) or
      [`stochplan_jax.DiffraxEngine`][].
    - `chunk`: paths simulated at once (rounded up to whole blocks of 1024 paths and to
      a multiple of the devices); default: 32 blocks per CPU device. Bounds memory; the
      result does not depend on it.
    - `antithetic`: pair each path with its mirror (negated noise); the standard errors
      then count pairs.
    - `functionals`: `{name: path functional}` reduced along every path (see
      [`stochplan_jax.RunningMaximum`][], [`stochplan_jax.Event`][],
      [`stochplan_jax.Integral`][], [`stochplan_jax.Terminal`][],
      [`stochplan_jax.AtTime`][]). A problem's chance constraints add their own, under
      their places `"stages[k].bounds[j]"`: the probability of each promised event
      ([`stochplan_jax.chance_functionals`][]), read as `mc.functionals[place]`.
    - `save_paths`: keep this many full paths (at most 1024) for plotting.
    - `devices`: the devices to spread each chunk over; default `jax.devices()`, i.e.
      all local devices, or all devices of all processes after
      `jax.distributed.initialize()`. Under `jax.grad` (or another transform) the
      default is one device: sharded runs read their sums back to the host.
    - `checkpoint`: a file (`.npz`) where the accumulated sums are saved atomically
      after each chunk; if it exists (from the same run) the run resumes from it, so an
      interrupted run loses at most one chunk. The file carries a checksum and is
      checked against the run; one that is corrupt, or of another run, raises
      `ValueError` (never a silent resume). Its location is checked writable first.
    - `restart`: ignore an existing `checkpoint` and start afresh (it is overwritten
      after the first chunk).
    - `progress`: show a progress bar over chunks (tqdm).

    - `policy`: [`stochplan_jax.Optimal`][]`()` (the plan's policy),
      [`stochplan_jax.Replanning`][]`()` (stagewise plans, an engine that supports it
      such as `EulerMaruyama`), or any [`stochplan_jax.AbstractPolicy`][].
      `Replanning` is the multiplier re-solved from the path's current state at the
      left end of every step, the paper's "equivalent feedback form"; its `cutoff` is
      not used here (see `AbstractPolicy.waypoint_cutoff`: the grid reads the gain at
      each step's left end, where it is finite, and `dt` takes the cutoff's part). It
      is not optimal under noise; its gain grows like $1/(t_{k+1} - t)$ and is
      evaluated at most one step before each waypoint, so the last step before a
      constrained waypoint nearly pins the output there. Its expected cost depends on
      `dt` through that last step (and diverges like $\\log(1/dt)$ where noise acts
      on a pinned output at its waypoint): report it with its `dt`.

    **Returns:**

    A [`stochplan_jax.MonteCarlo`][].
    """
    # -- arguments, checked before any work
    # a nonlinear plan is simulated as its deviation plan in the model's coordinates,
    # its tables carrying the model (see `_nonlinear.py`)
    nonlinear = plan if isinstance(plan, NonlinearPlan) else None
    if nonlinear is not None:
        check_nonlinear_run(nonlinear, check_engine(engine))
        plan = simulated_plan(nonlinear)
    plan = check_plan(plan, "it has no policy")
    check_dense(plan)
    antithetic = flag(antithetic, "antithetic")
    restart = flag(restart, "restart")
    progress = flag(progress, "progress")
    n_paths = check_n_paths(n_paths)
    dt = check_dt(dt)
    engine = check_engine(engine)
    _check_antithetic(antithetic, n_paths)
    save_paths = check_save_paths(save_paths, min(BLOCK, n_paths))
    key = check_key(key)
    devices = check_devices(devices)
    if checkpoint is not None:
        check_path(checkpoint, "checkpoint")
        if jax.process_index() == 0:
            check_writable(checkpoint, "checkpoint", regular=True)
    functionals = check_functionals(functionals)
    check_run_policy(policy, plan, engine)
    traced = not all(is_concrete(x) for x in jax.tree.leaves((plan, key)))
    # each chance constraint's promised event, estimated beside the caller's functionals
    functionals = with_chance_functionals(functionals, plan.problem)
    devices = _devices(devices, traced, checkpoint)
    steps = stage_steps(plan, dt)
    lay = layout(n_paths, chunk, len(devices), antithetic, engine)
    check_memory(lay, engine, plan.problem, steps, functionals, devices, dt)

    # -- the grid and the tables
    problem = plan.problem
    tables = stage_tables(plan, steps, policy)
    if nonlinear is not None:
        tables = model_tables(nonlinear, tables, policy)
    q = lay.units_per_path
    impl = str(jax.random.key_impl(key))
    spec = ChunkSpec(engine=engine, functionals=functionals, units_per_path=q, key_impl=impl)
    inputs = RunInputs(
        x0=problem.x0,
        t0=jnp.asarray(problem.t0),
        tables=tables,
        outputs=tuple(None if s.constraint is None else s.constraint.C for s in problem.stages),
        key_data=jax.random.key_data(key),
        n_units=jnp.asarray(n_paths // q),
    )

    # -- the chunk loop, resumable from a checkpoint
    # the host sums the chunks in numpy (no small program compiled per leaf's shape); a
    # run being differentiated sums in jnp. The statistics' shift is the run's first
    # path: the first chunk takes it from its own paths, and the later ones are given it
    xp = jnp if traced else np
    shifts = zero_shifts(problem, functionals)
    total = ChunkSums(
        waypoints=tuple(zero_sums(c.shape[0], c.dtype, xp) for c in shifts.waypoints),
        scalars=zero_sums(shifts.scalars.shape[0], shifts.scalars.dtype, xp),
    )
    start, meta = 0, None
    if checkpoint is not None:
        meta = _checkpoint.fingerprint(
            plan,
            {
                "n_paths": n_paths,
                "dt": dt,
                "steps": steps,
                "block": BLOCK,
                "chunk_blocks": lay.chunk_blocks,
                "antithetic": bool(antithetic),
                "policy": policy.name,
                "engine": repr(engine),
                "engine_name": engine.name,  # repr leaves defaults out, e.g. the normals
                "functionals": [name for name, _ in functionals],
                # what each computes: another function under the same name is another run
                **{
                    f"functional {name!r}": _checkpoint.functional_digest(f)
                    for name, f in functionals
                },
                "key": np.asarray(inputs.key_data).tolist(),
                # a nonlinear plan's model: what its functions compute
                "model": None
                if nonlinear is None
                else [_checkpoint.functional_digest(s) for s in nonlinear.problem.stages],
                "impl": impl,
            },
        )

        def units_after(c: int) -> int:  # the units that the first c chunks sum
            return min(c * lay.chunk_blocks * BLOCK, n_paths) // q

        loaded = None
        if not restart:
            like = (total, shifts)
            loaded = _checkpoint.load(checkpoint, like, meta, lay.n_chunks, units_after)
        if loaded is not None:
            (total, shifts), start = loaded
    # the saved paths before the chunks: whatever fails in their program fails before
    # the run's work, not after it (where it would lose the finished statistics)
    saved = None
    if save_paths:
        saved = _saved_paths(inputs, spec, key, save_paths)
    run_chunk = chunk_runner(inputs, spec, devices)
    bar = _progress(progress, lay, start)
    try:
        for i in range(start, lay.n_chunks):
            ids = np.arange(i * lay.chunk_blocks, (i + 1) * lay.chunk_blocks)
            sums, shifts = run_chunk(ids, shifts, i == 0)
            if not traced:
                sums, shifts = host((sums, shifts))
            total = jax.tree.map(xp.add, total, sums)
            if checkpoint is not None and jax.process_index() == 0:
                _checkpoint.save(checkpoint, (total, shifts), i + 1, meta)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    # -- estimates
    record = RunRecord(
        layout=lay,
        steps=tuple(steps),
        functionals=functionals,
        engine=engine.name,
        resumed_chunks=start,
    )
    return assemble(problem, tables, total, shifts, record, saved)


def check_run(
    problem,
    *,
    n_paths: int,
    dt: float,
    engine: AbstractEngine = EulerMaruyama(),
    chunk: int | None = None,
    antithetic: bool = False,
    devices: list | None = None,
) -> tuple[list[int], Layout]:
    """The checks of [`stochplan_jax.monte_carlo`][] that need only the problem.

    Made before the solve (by the command line), so that a bad `dt`, an odd `n_paths`
    with `antithetic`, or tables or a chunk too large for memory are refused before any
    work.

    **Arguments:**

    - `problem`: the problem to be solved and simulated (concrete stage times).
    - `n_paths`, `dt`, `engine`, `chunk`, `antithetic`, `devices`: as for `monte_carlo`.

    **Returns:**

    `(steps, layout)`: the steps per stage and the run's [`Layout`][].
    """
    antithetic = flag(antithetic, "antithetic")
    n_paths = check_n_paths(n_paths)
    dt = check_dt(dt)
    engine = check_engine(engine)
    _check_antithetic(antithetic, n_paths)
    devices = _devices(check_devices(devices), False, None)
    times = np.asarray(problem.times)
    steps = grid_steps(times[:-1], times[1:], dt)
    lay = layout(n_paths, chunk, len(devices), antithetic, engine)
    check_memory(lay, engine, problem, steps, (), devices, dt)
    return steps, lay


def _check_antithetic(antithetic: bool, n_paths: int) -> None:
    if antithetic and n_paths % 2:
        raise ValueError(f"`n_paths` must be even with `antithetic=True`; got {n_paths}.")


def _devices(devices, traced: bool, checkpoint) -> list:
    """The devices of the run; differentiating runs on one device, without a checkpoint."""
    if devices is None:
        devices = jax.local_devices()[:1] if traced else jax.devices()
    devices = list(devices)
    if not devices:
        raise ValueError("`devices` must list at least one device; got an empty list.")
    if traced and (len(devices) > 1 or checkpoint is not None):
        raise ValueError(
            "Differentiating through `monte_carlo` needs `devices=[one device]` and no "
            "`checkpoint` (sharded runs and checkpoints read values back to the host)."
        )
    return devices


def _saved_paths(inputs: RunInputs, spec: ChunkSpec, key, count: int) -> SavedPaths:
    """The first `count` paths of block 0, at every step (the same paths as in the run)."""
    x, u = jitted(saved_run, jax.local_devices()[:1], static_argnums=(1,))(inputs, spec, key)
    tables = inputs.tables
    t = jnp.concatenate([tables[0].ts[:1]] + [tb.ts + tb.h for tb in tables])
    x, u = (jnp.moveaxis(a[..., :count], -1, 0) for a in (x, u))
    return SavedPaths(t=t, x=x, u=u)


def _progress(progress: bool, lay, start: int):
    if not progress or jax.process_index() != 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(
        total=lay.n_chunks,
        initial=start,
        unit="chunk",
        desc=f"Monte Carlo, {lay.n_paths} paths",
    )
