"""Benchmark the nonlinear planner `stochplan_jax.solve_nonlinear`: its iterations, the
cost of one iteration against one linear `solve`, and CasADi + IPOPT on the same problem.

Run from the repository root:

    python benchmarks/nonlinear.py               # full run (about 8 minutes on a 2-core CPU)
    python benchmarks/nonlinear.py --quick       # one warm call, fewer repeats and grids (4 min)
    python benchmarks/nonlinear.py --no-casadi   # the planner's tables only

Part 3 needs CasADi (`pip install -e '.[bench]'`); without it the script says so in one
line and skips that part. Prints markdown tables to stdout, all in float64:

1. The planner on two problems, each in a fresh process: the deterministic unicycle of
   `tests/test_nonlinear.py` (three position gates, warm start speed 1 and turn rate 0,
   `max_iterations=80`) and the nonlinear Monod chemostat (`examples.chemostat`'s model
   in absolute coordinates, sigma = 0.1, two stages; warm start the constant dilution
   rate D*). For each: the iterations, the first call (tracing, compilation and the
   run), a warm call (the same problem again: the same shapes, nothing compiled), the
   time per iteration (warm call / iterations), and one linear `solve` of the converged
   deviation problem `plan.deviation.problem` with the iteration's own arguments
   (formulation, ODE options; the program the iteration compiled), the median of
   repeated calls, timed alternately with the warm calls. The ratio is an iteration's
   time in linear solves (issue 36's goal: at most 3).
2. Where an iteration's time goes: every call of the iteration's parts (the forward
   passes; the deviation problems with their sweeps and merits, one program; the
   deviation problems built with their checks) timed in the same calls,
   and the line search's rejected trials (trials beyond one per iteration).
3. CasADi + IPOPT on the deterministic unicycle: a direct transcription by multiple
   shooting, one RK4 step per interval, M intervals per second, the control piecewise
   linear (continuous, as in the test's SLSQP transcription, and a variant whose control
   may jump at the gates), the gates as equality constraints, the objective the exact
   integral of |u|^2; IPOPT at tol = 1e-12 from the planner's start. Building the NLP
   (`nlpsol`) is reported apart from the solves; "second solve" is the median of later
   solves from the same start. Every value is compared with the transcription's limit,
   extrapolated from the variant with jumps (fourth order in 1/M), beside the planner's
   value and warm time.
"""

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from importlib.metadata import version  # noqa: E402
from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from test_nonlinear import GATES, POSITION, _energy, _unicycle_drift  # noqa: E402
from transcriptions import unicycle_ipopt as transcription  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from solve import fmt_s, median_time  # noqa: E402

# the warm start and cap of the unicycle test; the chemostat's cap is the same
MAX_ITERATIONS = 80
KNOTS = 33

# the iteration's parts, by their names in `stochplan_jax._nonlinear._iteration`
PARTS = {
    "forward": "forward passes (the first nominal's open loop, then one a trial)",
    "_linearised": "deviation problems, their sweeps and merits (one program)",
    "deviation_problem": "deviation problems built and checked (the first)",
}


def unicycle() -> tuple[sp.NonlinearProblem, jax.Array]:
    """The deterministic unicycle of `tests/test_nonlinear.py` and its warm start."""
    stages = [
        sp.NonlinearStage(t, _unicycle_drift, None, _energy, constraint=sp.Constraint(POSITION, g))
        for t, g in GATES
    ]
    problem = sp.NonlinearProblem(jnp.zeros(3), stages, m=2)
    return problem, jnp.broadcast_to(jnp.array([1.0, 0.0]), (3, KNOTS, 2))


def chemostat(sigma: float = 0.1) -> tuple[sp.NonlinearProblem, jax.Array]:
    """The nonlinear Monod chemostat (`examples.chemostat`'s model, not linearised):
    lower the biomass by 1 g/L in mean at 12 h and bring it back at 24 h, cost
    100 (D - D*)^2, variance penalties of weight 1; warm start D = D*."""
    mu_max, K_s, Y, S_in, D_star, r, w = 0.5, 0.2, 0.5, 10.0, 0.3, 100.0, 1.0
    S0 = K_s * D_star / (mu_max - D_star)
    X0 = Y * (S_in - S0)

    def mu(S):
        return mu_max * S / (K_s + S)

    def drift(t, x, u, args):
        X, S = x
        return jnp.array([mu(S) * X - u[0] * X, u[0] * (S_in - S) - mu(S) * X / Y])

    def diffusion(t, x, u, args):
        X, S = x
        return (sigma * mu(S) * X * jnp.array([1.0, -1.0 / Y]))[:, None]

    def cost(t, x, u, args):
        return r * (u[0] - D_star) ** 2

    C = [[1.0, 0.0]]
    stages = [
        sp.NonlinearStage(
            t1, drift, diffusion, cost, constraint=sp.Constraint(C, [target]), penalty=sp.Penalty(w)
        )
        for t1, target in ((12.0, X0 - 1.0), (24.0, X0))
    ]
    problem = sp.NonlinearProblem(jnp.array([X0, S0]), stages, m=1)
    return problem, jnp.full((2, KNOTS, 1), D_star)


PROBLEMS: dict[str, Callable[[], tuple]] = {"unicycle": unicycle, "chemostat": chemostat}


class Parts:
    """Wall time and calls of the iteration's parts: each name of `PARTS` in the
    iteration's module is replaced by a wrapper that waits for its result."""

    def __init__(self):
        from stochplan_jax._nonlinear import _iteration

        self.time = dict.fromkeys(PARTS, 0.0)
        self.calls = dict.fromkeys(PARTS, 0)
        self.scales: list[float] = []  # the line search's eps of each forward pass
        for name in PARTS:
            setattr(_iteration, name, self._wrap(name, getattr(_iteration, name)))

    def _wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            out = jax.block_until_ready(out)
            self.time[name] += time.perf_counter() - t
            self.calls[name] += 1
            if name == "forward":
                self.scales.append(float(args[4]))
            return out

        return timed

    def reset(self) -> None:
        self.time = dict.fromkeys(PARTS, 0.0)
        self.calls = dict.fromkeys(PARTS, 0)
        self.scales = []

    def snapshot(self) -> dict:
        return dict(time=dict(self.time), calls=dict(self.calls), scales=list(self.scales))


def worker(name: str, rounds: int, repeats: int, min_total: float) -> dict:
    """One problem's measurements, in this (fresh) process."""
    from stochplan_jax._nonlinear._linearise import Linearised
    from stochplan_jax._ode_options import solve_arguments

    problem, start = PROBLEMS[name]()
    parts = Parts()

    def nonlinear():
        return jax.block_until_ready(
            sp.solve_nonlinear(problem, nominal=start, max_iterations=MAX_ITERATIONS, throw=False)
        )

    def timed_call():
        parts.reset()
        wall, cpu = time.perf_counter(), time.process_time()
        plan = nonlinear()
        return plan, time.perf_counter() - wall, time.process_time() - cpu, parts.snapshot()

    plan, first, first_cpu, first_parts = timed_call()
    print(f"{name}: first call {first:.1f} s, {plan.iterations} iterations", file=sys.stderr)
    deviation = plan.deviation.problem
    sweep = solve_arguments(plan.options, formulation=plan.formulation)

    def linear():
        return jax.block_until_ready(sp.solve(deviation, **sweep))

    t = time.perf_counter()
    lin_plan = linear()  # the iteration compiled this program: not a first call
    linear_first = time.perf_counter() - t
    warm, warm_cpu, warm_parts, linear_times = [], [], [], []
    for _ in range(rounds):  # alternately, so that a drift of the machine hits both
        again, wall, cpu, snap = timed_call()
        if again.iterations != plan.iterations or float(again.value) != float(plan.value):
            raise RuntimeError(f"{name}: the warm call differs from the first")
        warm.append(wall)
        warm_cpu.append(cpu)
        warm_parts.append(snap)
        linear_times.append(median_time(linear, repeats, min_total))
        print(f"{name}: warm {wall:.2f} s, linear {linear_times[-1] * 1e3:.2f} ms", file=sys.stderr)
    steps = [int(s.num_steps) for s in lin_plan.stages]
    return dict(
        name=name,
        n=int(problem.x0.shape[0]),
        m=int(problem.m),
        stages=len(problem.stages),
        noise=[
            k for k in ("G", "H", "G0") if isinstance(getattr(deviation.stages[0], k), Linearised)
        ],
        iterations=int(plan.iterations),
        result="successful" if plan.result == sp.RESULTS.successful else sp.RESULTS[plan.result],
        value=float(plan.value),
        first=first,
        first_cpu=first_cpu,
        first_parts=first_parts,
        warm=warm,
        warm_cpu=warm_cpu,
        warm_parts=warm_parts,
        linear=linear_times,
        linear_first=linear_first,
        linear_steps=steps,
        formulation=plan.formulation,
        load=os.getloadavg(),
    )


def run_worker(name: str, args: argparse.Namespace) -> dict:
    """`worker(name)` in a fresh interpreter (so that its first call compiles all)."""
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", name]
    command += ["--rounds", str(args.rounds), "--repeats", str(args.repeats)]
    command += ["--min-total", str(args.min_total)]
    proc = subprocess.run(command, stdout=subprocess.PIPE, text=True, check=True, cwd=REPO)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def header() -> None:
    print("## Environment\n")
    cpu = platform.processor() or "n/a"
    print(f"- machine: {platform.machine()}, {os.cpu_count()} CPUs ({cpu})")
    try:
        import casadi

        cas = f", casadi {casadi.__version__}"
    except ImportError:
        cas = ""
    print(
        f"- python {platform.python_version()}, jax {jax.__version__}, "
        f"diffrax {version('diffrax')}, equinox {version('equinox')}, "
        f"numpy {np.__version__}{cas}"
    )
    print(f"- jax devices: {jax.devices()}; float64 enabled")
    print(f"- load average at start: {os.getloadavg()}\n", flush=True)


def planner_tables(results: list[dict]) -> None:
    print("## The planner: iterations, and an iteration against a linear solve\n")
    print(
        f"`solve_nonlinear(problem, nominal=start, max_iterations={MAX_ITERATIONS})`, "
        f"{KNOTS} knots per stage, JAX defaults; each problem in a fresh process. "
        "'first call' = trace + compile + the run; 'warm call' = the same call again "
        "(median over rounds; in brackets the process's CPU time, both cores counted); "
        "'per iteration' = warm call / iterations; 'linear solve' = `solve` of the "
        "converged `plan.deviation.problem` with the iteration's arguments (formulation "
        "and ODE options), median of repeats, timed alternately with the warm calls. "
        "Ratio = per iteration / linear solve (goal: at most 3).\n"
    )
    print(
        "| problem | n, m, stages | deviation's noise terms | iterations | result | value "
        "| first call | warm call (CPU) | per iteration | linear solve | ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        warm, cpu, lin = (statistics.median(r[k]) for k in ("warm", "warm_cpu", "linear"))
        per = warm / max(r["iterations"], 1)
        noise = ", ".join(r["noise"]) or "none"
        print(
            f"| {r['name']} | {r['n']}, {r['m']}, {r['stages']} | {noise} | {r['iterations']} "
            f"| {r['result']} | {r['value']:.10g} | {fmt_s(r['first'])} "
            f"| {fmt_s(warm)} ({fmt_s(cpu)}) | {fmt_s(per)} | {fmt_s(lin)} | {per / lin:.1f}x |"
        )
    print()
    print("### Where an iteration's time goes\n")
    print(
        "Each part of the iteration timed in the calls above (its result waited for): the "
        "first call's total (compilation included) and the warm calls' per iteration "
        "(median over rounds) with its share of the warm call. 'the rest' = the warm call "
        "less the parts (the host's Python: eager residuals, weights, the line search's "
        "logic). Rejected trials = forward passes beyond the first nominal's and one per "
        "iteration: the line search's extra trials, each a forward pass and a deviation "
        "problem's sweep and merit.\n"
    )
    print("| problem | part | calls per call | first call | warm, per iteration | share of warm |")
    print("|---|---|---|---|---|---|")
    for r in results:
        warm = statistics.median(r["warm"])
        its = max(r["iterations"], 1)
        snap = r["warm_parts"]
        total = 0.0
        for key, label in PARTS.items():
            t = statistics.median(s["time"][key] for s in snap)
            total += t
            print(
                f"| {r['name']} | {label} | {snap[0]['calls'][key]} "
                f"| {fmt_s(r['first_parts']['time'][key])} | {fmt_s(t / its)} | {t / warm:.0%} |"
            )
        rest, first_rest = warm - total, r["first"] - sum(r["first_parts"]["time"].values())
        print(
            f"| {r['name']} | the rest | | {fmt_s(first_rest)} "
            f"| {fmt_s(rest / its)} | {rest / warm:.0%} |"
        )
        calls = snap[0]["calls"]
        rejected = calls["forward"] - 1 - r["iterations"]
        trial = sum(
            statistics.median(s["time"][k] for s in snap) / max(calls[k], 1)
            for k in ("forward", "_linearised")
        )
        halved = sum(1 for eps in snap[0]["scales"] if eps < 1)
        print(
            f"| {r['name']} | rejected trials ({halved} passes at eps < 1) | {rejected} | "
            f"| {fmt_s(rejected * trial / its)} (estimated) | {rejected * trial / warm:.0%} |"
        )
    print()
    for r in results:
        lin = statistics.median(r["linear"])
        print(
            f"- {r['name']}: the linear solve's steps per stage {r['linear_steps']}, "
            f"its first call after the iteration {fmt_s(r['linear_first'])}; rounds of the "
            f"warm call {', '.join(fmt_s(t) for t in r['warm'])}, of the linear solve "
            f"{', '.join(fmt_s(t) for t in r['linear'])} (median {fmt_s(lin)}); "
            f"load average at the end {tuple(round(x, 2) for x in r['load'])}"
        )
    print(flush=True)


def casadi_table(planner: dict, quick: bool) -> None:
    try:
        import casadi  # noqa: F401
    except ImportError:
        print(
            "casadi is not installed (`pip install -e '.[bench]'`): the CasADi + IPOPT "
            "comparison is skipped.\n",
            flush=True,
        )
        return
    later = 1 if quick else 5
    cases = [(False, M) for M in ((50, 100) if quick else (50, 100, 200, 1600))]
    cases += [(True, M) for M in ((50, 100) if quick else (50, 100, 200, 400))]
    rows = []
    for jumps, M in cases:
        t = time.perf_counter()
        solver, z0, nz = transcription(M, jumps, GATES)
        build = time.perf_counter() - t
        times = []
        for _ in range(1 + later):
            t = time.perf_counter()
            out = solver(x0=z0, lbg=0, ubg=0)
            times.append(time.perf_counter() - t)
        stats = solver.stats()
        if not stats["success"]:
            raise RuntimeError(f"IPOPT failed at M = {M}: {stats['return_status']}")
        rows.append(
            dict(jumps=jumps, M=M, nz=nz, build=build, first=times[0],
                 later=statistics.median(times[1:]), iterations=stats["iter_count"],
                 value=float(out["f"]))
        )  # fmt: skip
        print(rows[-1], file=sys.stderr, flush=True)
    # the limit M -> infinity: the variant with jumps converges at fourth order in 1/M
    fine = [r for r in rows if r["jumps"]][-2:]
    ref = (16 * fine[1]["value"] - fine[0]["value"]) / 15
    spread = abs(ref - fine[1]["value"])
    warm = statistics.median(planner["warm"])
    print("## CasADi + IPOPT on the deterministic unicycle\n")
    print(
        "Multiple shooting, one RK4 step per interval, M intervals per second (3M in "
        "all), the control piecewise linear; 'continuous' as in the test's SLSQP "
        "transcription, 'jumps at gates' with a knot of its own on each side of a gate "
        "(the optimal control jumps there, so the continuous one converges at first order "
        "in 1/M, the other at fourth). IPOPT (MUMPS, exact Hessian by CasADi's SX), "
        "tol = 1e-12, from the planner's start. 'build' = `nlpsol` (the NLP and its "
        "derivatives); 'first solve' and 'second solve' (median of "
        f"{later} later solve{'s' if later > 1 else ''} from the same start). "
        f"Same accuracy: rel. error = |value - V| / V against V = {ref:.11f}, the "
        f"fourth-order extrapolation of the 'jumps' values at M = {fine[0]['M']} and "
        f"{fine[1]['M']}; the finer value is {spread / ref:.0e} from it (relative), and "
        "errors of that size are not resolved. "
        "Ratio = the planner's warm call / the second solve.\n"
    )
    print(
        "| method | control | M | variables | build | first solve | second solve "
        "| iterations | value | rel. error | planner / this |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| IPOPT | {'jumps at gates' if r['jumps'] else 'continuous'} | {r['M']} "
            f"| {r['nz']} | {fmt_s(r['build'])} | {fmt_s(r['first'])} | {fmt_s(r['later'])} "
            f"| {r['iterations']} | {r['value']:.10f} | {abs(r['value'] - ref) / ref:.1e} "
            f"| {warm / r['later']:.0f}x |"
        )
    print(
        f"| `solve_nonlinear` | Hermite cubic, {KNOTS} knots per stage | | | "
        f"| {fmt_s(planner['first'])} (first call) | {fmt_s(warm)} (warm call) "
        f"| {planner['iterations']} | {planner['value']:.10f} "
        f"| {abs(planner['value'] - ref) / ref:.1e} | 1x |"
    )
    print(flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument(
        "--quick",
        action="store_true",
        help="one warm call per problem, fewer repeats, IPOPT at M = 50 and 100 only",
    )
    parser.add_argument("--no-casadi", action="store_true", help="skip CasADi + IPOPT")
    parser.add_argument(
        "--problems",
        nargs="+",
        choices=tuple(PROBLEMS),
        default=list(PROBLEMS),
        help="the planner's problems (the unicycle is needed for the CasADi table)",
    )
    parser.add_argument("--worker", choices=tuple(PROBLEMS), help=argparse.SUPPRESS)
    parser.add_argument("--rounds", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--repeats", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--min-total", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    rounds, repeats, min_total = (1, 3, 0.2) if args.quick else (3, 15, 2.0)
    args.rounds = rounds if args.rounds is None else args.rounds
    args.repeats = repeats if args.repeats is None else args.repeats
    args.min_total = min_total if args.min_total is None else args.min_total
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.rounds, args.repeats, args.min_total)))
        return
    header()
    results = [run_worker(name, args) for name in args.problems]
    planner_tables(results)
    if args.no_casadi:
        return
    uni = [r for r in results if r["name"] == "unicycle"]
    if not uni:
        print("The CasADi + IPOPT comparison needs the unicycle (`--problems unicycle`).\n")
        return
    casadi_table(uni[0], args.quick)
    print(f"Load average at the end: {os.getloadavg()}", flush=True)


if __name__ == "__main__":
    main()
