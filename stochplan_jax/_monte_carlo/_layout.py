"""How a run is split into blocks, chunks and devices, and whether a chunk fits in memory.

Paths are grouped in fixed blocks of `BLOCK` paths; block `b` draws its noise from
`fold_in(key, b)`, so every path's noise depends on the key and its index only. A chunk
is the group of blocks simulated at once, spread over the devices.
"""

import os

import equinox as eqx
import jax

from .._checks import checked_count
from ._engine.base import AbstractEngine

BLOCK = 1024  # paths per key; fixed, since it defines which path gets which noise


class Layout(eqx.Module):
    """How the run is split: blocks per chunk, chunks, paths per unit (all static)."""

    n_paths: int = eqx.field(static=True)
    n_blocks: int = eqx.field(static=True)
    chunk_blocks: int = eqx.field(static=True)
    n_chunks: int = eqx.field(static=True)
    units_per_path: int = eqx.field(static=True)  # 1, or 2 paths per antithetic pair


def layout(n_paths: int, chunk, n_devices: int, antithetic: bool, engine: AbstractEngine) -> Layout:
    """The [`Layout`][] of a run.

    **Arguments:**

    - `n_paths`: the number of paths.
    - `chunk`: paths per chunk (rounded up to whole blocks), or None for the engine's
      default (`blocks_per_device` per device, 32 times more on an accelerator).
    - `n_devices`: the devices a chunk is spread over.
    - `antithetic`: whether paths come in antithetic pairs.
    - `engine`: the engine.

    **Returns:**

    The [`Layout`][].
    """
    n_blocks = -(-n_paths // BLOCK)
    if chunk is None:
        per_device = engine.blocks_per_device
        if jax.devices()[0].platform != "cpu":
            per_device *= 32
        chunk_blocks = per_device * n_devices
    else:
        chunk_blocks = -(-checked_count(chunk, "chunk") // BLOCK)
    chunk_blocks = -(-min(chunk_blocks, n_blocks) // n_devices) * n_devices
    return Layout(
        n_paths=n_paths,
        n_blocks=n_blocks,
        chunk_blocks=chunk_blocks,
        n_chunks=-(-n_blocks // chunk_blocks),
        units_per_path=2 if antithetic else 1,
    )


def available_bytes(device) -> int | None:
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


# The first call's compilation, measured on the 2-core CPU sandbox (n = 4, 2048 paths,
# benchmarks/monte_carlo_stages.py): 56.5 s and 1.0 GB peak at 100 stages, 197 s and
# 2.27 GB at 300. The tables program and the chunk program take every stage's arrays
# as inputs and outputs of their own, so both grow with the stages even where the
# engine scans over a run of them.
_COMPILE_SECONDS_100 = 56.5
_COMPILE_EXPONENT = 1.14  # log(197 / 56.5) / log(3)
_COMPILE_BYTES_BASE = 0.37e9
_COMPILE_BYTES_PER_STAGE = 6.35e6


def compile_estimate(n_stages: int) -> tuple[float, float]:
    """About the seconds and bytes the Monte Carlo's first call spends compiling.

    **Arguments:**

    - `n_stages`: the problem's number of stages.

    **Returns:**

    `(seconds, bytes)`, from the measured growth with the stages on a 2-core CPU
    (faster machines compile faster; the memory is about the same).
    """
    seconds = _COMPILE_SECONDS_100 * (n_stages / 100) ** _COMPILE_EXPONENT
    return seconds, _COMPILE_BYTES_BASE + _COMPILE_BYTES_PER_STAGE * n_stages


def table_bytes(problem, steps) -> int:
    """About the bytes of a run's policy tables and their making, for `steps` per stage.

    Per step: the drift, control and cost matrices in $z$ (`nz = n + p + 1`) and the
    dense solution's $P$, $N$, $W$ and gain evaluated to build them.
    """
    n, p = problem.n, max(s.p for s in problem.stages)
    m = max(s.m for s in problem.stages)
    nz = n + 1 + p
    return 8 * sum(steps) * (3 * nz * nz + 2 * m * nz + 2 * n * n + 2 * n * p + p * p + 4)


def check_memory(
    lay: Layout, engine: AbstractEngine, problem, steps, functionals, devices, dt=None
) -> None:
    """Refuse tables or a chunk that would not fit in a device's free memory.

    The policy tables may take half of the free memory (else the error names `dt`), a
    chunk 70% of what the tables leave (else it names `chunk`); both with the estimate.
    """
    local = [d for d in devices if d.process_index == jax.process_index()] or devices
    available = available_bytes(local[0])
    if available is None:
        return
    host = available_bytes(jax.devices("cpu")[0]) if local[0].platform != "cpu" else available
    seconds, compiling = compile_estimate(len(problem.stages))
    if host is not None and compiling > 0.7 * host:
        raise ValueError(
            f"`plan`: compiling the Monte Carlo of {len(problem.stages)} stages needs about "
            f"{compiling / 2**30:.3g} GiB of host memory (and about {seconds:.3g} s on a "
            f"2-core CPU), but only {host / 2**30:.2f} GiB is available: the compiled "
            "program grows with the number of stages. Simulate fewer stages (merge those "
            "that need no waypoint of their own), or on a machine with more memory."
        )
    tables = table_bytes(problem, steps)
    if tables > 0.5 * available:
        hint = "" if dt is None else f"; pass `dt={dt * tables / (0.5 * available):.3g}` or more"
        raise ValueError(
            f"`dt`: the policy tables of {sum(steps)} steps need about {tables / 2**30:.3g} "
            f"GiB, but only {available / 2**30:.2f} GiB is available on {local[0].platform}"
            + hint
            + "."
        )
    available -= tables
    nz = problem.n + 1 + max(s.p for s in problem.stages)
    per_path = engine.bytes_per_path(
        n=problem.n,
        nz=nz,
        d=max(s.d for s in problem.stages),  # the stages' noise may differ in d
        n_waypoints=len(problem.stages) + 1,
        steps=max(steps),
    )
    per_path += 8 * 4 * len(functionals) * (problem.n + 4)
    paths_per_device = lay.chunk_blocks // len(devices) * BLOCK
    need = per_path * paths_per_device
    if need > 0.7 * available:
        fits = max(1, int(0.7 * available / per_path) // BLOCK) * BLOCK * len(devices)
        raise ValueError(
            f"`chunk`: a chunk of {lay.chunk_blocks * BLOCK} paths needs about "
            f"{need / 2**30:.2f} GiB per device, but only {available / 2**30:.2f} GiB is "
            f"available on {local[0].platform}; pass `chunk={fits}` or less."
        )
