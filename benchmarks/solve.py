"""Benchmark `stochplan_jax.solve` against the scipy reference sweep.

Run from the repository root:

    python benchmarks/solve.py            # full run
    python benchmarks/solve.py --quick    # fewer repeats, for a smoke test

Prints markdown tables to stdout:

1. The paper's examples (robot, investment): the first call of `solve` (trace +
   compile + one run), the steady-state time per solve (median over repeated calls)
   with `dense=True` and `dense=False`, and `tests/reference.py`'s scipy sweep with
   DOP853 and RK45 at the same tolerances (rtol=1e-10, atol=1e-12), with the ratio
   scipy / jax and the relative difference of the values.
2. Scaling in the state dimension n (2 stages) and in the number of stages N (n = 4),
   on random problems, with `dense=False`.

All in float64. JAX uses its default solver, Tsit5, with a PID controller.
"""

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import diffrax as dfx  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

import stochplan_jax as sj  # noqa: E402
from stochplan_jax import examples  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from reference import reference_solve  # noqa: E402

RTOL, ATOL = 1e-10, 1e-12
CONTROLLER = dfx.PIDController(rtol=RTOL, atol=ATOL)


def median_time(
    fn: Callable[[], object], repeats: int, min_total: float, max_total: float = 20.0
) -> float:
    """Median wall time of `fn()`: at least `repeats` calls and `min_total` seconds, but
    stop after 3 calls once `max_total` seconds are spent (for the slow cases)."""
    times = []
    start = time.perf_counter()
    while True:
        elapsed = time.perf_counter() - start
        if len(times) >= 3 and elapsed > max_total:
            break
        if len(times) >= repeats and (elapsed >= min_total or len(times) >= 1000):
            break
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def time_jax(problem: sj.Problem, dense: bool, repeats: int, min_total: float):
    """First-call time, steady median time, value and total steps of `sj.solve`."""

    def run():
        return jax.block_until_ready(
            sj.solve(problem, stepsize_controller=CONTROLLER, dense=dense)
        )

    t = time.perf_counter()
    plan = run()
    first = time.perf_counter() - t
    steady = median_time(run, repeats, min_total)
    steps = int(sum(int(s.num_steps) for s in plan.stages))
    return first, steady, float(plan.value), steps


def time_ref(problem: sj.Problem, method: str, repeats: int, min_total: float):
    """Median time, value and total right-hand-side evaluations of the scipy sweep."""
    out = reference_solve(problem, method=method, rtol=RTOL, atol=ATOL)
    steady = median_time(
        lambda: reference_solve(problem, method=method, rtol=RTOL, atol=ATOL), repeats, min_total
    )
    return steady, out["value"], int(sum(out["nfev"]))


def random_problem(n: int, n_stages: int, stage_length: float = 1.0, seed: int = 0) -> sj.Problem:
    """A random stable-ish, controllable problem.

    `A = randn/sqrt(n) - 0.5 I`, `B` random `n x max(1, n//2)`, `G` small random with
    d = 2, `Q = I`, `R = I`; every stage has the constraint `E{X[:p](t_{k+1})} = alpha_k`
    (p = min(2, n), alpha_k random) and a variance penalty of weight 0.1 on it.
    """
    rng = np.random.default_rng(seed)
    m, p = max(1, n // 2), min(2, n)
    A = rng.normal(size=(n, n)) / np.sqrt(n) - 0.5 * np.eye(n)
    B = rng.normal(size=(n, m))
    G = 0.1 * rng.normal(size=(n, n, 2)) / np.sqrt(n)
    C = np.eye(n)[:p]
    stages = tuple(
        sj.Stage(
            stage_length * (k + 1), A, B, G, Q=np.eye(n),
            constraint=sj.Constraint(C, rng.normal(size=p)),
            penalty=sj.Penalty(0.1),
        )
        for k in range(n_stages)
    )
    return sj.Problem(rng.normal(size=n), 0.0, stages)


def fmt_s(t: float) -> str:
    """A time in seconds, with a unit that keeps 3 significant figures readable."""
    if t < 1e-3:
        return f"{t * 1e6:.0f} us"
    if t < 1.0:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"


def rel(a: float, b: float) -> str:
    return f"{abs(a - b) / abs(b):.1e}"


def header() -> None:
    print("## Environment\n")
    cpu = platform.processor() or "n/a"
    print(f"- machine: {platform.machine()}, {os.cpu_count()} CPUs ({cpu})")
    print(f"- python {platform.python_version()}, jax {jax.__version__}, "
          f"diffrax {dfx.__version__ if hasattr(dfx, '__version__') else 'n/a'}, "
          f"numpy {np.__version__}, scipy {scipy.__version__}")
    print(f"- jax devices: {jax.devices()}; float64 enabled")
    print(f"- tolerances: rtol={RTOL}, atol={ATOL} (JAX: Tsit5 + PIDController; "
          f"scipy: solve_ivp)\n")


def examples_table(repeats: int, min_total: float) -> None:
    print("## Paper examples\n")
    print("Times per solve; 'first call' = trace + compile + one run. Ratio = scipy time / "
          "JAX time (dense=False). rel. diff = |value_jax - value_scipy| / |value_jax|.\n")
    print("| problem | JAX first call (dense) | JAX first call (no dense) | JAX dense=True "
          "| JAX dense=False | JAX steps | scipy DOP853 | scipy RK45 | DOP853 / JAX "
          "| RK45 / JAX | value (JAX) | rel. diff DOP853 | rel. diff RK45 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in ("robot", "investment"):
        problem = getattr(examples, name)()
        f_d, t_d, v_d, steps = time_jax(problem, True, repeats, min_total)
        f_n, t_n, _, _ = time_jax(problem, False, repeats, min_total)
        t_dop, v_dop, _ = time_ref(problem, "DOP853", repeats, min_total)
        t_rk, v_rk, _ = time_ref(problem, "RK45", repeats, min_total)
        print(f"| {name} | {fmt_s(f_d)} | {fmt_s(f_n)} | {fmt_s(t_d)} | {fmt_s(t_n)} | {steps} "
              f"| {fmt_s(t_dop)} | {fmt_s(t_rk)} | {t_dop / t_n:.1f}x | {t_rk / t_n:.1f}x "
              f"| {v_d:.10g} | {rel(v_dop, v_d)} | {rel(v_rk, v_d)} |", flush=True)
    print()


def scaling_table(title: str, cases, repeats: int, min_total: float) -> None:
    print(f"## {title}\n")
    print("dense=False. 'first call' = trace + compile + one run. Ratio = scipy DOP853 "
          "time / JAX time.\n")
    print("| n | N | m | JAX first call | JAX per solve | JAX steps | scipy DOP853 "
          "| DOP853 / JAX | rel. diff |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n, n_stages in cases:
        problem = random_problem(n, n_stages)
        first, steady, v, steps = time_jax(problem, False, repeats, min_total)
        t_dop, v_dop, _ = time_ref(problem, "DOP853", max(1, repeats // 2), min_total / 2)
        print(f"| {n} | {n_stages} | {max(1, n // 2)} | {fmt_s(first)} | {fmt_s(steady)} "
              f"| {steps} | {fmt_s(t_dop)} | {t_dop / steady:.1f}x | {rel(v_dop, v)} |",
              flush=True)
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--no-scaling", action="store_true", help="only the paper examples")
    args = parser.parse_args()
    repeats, min_total = (3, 0.2) if args.quick else (15, 2.0)
    header()
    examples_table(repeats, min_total)
    if not args.no_scaling:
        scaling_table("Scaling in the state dimension n (2 stages)",
                      [(n, 2) for n in (2, 4, 8, 16, 32, 50)], repeats, min_total)
        scaling_table("Scaling in the number of stages N (n = 4)",
                      [(4, N) for N in (1, 10, 100)], repeats, min_total)


if __name__ == "__main__":
    main()
