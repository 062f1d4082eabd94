"""Monte Carlo simulation of the optimal stagewise policy: `monte_carlo`.

Paths are grouped in fixed blocks of `BLOCK` paths; block `b` draws its noise from
`fold_in(key, b)`, so every path's noise depends on the key and its index only. Blocks
are simulated a chunk at a time (bounding memory), the chunk's blocks spread over the
devices, and each chunk is reduced at once to sums (`_statistics`), which add up across
chunks, devices and hosts. The result therefore does not depend on the chunk size or
on the number of devices, up to the rounding of the sums' order.
"""

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, Float, PRNGKeyArray

from .._closed_loop import check_policy
from .._custom_types import Scalar, is_concrete
from .._solution import RESULTS, Plan
from . import _checkpoint
from ._engine.base import AbstractEngine, EulerMaruyama
from ._functionals import AbstractPathFunctional
from ._statistics import Estimate, estimate, unit_sums, zero_sums
from ._tables import stage_steps, stage_tables

BLOCK = 1024  # paths per key; fixed, since it defines which path gets which noise


class SavedPaths(eqx.Module):
    """A few full paths on the simulation grid (for plotting).

    **Fields:** `t` `(T+1,)`, `x` `(K, T+1, n)`, `u` `(K, T, m)` (the control applied on
    each step), for the first `K` paths of the run.
    """

    t: Float[Array, " T+1"]
    x: Float[Array, "K T+1 n"]
    u: Float[Array, "K T m"]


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

    times: Float[Array, " N+1"]
    mean: Float[Array, "N+1 n"]
    mean_stderr: Float[Array, "N+1 n"]
    cov: Float[Array, "N+1 n n"]
    var_stderr: Float[Array, "N+1 n"]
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


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float, np.floating)):
        raise ValueError(f"`{name}` must be a positive integer; got {value!r}.")
    if not math.isfinite(value) or value <= 0 or int(value) != value:
        raise ValueError(f"`{name}` must be a positive integer; got {value!r}.")
    return int(value)


def _check_dt(dt) -> float:
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"`dt` must be a positive number; got {dt!r}.") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"`dt` must be a positive, finite step size; got {dt!r}.")
    return value


def _check_key(key) -> PRNGKeyArray:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"`key` must be a single PRNG key; got shape {key.shape}.")
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):  # a raw `jax.random.PRNGKey`
        return jax.random.wrap_key_data(key)
    raise ValueError(
        "`key` must be a PRNG key from `jax.random.key(seed)`; "
        f"got an array of dtype {key.dtype} and shape {key.shape}."
    )


def _check_functionals(functionals) -> tuple[tuple[str, AbstractPathFunctional], ...]:
    if functionals is None:
        return ()
    if not isinstance(functionals, dict):
        raise ValueError(
            "`functionals` must be a dict {name: path functional}; "
            f"got {type(functionals).__name__}."
        )
    for name, f in functionals.items():
        if not isinstance(f, AbstractPathFunctional):
            raise ValueError(
                f"`functionals[{name!r}]` must be a path functional (e.g. "
                f"`stochplan_jax.RunningMaximum(fn)`); got {type(f).__name__}."
            )
    return tuple(functionals.items())


def _available_bytes(device) -> int | None:
    """Free memory on `device`: the allocator's limit on accelerators, else the host's."""
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class _Layout(eqx.Module):
    """How the run is split: blocks per chunk, chunks, devices (all static)."""

    n_paths: int = eqx.field(static=True)
    n_blocks: int = eqx.field(static=True)
    chunk_blocks: int = eqx.field(static=True)
    n_chunks: int = eqx.field(static=True)
    units_per_path: int = eqx.field(static=True)  # 1, or 2 paths per antithetic pair


def _layout(n_paths, chunk, n_devices, antithetic, engine) -> _Layout:
    n_blocks = -(-n_paths // BLOCK)
    if chunk is None:
        per_device = 32 if isinstance(engine, EulerMaruyama) else 4
        if jax.devices()[0].platform != "cpu":
            per_device *= 32
        chunk_blocks = per_device * n_devices
    else:
        chunk_blocks = -(-_positive_int(chunk, "chunk") // BLOCK)
    chunk_blocks = -(-min(chunk_blocks, n_blocks) // n_devices) * n_devices
    return _Layout(
        n_paths=n_paths,
        n_blocks=n_blocks,
        chunk_blocks=chunk_blocks,
        n_chunks=-(-n_blocks // chunk_blocks),
        units_per_path=2 if antithetic else 1,
    )


def _check_memory(layout, engine, plan, steps, functionals, devices):
    problem = plan.problem
    nz = problem.n + 1 + max(s.p for s in problem.stages)
    per_path = engine.bytes_per_path(
        problem.n, nz, problem.stages[0].d, len(problem.stages) + 1, max(steps)
    )
    per_path += 8 * 4 * len(functionals) * (problem.n + 4)
    paths_per_device = layout.chunk_blocks // len(devices) * BLOCK
    need = per_path * paths_per_device
    local = [d for d in devices if d.process_index == jax.process_index()] or devices
    available = _available_bytes(local[0])
    if available is not None and need > 0.7 * available:
        fits = max(1, int(0.7 * available / per_path) // BLOCK) * BLOCK * len(devices)
        raise ValueError(
            f"`chunk`: a chunk of {layout.chunk_blocks * BLOCK} paths needs about "
            f"{need / 2**30:.2f} GiB per device, but only {available / 2**30:.2f} GiB is "
            f"available on {local[0].platform}; pass `chunk={fits}` or less."
        )


def _quantities(plan, out):
    """Per waypoint `(x, C x)` and the scalars `(cost, functionals...)`, paths last."""
    problem = plan.problem
    wps = [out["waypoints"][0]]
    for stage, x in zip(problem.stages, out["waypoints"][1:], strict=True):
        rows = [x] if stage.constraint is None else [x, stage.constraint.C @ x]
        wps.append(jnp.concatenate(rows))
    paths = out["cost"].shape[0]
    scalars = [out["cost"][None]] + [v.reshape(paths, -1).T for v in out["values"]]
    return wps, jnp.concatenate(scalars)


def _group(v, block_ids, q):
    """`(k, paths)` -> `(k, q, units)`: the `q` paths of each unit on axis 1."""
    k = v.shape[0]
    c = block_ids.shape[0]
    v = v.reshape(k, c, q, BLOCK // q)
    return jnp.moveaxis(v, 2, 1).reshape(k, q, -1)


def _chunk_sums(args, config):
    """Simulate one chunk (or a device's share of it) and reduce it to sums."""
    plan, tables, shifts, key_data, block_ids, n_units = args
    engine, functionals, q, impl, axis = config
    key = jax.random.wrap_key_data(key_data, impl=impl)
    keys = jax.vmap(lambda b: jax.random.fold_in(key, b))(block_ids)
    out = engine.simulate(
        plan,
        tables,
        keys,
        paths=block_ids.shape[0] * BLOCK,
        block=BLOCK,
        antithetic=q == 2,
        functionals=tuple(f for _, f in functionals),
        save=False,
    )
    sums = _reduce(plan, out, block_ids, n_units, shifts, q)
    if axis is not None:
        sums = jax.lax.psum(sums, axis)
    return sums


def _reduce(plan, out, block_ids, n_units, shifts, q):
    """The sums of one group of blocks' outputs."""
    wps, scalars = _quantities(plan, out)
    units = block_ids[:, None] * (BLOCK // q) + jnp.arange(BLOCK // q)
    mask = (units < n_units).reshape(-1)
    wp_shift, scalar_shift = shifts
    return (
        [
            unit_sums(_group(w - c[:, None], block_ids, q), mask)
            for w, c in zip(wps, wp_shift, strict=True)
        ],
        unit_sums(_group(scalars - scalar_shift[:, None], block_ids, q), mask),
    )


def _compiler_options(devices):
    # XLA:CPU's YNNPACK fusions make this small-matrix, many-column kernel several times
    # slower (and slower to compile) than its own loop fusions; measured, see
    # benchmarks/README.md.
    if devices[0].platform == "cpu":
        return {"xla_cpu_experimental_ynn_fusion_type": ""}
    return None


_JITS: dict = {}


def _jitted(fn, devices, static_argnums=(1,)):
    """`jax.jit(fn)` with `_compiler_options`, cached; plain `jit` inside a transform
    (where JAX refuses compiler options on a nested jit)."""
    key = (fn, tuple(d.id for d in devices))
    if key not in _JITS:
        tuned = jax.jit(
            fn, static_argnums=static_argnums, compiler_options=_compiler_options(devices)
        )
        plain = jax.jit(fn, static_argnums=static_argnums)

        def call(*args):
            traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args[0]))
            return (plain if traced else tuned)(*args)

        _JITS[key] = call
    return _JITS[key]


def _sharded_sums(devices):
    """`_chunk_sums` over a mesh of `devices`, the chunk's blocks split across them."""
    key = ("sharded", tuple(d.id for d in devices))
    if key not in _JITS:
        mesh = Mesh(np.array(devices), ("paths",))

        def run(args, config):
            spec = (P(), P(), P(), P(), P("paths"), P())
            body = jax.shard_map(
                lambda *a: _chunk_sums(a, config[:-1] + ("paths",)),
                mesh=mesh,
                in_specs=spec,
                out_specs=P(),
                check_vma=False,
            )
            return body(*args)

        _JITS[key] = (
            jax.jit(run, static_argnums=(1,), compiler_options=_compiler_options(devices)),
            mesh,
        )
    return _JITS[key]


def _noise_free_run(args, config):
    plan, tables = args
    engine, functionals = config
    out = engine.simulate(
        plan,
        tables,
        None,
        paths=1,
        block=1,
        antithetic=False,
        functionals=tuple(f for _, f in functionals),
        save=False,
    )
    wps, scalars = _quantities(plan, out)
    return [w[:, 0] for w in wps], scalars[:, 0]


def _noise_free(plan, tables, engine, functionals):
    """The noise-free path's quantities: the shift of every statistic."""
    run = _jitted(_noise_free_run, jax.local_devices()[:1])
    return run((plan, tables), (engine, functionals))


def _saved_run(args, config):
    plan, tables, key = args
    engine, functionals, q = config
    keys = jax.random.fold_in(key, 0)[None]
    out = engine.simulate(
        plan,
        tables,
        keys,
        paths=BLOCK,
        block=BLOCK,
        antithetic=q == 2,
        functionals=tuple(f for _, f in functionals),
        save=True,
    )
    return out["x"], out["u"]


def _saved_paths(plan, tables, engine, functionals, key, K, q):
    """The first `K` paths of block 0, at every step (the same paths as in the run)."""
    run = _jitted(_saved_run, jax.local_devices()[:1])
    x, u = run((plan, tables, key), (engine, functionals, q))
    t = jnp.concatenate([tables[0].ts[:1]] + [tb.ts + tb.h for tb in tables])
    return SavedPaths(t=t, x=jnp.moveaxis(x[..., :K], -1, 0), u=jnp.moveaxis(u[..., :K], -1, 0))


def _host(tree):
    """Bring a (replicated, possibly multi-host) result to numpy on this host."""

    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            a = a.addressable_data(0)
        return np.asarray(a)

    return jax.tree.map(one, tree)


def _check_policy(policy, plan: Plan, engine) -> None:
    check_policy(policy, plan)
    if policy == "replanning":
        if not isinstance(engine, EulerMaruyama):
            raise ValueError(
                "`policy='replanning'` runs on the `EulerMaruyama` engine (its gain, "
                "evaluated at each step's left end, stays finite); got "
                f"{type(engine).__name__}."
            )


def monte_carlo(
    plan: Plan,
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
    progress: bool = False,
    policy: str = "optimal",
) -> MonteCarlo:
    """Simulate the optimal stagewise policy and estimate its statistics by Monte Carlo.

    Each path applies the plan's feedback $u = -K \\hat x - L \\lambda$, with the
    multiplier $\\lambda$ recomputed from the path's own $X(t_k)$ at every segment start
    and held in between. Statistics are reduced on the fly; nothing per path is kept
    beyond a chunk, except `save_paths` full paths if asked.

    **Arguments:**

    - `plan`: a successful plan from `solve(..., dense=True)`.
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
      [`stochplan_jax.Integral`][], [`stochplan_jax.Terminal`][]).
    - `save_paths`: keep this many full paths (at most 1024) for plotting.
    - `devices`: the devices to spread each chunk over; default `jax.devices()`, i.e.
      all local devices, or all devices of all processes after
      `jax.distributed.initialize()`. Under `jax.grad` (or another transform) the
      default is one device: sharded runs read their sums back to the host.
    - `checkpoint`: a file (`.npz`) where the accumulated sums are saved atomically
      after each chunk; if it exists (from the same run) the run resumes from it, so an
      interrupted run loses at most one chunk.
    - `progress`: show a progress bar over chunks (tqdm).

    - `policy`: `"optimal"` (the plan's policy) or `"replanning"` (stagewise plans, the
      `EulerMaruyama` engine): the multiplier re-solved from the path's current state at
      the left end of every step, the paper's "equivalent feedback form". It is not
      optimal under noise; its gain grows like $1/(t_{k+1} - t)$ and is evaluated at
      most one step before each waypoint, so the last step before a constrained
      waypoint nearly pins the output there. Its expected cost depends on `dt` through
      that last step (and diverges like $\\log(1/dt)$ where noise acts on a pinned
      output at its waypoint): report it with its `dt`.

    **Returns:**

    A [`stochplan_jax.MonteCarlo`][].
    """
    # -- arguments, checked before any work
    failed = plan.result != RESULTS.successful
    if is_concrete(failed) and bool(failed):
        raise ValueError(f"`plan` did not solve, so it has no policy: {RESULTS[plan.result]}")
    for sol in plan.stages:
        sol._dense(sol.t1)
    n_paths = _positive_int(n_paths, "n_paths")
    dt = _check_dt(dt)
    if not isinstance(engine, AbstractEngine):
        raise ValueError(
            "`engine` must be `stochplan_jax.EulerMaruyama()` or "
            f"`stochplan_jax.DiffraxEngine(...)`; got {type(engine).__name__}."
        )
    if antithetic and n_paths % 2:
        raise ValueError(f"`n_paths` must be even with `antithetic=True`; got {n_paths}.")
    save_paths = int(save_paths)
    if not 0 <= save_paths <= min(BLOCK, n_paths):
        raise ValueError(
            f"`save_paths` must be between 0 and {min(BLOCK, n_paths)}; got {save_paths}."
        )
    key = _check_key(key)
    functionals = _check_functionals(functionals)
    _check_policy(policy, plan, engine)
    traced = not all(is_concrete(x) for x in jax.tree.leaves(plan))
    if devices is None:  # differentiating runs on one device (see below)
        devices = jax.local_devices()[:1] if traced else jax.devices()
    devices = list(devices)
    if not devices:
        raise ValueError("`devices` must list at least one device; got an empty list.")
    if traced and (len(devices) > 1 or checkpoint is not None):
        raise ValueError(
            "Differentiating through `monte_carlo` needs `devices=[one device]` and no "
            "`checkpoint` (sharded runs and checkpoints read values back to the host)."
        )
    steps = stage_steps(plan, dt)
    layout = _layout(n_paths, chunk, len(devices), antithetic, engine)
    _check_memory(layout, engine, plan, steps, functionals, devices)

    # -- the grid, the tables and the noise-free path (the statistics' shift)
    tables = stage_tables(plan, steps, policy)
    shifts = _noise_free(plan, tables, engine, functionals)
    q = layout.units_per_path
    impl = str(jax.random.key_impl(key))
    key_data = jax.random.key_data(key)
    n_units = n_paths // q
    config = (engine, functionals, q, impl, None)

    # -- the chunk loop, resumable from a checkpoint
    dtype = plan.problem.x0.dtype
    total = (
        [zero_sums(c.shape[0], dtype) for c in shifts[0]],
        zero_sums(shifts[1].shape[0], dtype),
    )
    start = 0
    meta = None
    if checkpoint is not None:
        meta = _checkpoint.fingerprint(
            plan,
            {
                "n_paths": n_paths,
                "dt": dt,
                "steps": steps,
                "block": BLOCK,
                "chunk_blocks": layout.chunk_blocks,
                "antithetic": bool(antithetic),
                "policy": policy,
                "engine": repr(engine),
                "functionals": [name for name, _ in functionals],
                "key": np.asarray(key_data).tolist(),
                "impl": impl,
            },
        )
        loaded = _checkpoint.load(checkpoint, total, meta)
        if loaded is not None:
            total, start = loaded
            total = jax.tree.map(jnp.asarray, total)
    run_chunk = _chunk_runner(plan, tables, shifts, key_data, n_units, config, devices)
    bar = _progress(progress, layout, start)
    try:
        for i in range(start, layout.n_chunks):
            ids = np.arange(i * layout.chunk_blocks, (i + 1) * layout.chunk_blocks)
            total = jax.tree.map(jnp.add, total, run_chunk(ids))
            if checkpoint is not None and jax.process_index() == 0:
                _checkpoint.save(checkpoint, total, i + 1, meta)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    # -- estimates
    saved = None
    if save_paths:
        saved = _saved_paths(plan, tables, engine, functionals, key, save_paths, q)
    return _assemble(plan, tables, steps, total, shifts, functionals, layout, engine, saved, start)


def _chunk_runner(plan, tables, shifts, key_data, n_units, config, devices):
    """A function of a chunk's block ids returning its sums, on one or many devices."""
    if len(devices) == 1:
        fn = _jitted(_chunk_sums, devices)
        device = devices[0]

        def run(ids):
            ids = jax.device_put(jnp.asarray(ids), device)
            return fn((plan, tables, shifts, key_data, ids, n_units), config)

        return run
    fn, mesh = _sharded_sums(devices)
    host = _host((plan, tables, shifts, key_data))
    sharding = NamedSharding(mesh, P("paths"))

    def run(ids):
        ids_global = jax.make_array_from_callback(ids.shape, sharding, lambda idx: ids[idx])
        out = fn((*host, ids_global, np.asarray(n_units)), config)
        return jax.tree.map(jnp.asarray, _host(out))

    return run


def _progress(progress, layout, start):
    if not progress or jax.process_index() != 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(
        total=layout.n_chunks,
        initial=start,
        unit="chunk",
        desc=f"Monte Carlo, {layout.n_paths} paths",
    )


def _assemble(plan, tables, steps, total, shifts, functionals, layout, engine, saved, start):
    problem = plan.problem
    n = problem.n
    q = layout.units_per_path
    wp_sums, scalar_sums = total
    wp_shift, scalar_shift = shifts
    wp = [estimate(s, q, c) for s, c in zip(wp_sums, wp_shift, strict=True)]
    sc = estimate(scalar_sums, q, scalar_shift)
    outputs = [_output(e, n, stage) for e, stage in zip(wp[1:], problem.stages, strict=True)]
    values, offset = {}, 1
    for name, f in functionals:
        shape = jax.eval_shape(lambda f=f: f.value(f.init(problem.t0, problem.x0))).shape
        size = math.prod(shape)
        sl = slice(offset, offset + size)
        values[name] = (sc.mean[sl].reshape(shape), sc.mean_stderr[sl].reshape(shape))
        offset += size
    return MonteCarlo(
        times=problem.times,
        mean=jnp.stack([e.mean[:n] for e in wp]),
        mean_stderr=jnp.stack([e.mean_stderr[:n] for e in wp]),
        cov=jnp.stack([e.cov[:n, :n] for e in wp]),
        var_stderr=jnp.stack([e.var_stderr[:n] for e in wp]),
        output_mean=tuple(o and o[0] for o in outputs),
        output_mean_stderr=tuple(o and o[1] for o in outputs),
        output_cov=tuple(o and o[2] for o in outputs),
        output_var_stderr=tuple(o and o[3] for o in outputs),
        residuals=tuple(
            None if s.constraint is None else o[0] - s.constraint.alpha
            for o, s in zip(outputs, problem.stages, strict=True)
        ),
        cost_mean=sc.mean[0],
        cost_stderr=sc.mean_stderr[0],
        cost_var=sc.cov[0, 0],
        functionals=values,
        step_sizes=jnp.stack([t.h for t in tables]),
        paths=saved,
        steps=tuple(steps),
        n_paths=layout.n_paths,
        antithetic=q == 2,
        engine=engine.name,
        chunks=layout.n_chunks,
        resumed_chunks=start,
    )


def _output(e: Estimate, n: int, stage):
    if stage.constraint is None:
        return None
    return (e.mean[n:], e.mean_stderr[n:], e.cov[n:, n:], e.var_stderr[n:])
