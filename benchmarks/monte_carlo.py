"""Benchmark the Monte Carlo engines against a vectorised numpy Euler-Maruyama loop.

Run from the repository root:

    python benchmarks/monte_carlo.py            # full run (about 5 minutes on 2 cores)
    python benchmarks/monte_carlo.py --quick    # fewer paths (smoke test)

Same problem (the robot), same step (dt = 1e-3, 6000 steps), same machine, one run:

1. numpy baseline: Euler-Maruyama vectorised over paths (paths on the first axis,
   matrix products with the same precomputed closed-loop tables `F`, `cost`, `G` as the
   JAX engine, `numpy.random.Generator.standard_normal` per step, float64).
2. `monte_carlo` with the default engine (`EulerMaruyama`), one device: a float64 state
   with float64 normals (the generator before `normals="float32"`, the baseline of that
   change) and with float32 normals (the default), and a float32 state; after a warm-up
   call (compilation excluded; the first call's time is shown).
3. `DiffraxEngine()` (Euler through `diffeqsolve`, a VirtualBrownianTree per path).
4. 1, 2 and 4 CPU devices (`--xla_force_host_platform_device_count=4`, in a
   subprocess), float64, both normals: the chunk's blocks split over the devices by
   `shard_map`.

Throughput is path-steps per second (paths x total steps / wall time); ratios are
against the numpy baseline of the same run.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from importlib.metadata import version

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402
from stochplan_jax._monte_carlo._tables import stage_steps, stage_tables  # noqa: E402

DT = 1e-3


def numpy_em(plan, n_paths, dt, seed=0):
    """Euler-Maruyama in numpy with the engine's tables (gains precomputed per step)."""
    steps = stage_steps(plan, dt)
    tables = [jax.tree.map(np.asarray, t) for t in stage_tables(plan, steps)]  # numpy copies
    rng = np.random.default_rng(seed)
    n = plan.problem.n
    x = np.tile(np.asarray(plan.problem.x0), (n_paths, 1))
    cost = np.zeros(n_paths)
    ones = np.ones((n_paths, 1))
    lam = None
    for tb in tables:
        if tb.segment_start:
            Lam = tb.multiplier_map
            lam = None if Lam is None else np.hstack([x, ones]) @ Lam.T
        G = tb.G
        d = G.shape[-1]
        Gm = G.reshape(n, n * d)  # x @ Gm -> (paths, n*d): sum_i x_i G_i
        h = float(tb.h)
        sh = np.sqrt(h)
        for j in range(tb.ts.shape[0]):
            z = np.hstack([x] + ([] if lam is None else [lam]) + [ones])
            cost += h * np.einsum("pi,pi->p", z @ tb.cost[j], z)
            dZ = sh * rng.standard_normal((n_paths, d))
            noise = np.einsum("pac,pc->pa", (x @ Gm).reshape(n_paths, n, d), dZ)
            x = x + h * (z @ tb.F[j].T) + noise
        if tb.penalty is not None:
            pen = tb.penalty
            r = x @ pen.C.T - pen.beta
            cost += pen.weight * (r * r).sum(1)
    return cost.mean(), x.mean(0)


def timed(fn, repeats=1):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return best, out


def to32(plan):
    return jax.tree.map(
        lambda a: a.astype(jnp.float32) if hasattr(a, "dtype") and a.dtype == jnp.float64 else a,
        plan,
    )


def engine_rows(plan, n_paths, repeats):
    total_steps = sum(stage_steps(plan, DT))
    rows = []
    one = jax.devices()[:1]
    old = {"engine": sp.EulerMaruyama(normals="float64")}
    for label, p, kw, paths in [
        ("EulerMaruyama, float64, float64 normals (before)", plan, old, n_paths),
        ("EulerMaruyama, float64, float32 normals (default)", plan, {}, n_paths),
        ("EulerMaruyama, float32", to32(plan), {}, n_paths),
        ("EulerMaruyama, float64, antithetic", plan, {"antithetic": True}, n_paths),
        ("DiffraxEngine (Euler), float64", plan, {"engine": sp.DiffraxEngine()}, 2048),
    ]:

        def run(p=p, kw=kw, paths=paths):
            return sp.monte_carlo(p, jax.random.key(0), n_paths=paths, dt=DT, devices=one, **kw)

        first, _ = timed(run)
        wall, mc = timed(run, repeats)
        rows.append((label, paths, first, wall, paths * total_steps / wall, float(mc.cost_mean)))
    return rows


def device_rows(n_paths):
    """Throughput on 1, 2, 4 forced CPU devices, measured in a subprocess."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    cmd = [sys.executable, __file__, "--devices-child", str(n_paths)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def devices_child(n_paths):
    plan = sp.solve(sp.examples.robot())
    total_steps = sum(stage_steps(plan, DT))
    rows = []
    for k in (1, 2, 4):
        for normals in ("float64", "float32"):
            devs, engine = jax.devices()[:k], sp.EulerMaruyama(normals=normals)

            def run(devs=devs, engine=engine):
                return sp.monte_carlo(
                    plan, jax.random.key(0), n_paths=n_paths, dt=DT, devices=devs, engine=engine
                )

            timed(run)
            wall, mc = timed(run)
            rows.append([k, normals, wall, n_paths * total_steps / wall, float(mc.cost_mean)])
    print(json.dumps(rows))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--devices-child", type=int, default=None)
    args = parser.parse_args()
    if args.devices_child is not None:
        return devices_child(args.devices_child)
    n_paths = 2**14 if args.quick else 2**17
    n_numpy = 2**12 if args.quick else 2**15
    repeats = 1
    plan = sp.solve(sp.examples.robot())
    total_steps = sum(stage_steps(plan, DT))
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, jax {version('jax')}, "
        f"numpy {version('numpy')}, device {jax.devices()[0].device_kind}"
    )
    print(f"robot, dt = {DT}, {total_steps} steps, exact value {float(plan.value):.6f}\n")
    np_wall, (np_cost, _) = timed(lambda: numpy_em(plan, n_numpy, DT))
    np_rate = n_numpy * total_steps / np_wall
    print("| engine | paths | first call (s) | wall (s) | path-steps/s | vs numpy | cost mean |")
    print("|---|---|---|---|---|---|---|")
    print(
        f"| numpy EM (baseline) | {n_numpy} | - | {np_wall:.2f} | {np_rate:.3g} | 1.0x | "
        f"{np_cost:.4f} |"
    )
    for label, paths, first, wall, rate, cost in engine_rows(plan, n_paths, repeats):
        print(
            f"| {label} | {paths} | {first:.2f} | {wall:.2f} | {rate:.3g} | "
            f"{rate / np_rate:.2f}x | {cost:.4f} |"
        )
    print("\n| CPU devices | normals | paths | wall (s) | path-steps/s | vs numpy | cost mean |")
    print("|---|---|---|---|---|---|---|")
    for k, normals, wall, rate, cost in device_rows(n_paths):
        print(
            f"| {k} | {normals} | {n_paths} | {wall:.2f} | {rate:.3g} | {rate / np_rate:.2f}x "
            f"| {cost:.4f} |"
        )


if __name__ == "__main__":
    main()
