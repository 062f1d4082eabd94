"""Achieved float64 flop rates of the sweep, beside the machine's measured float64 peak.

The peak is a large float64 matrix product (2048 x 2048), the most a program reaches on
this machine: through XLA (the library's backend) and through numpy's BLAS. The sweep's
arithmetic is counted by XLA's own cost analysis of one solver step (Dopri8: its 13 new
right-hand sides, the stage sums and the error estimate) on each stage's packed state,
times the steps the solve took (accepted and rejected). The step-size controller and
the loop itself are not counted, so the rates are a lower bound on the work done.

Three workloads, each timed as the median of repeated calls after compilation:

- one robot solve (`dense=False`), a jitted call;
- `sp.study` of the robot with `w_1` on a grid of `--variants` values (one vmapped
  program). Its *useful* flops are each variant's own steps; its *executed* flops count
  every iteration of the vmapped loops for every variant, since the batch steps in
  lock-step until its slowest variant is done;
- one solve of `random_problem(50, 2)` from `benchmarks/solve.py` (n = 50).

Beside them, in the same run, the rate each of issue 16's two arithmetic targets needs
and the rate XLA:CPU reaches on that target's kernel alone (`ceilings`):

- n = 50 at 6x scipy DOP853 (timed here on the same problem, `tests/reference.py`):
  the solve's flops in a sixth of scipy's time, against a chain of 51 x 51 float64
  products in one jitted loop (the augmented `P` is 51 x 51; nothing else in the loop);
- the study at 0.1 ms per variant: its useful flops in 0.1 ms per variant, against
  chained 5 x 5 products of `--variants` matrices each, as the library writes them
  (`_small_products.matmul` under `vmap`), as a batched `einsum`, and written out with
  the batch as the minor axis.

    python benchmarks/flops.py [--variants 1000] [--repeats 7]

It reads the library's internals (`_sweep._riccati_rhs`, the packed state), so it may
need updating when those change.
"""

import argparse
import functools
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import diffrax as dfx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from solve import random_problem  # noqa: E402

import stochplan_jax as sp  # noqa: E402
from stochplan_jax import _sweep  # noqa: E402
from stochplan_jax._augmented import coefficient_source  # noqa: E402
from stochplan_jax._small_products import matmul  # noqa: E402
from stochplan_jax._solution import pack_riccati  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference import reference_solve  # noqa: E402


def median_time(fn, repeats: int) -> float:
    fn()  # compiled and run once before timing
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def peak(repeats: int) -> dict:
    """GFlop/s of a 2048 x 2048 float64 product: jax (XLA:CPU) and numpy; best of runs."""
    n = 2048
    rng = np.random.default_rng(0)
    a, b = rng.random((n, n)), rng.random((n, n))
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    dot = jax.jit(jnp.matmul)
    out = {}
    for name, fn in (("jax", lambda: dot(ja, jb)), ("numpy", lambda: a @ b)):
        jax.block_until_ready(fn())
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            best = min(best, time.perf_counter() - t)
        out[name] = 2 * n**3 / best / 1e9
    return out


def xla_flops(fn, *args) -> float:
    """XLA's count of the floating-point operations of `fn` at `args` (loops once)."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


def step_flops(problem: sp.Problem, plan: sp.Plan, solver=dfx.Dopri8()) -> list[float]:
    """XLA's flop count of one solver step on each stage's packed state."""
    term = dfx.ODETerm(_sweep._riccati_rhs)
    stages = len(solver.tableau.c) + 1  # Dopri8: 14, the first from the last step (FSAL)
    iterations = stages - 1 if solver.tableau.fsal else stages
    n1 = problem.n + 1
    out = []
    for stage, sol in zip(problem.stages, plan.stages, strict=True):
        if sol.Nhat0 is None:
            y = pack_riccati(sol.terminal)
            p = 0
        else:
            p = sol.Nhat0.shape[1]
            y = pack_riccati(sol.terminal, sol.Nhat0, sol.W0, sol.W_scale)
        args = (coefficient_source(stage), n1, p, sol.t0, stage.t1 - sol.t0)
        state = solver.init(term, jnp.ones(()), jnp.zeros(()), y, args)

        def step(y, state, args=args):
            return solver.step(term, jnp.ones(()), jnp.full((), 0.99), y, args, state, False)

        rhs = functools.partial(_sweep._riccati_rhs, args=args)
        whole, one_rhs = xla_flops(step, y, state), xla_flops(rhs, jnp.ones(()), y)
        # the step's stages are a loop, whose body XLA counts once: add the other
        # iterations, each a right-hand side and a tableau row's sum over the stages
        out.append(whole + (iterations - 1) * (one_rhs + 2 * stages * y.size))
    return out


def _value(p):
    return sp.solve(p, dense=False).value


def _steps(p):
    return jnp.stack([s.num_steps for s in sp.solve(p, dense=False).stages])


def solve_row(name: str, problem: sp.Problem, repeats: int) -> dict:
    fn = jax.jit(_value)
    plan = sp.solve(problem, dense=False)
    flops = step_flops(problem, plan)
    steps = [int(s.num_steps) for s in plan.stages]
    work = sum(f * k for f, k in zip(flops, steps, strict=True))
    t = median_time(lambda: fn(problem), repeats)
    return dict(name=name, time=t, steps=sum(steps), flops=work, rate=work / t / 1e9)


def study_row(problem: sp.Problem, variants: int, repeats: int) -> dict:
    where = lambda p: p.stages[0].penalty.weight  # noqa: E731
    ws = jnp.linspace(0.0, 20.0, variants)
    plan = sp.solve(problem, dense=False)
    flops = step_flops(problem, plan)
    steps = np.asarray(sp.study(_steps, problem, where=where, values=ws))  # (B, stages)
    useful = float(np.sum(steps * np.asarray(flops)[None, :]))
    executed = float(np.sum(steps.max(axis=0) * np.asarray(flops)) * variants)

    def values():  # one function object: `study` compiles once
        return sp.study(_value, problem, where=where, values=ws)

    t = median_time(values, repeats)
    return dict(
        time=t,
        per_variant=t / variants,
        useful=useful / t / 1e9,
        executed=executed / t / 1e9,
        steps_mean=float(steps.sum(axis=1).mean()),
        steps_max=int(steps.max(axis=0).sum()),
    )


def chained_products(n: int, batch: int | None, form: str, links: int, repeats: int) -> float:
    """GFlop/s of `links` dependent products `x <- 0.5 (x @ b) + a` in one jitted loop,
    of `n x n` float64 matrices, or of `batch` of them at once; best of `repeats`."""
    rng = np.random.default_rng(1)
    shape = (n, n) if batch is None else (batch, n, n)
    a, b = 0.1 * rng.random(shape), 0.1 * rng.random(shape)
    if form == "batch minor":  # (n, n, batch): the products' inner loops run over the batch
        a, b = (np.ascontiguousarray(np.moveaxis(x, 0, -1)) for x in (a, b))

    def product(x, y):
        if form == "dot":
            return x @ y
        if form == "written out (the library's)":
            return jax.vmap(matmul)(x, y)
        if form == "einsum":
            return jnp.einsum("bij,bjk->bik", x, y)
        out = x[:, :1] * y[:1]  # batch minor, written out
        for k in range(1, n):
            out = out + x[:, k : k + 1] * y[k : k + 1]
        return out

    @jax.jit
    def chain(a, b):
        return jax.lax.fori_loop(0, links, lambda i, x: 0.5 * product(x, b) + a, a)

    jax.block_until_ready(chain(a, b))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(chain(a, b))
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 * (batch or 1) * links / best / 1e9


def ceilings(n50: dict, study: dict, variants: int, repeats: int) -> None:
    """Print what issue 16's n = 50 and study targets need beside their kernels' rates."""
    problem = random_problem(50, 2)
    scipy_time = median_time(
        lambda: reference_solve(problem, method="DOP853", rtol=1e-12, atol=1e-12), repeats
    )
    need_n50 = n50["flops"] / (scipy_time / 6) / 1e9
    need_study = study["useful"] * study["per_variant"] / 1e-4
    print(
        f"\n| target | needs (GFlop/s) | kernel alone | kernel GFlop/s |\n|---|---|---|---|\n"
        f"| n = 50 at 6x scipy DOP853 ({scipy_time * 1e3:.1f} ms here) | {need_n50:.1f} | "
        f"51 x 51 products, chained | {chained_products(51, None, 'dot', 2000, repeats):.1f} |"
    )
    for form in ("written out (the library's)", "einsum", "batch minor"):
        rate = chained_products(5, variants, form, 2000, repeats)
        print(
            f"| study at 0.1 ms per variant | {need_study:.1f} | {variants} x (5 x 5) "
            f"products, chained, {form} | {rate:.1f} |"
        )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(
        f"{platform.machine()}, {jax.devices()[0].platform}, {len(jax.devices())} device(s), "
        f"jax {jax.__version__}, float64"
    )
    robot = sp.examples.robot()
    pk = peak(args.repeats)
    print("\n| float64 peak (2048 x 2048 matmul) | GFlop/s |\n|---|---|")
    for name, rate in pk.items():
        print(f"| {name} | {rate:.1f} |")
    best = max(pk.values())
    rows = [solve_row("robot solve", robot, args.repeats * 10)]
    rows.append(solve_row("n = 50 solve", random_problem(50, 2), args.repeats))
    print("\n| workload | time | steps | flops | GFlop/s | of peak |\n|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['name']} | {r['time'] * 1e3:.2f} ms | {r['steps']} | {r['flops']:.3g} | "
            f"{r['rate']:.2f} | {r['rate'] / best:.1%} |"
        )
    s = study_row(robot, args.variants, args.repeats)
    print(
        f"\n| study of {args.variants} robot variants | per variant | steps per variant "
        "(mean; the batch's loops) | useful GFlop/s | executed GFlop/s | of peak (executed) |"
        "\n|---|---|---|---|---|---|"
    )
    print(
        f"| {s['time'] * 1e3:.1f} ms | {s['per_variant'] * 1e3:.3f} ms | "
        f"{s['steps_mean']:.1f}; {s['steps_max']} | {s['useful']:.2f} | {s['executed']:.2f} | "
        f"{s['executed'] / best:.1%} |"
    )
    ceilings(rows[1], s, args.variants, args.repeats)


if __name__ == "__main__":
    main()
