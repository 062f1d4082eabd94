"""Benchmark `stochplan_jax.solve` against the scipy reference sweep.

Run from the repository root:

    python benchmarks/solve.py            # full run
    python benchmarks/solve.py --quick    # fewer repeats and small scaling cases (smoke test)

Prints markdown tables to stdout, all in float64:

1. The paper's examples (robot, investment). JAX with its defaults (Dopri8,
   `PIDController(rtol=1e-12, atol=1e-12)`) against `tests/reference.py`'s scipy
   sweep with DOP853 and RK45 at rtol=atol=1e-12; and JAX Tsit5 and Dopri8 at
   rtol=1e-10, atol=1e-12 against scipy DOP853 and RK45 at the same tolerances.
   For JAX: the first call of `solve` (trace + compile + one run) and the steady time
   per solve (median over repeated calls), with `dense=True` and `dense=False`, and
   the number of steps. For scipy: the time per solve and the number of right-hand-side
   evaluations. Every value is compared with a tight reference value (JAX Dopri8 at
   rtol=atol=1e-14, `max_steps=100_000`, `dense=False`; cross-checked against scipy
   DOP853 at rtol=atol=1e-14), so the tables show each method's actual accuracy.
   Ratios are scipy time / JAX time, against JAX `dense=False` and `dense=True`.
2. Scaling in the state dimension n (2 stages) and in the number of stages N (n = 4),
   on random problems, JAX defaults with `dense=False` against scipy DOP853 at the same
   tolerances (rtol=atol=1e-12). The N-scaling problems have identically shaped stages
   (same array shapes, one constraint row count, a penalty on every stage), so `solve`
   sweeps them with one `lax.scan`; the table prints the number of scanned runs.
3. The mean–variance portfolio (control-dependent noise `H`, `R = 0`; Zhou & Li 2000):
   JAX defaults against the scipy sweep on the same equations, at rtol=atol=1e-12, and
   the closed-form value.
4. Bounds (`--only-bounds`, or in the full run): the robot with a Markov ball at t_1 and a
   Cantelli tail at t_2, both active (`docs/bounds.md`), against the robot without them,
   timed in the same run, alternately: per solve (steady median), the ratio (the bounded
   solve's cost in plain solves), the multiplier search's iterations (those with the
   Hessian, Newton steps, and those without it, chord steps) and its share of the time;
   both formulations, `dense=True` and `dense=False`.
5. With `--before PATH` (a checkout of an earlier commit, e.g.
   `git worktree add --detach ../before HEAD~1`): the robot and investment solves of
   that library and of this one, timed in the same run, alternately, each in its own
   process, so that a change of the right-hand side is measured against its baseline;
   with `--only-bounds`, the plain and the bounded robot (`dense=False`, both
   formulations; the median and the fastest solve of each process) instead, and the
   bounded solve's cost in plain solves of each library.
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
from importlib.metadata import version  # noqa: E402
from pathlib import Path  # noqa: E402

import diffrax as dfx  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

import stochplan_jax as sj  # noqa: E402
from stochplan_jax import examples  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from reference import reference_solve  # noqa: E402

# (rtol, atol) blocks of the examples table, with the JAX solvers and scipy methods run
# at each. The first block is `solve`'s default (Dopri8 at 1e-12/1e-12).
DEFAULT_TOL = (1e-12, 1e-12)
LOOSE_TOL = (1e-10, 1e-12)
BLOCKS = (
    (DEFAULT_TOL, ("Dopri8",), ("DOP853", "RK45")),
    (LOOSE_TOL, ("Tsit5", "Dopri8"), ("DOP853", "RK45")),
)
REF_TOL = (1e-14, 1e-14)
SOLVERS = {"Tsit5": dfx.Tsit5, "Dopri8": dfx.Dopri8}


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


def jax_options(solver: str | None, tol: tuple[float, float] | None) -> dict:
    """Keyword arguments of `sj.solve`; None for both means `solve`'s own defaults."""
    if solver is None and tol is None:
        return {}
    return dict(
        solver=SOLVERS[solver](),
        stepsize_controller=dfx.PIDController(rtol=tol[0], atol=tol[1]),
    )


def time_jax(problem: sj.Problem, dense: bool, repeats: int, min_total: float, **options):
    """First-call time, steady median time, value and total steps of `sj.solve`."""

    def run():
        return jax.block_until_ready(sj.solve(problem, dense=dense, **options))

    t = time.perf_counter()
    plan = run()
    first = time.perf_counter() - t
    steady = median_time(run, repeats, min_total)
    steps = int(sum(int(s.num_steps) for s in plan.stages))
    return first, steady, float(plan.value), steps


def time_ref(problem: sj.Problem, method: str, tol, repeats: int, min_total: float):
    """Median time, value and total right-hand-side evaluations of the scipy sweep."""

    def run():
        return reference_solve(problem, method=method, rtol=tol[0], atol=tol[1])

    out = run()
    steady = median_time(run, repeats, min_total)
    return steady, float(out["value"]), int(sum(out["nfev"]))


def reference_value(problem: sj.Problem) -> tuple[float, float]:
    """JAX Dopri8 at rtol=atol=1e-14 (max_steps=100_000, dense=False), and its relative
    difference from scipy DOP853 at the same tolerances."""
    plan = sj.solve(
        problem,
        solver=dfx.Dopri8(),
        stepsize_controller=dfx.PIDController(rtol=REF_TOL[0], atol=REF_TOL[1]),
        max_steps=100_000,
        dense=False,
    )
    v = float(plan.value)
    out = reference_solve(problem, method="DOP853", rtol=REF_TOL[0], atol=REF_TOL[1])
    v_sp = float(out["value"])
    return v, abs(v_sp - v) / abs(v)


def random_problem(n: int, n_stages: int, stage_length: float = 1.0, seed: int = 0) -> sj.Problem:
    """A random stable-ish, controllable problem with identically shaped stages.

    `A = randn/sqrt(n) - 0.5 I`, `B` random `n x max(1, n//2)`, `G` small random with
    d = 2, `Q = I`, `R = I` (the same matrices on every stage); every stage has the
    constraint `E{X[:p](t_{k+1})} = alpha_k` (p = min(2, n), alpha_k random) and a
    variance penalty of weight 0.1 on it. Only `t1` and `alpha` differ between stages,
    so all stages share one structure and `solve` sweeps them with one `lax.scan`.
    """
    rng = np.random.default_rng(seed)
    m, p = max(1, n // 2), min(2, n)
    A = rng.normal(size=(n, n)) / np.sqrt(n) - 0.5 * np.eye(n)
    B = rng.normal(size=(n, m))
    G = 0.1 * rng.normal(size=(n, n, 2)) / np.sqrt(n)
    C = np.eye(n)[:p]
    stages = tuple(
        sj.Stage(
            stage_length * (k + 1),
            A,
            B,
            G=G,
            Q=np.eye(n),
            constraint=sj.Constraint(C, rng.normal(size=p)),
            penalty=sj.Penalty(0.1),
        )
        for k in range(n_stages)
    )
    return sj.Problem(rng.normal(size=n), 0.0, stages)


def scan_runs(problem: sj.Problem) -> str:
    """How many runs `solve` sweeps (one `lax.scan` per run of more than one stage).

    Uses the internal run detection (`stochplan_jax._runs.runs`), so it reports "n/a"
    if that changes."""
    try:
        from stochplan_jax._runs import runs

        return str(len(runs(problem.stages)))
    except Exception:  # noqa: BLE001 - informative only
        return "n/a"


def fmt_s(t: float) -> str:
    """A time in seconds, with a unit that keeps 3 significant figures readable."""
    if t < 1e-3:
        return f"{t * 1e6:.0f} us"
    if t < 1.0:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"


def fmt_tol(tol: tuple[float, float]) -> str:
    return f"{tol[0]:.0e}/{tol[1]:.0e}"


def rel(a: float, b: float) -> str:
    return f"{abs(a - b) / abs(b):.1e}"


def header() -> None:
    print("## Environment\n")
    cpu = platform.processor() or "n/a"
    print(f"- machine: {platform.machine()}, {os.cpu_count()} CPUs ({cpu})")
    print(
        f"- python {platform.python_version()}, jax {jax.__version__}, "
        f"diffrax {version('diffrax')}, equinox {version('equinox')}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}"
    )
    print(f"- jax devices: {jax.devices()}; float64 enabled")
    print(f"- load average at start: {os.getloadavg()}\n", flush=True)


def examples_tables(repeats: int, min_total: float) -> None:
    jax_rows, sp_rows, ratio_rows, ref_rows = [], [], [], []
    for name in ("robot", "investment"):
        problem = getattr(examples, name)()
        v_ref, ref_check = reference_value(problem)
        ref_rows.append(f"| {name} | {v_ref:.15g} | {ref_check:.1e} |")
        for tol, solvers, methods in BLOCKS:
            jax_times = {}
            for solver in solvers:
                default = tol == DEFAULT_TOL and solver == "Dopri8"
                opts = jax_options(None, None) if default else jax_options(solver, tol)
                f_d, t_d, v_d, steps = time_jax(problem, True, repeats, min_total, **opts)
                f_n, t_n, v_n, _ = time_jax(problem, False, repeats, min_total, **opts)
                label = f"{solver}{' (default)' if default else ''}"
                jax_times[solver] = (t_d, t_n)
                jax_rows.append(
                    f"| {name} | {fmt_tol(tol)} | {label} | {fmt_s(f_d)} | {fmt_s(f_n)} "
                    f"| {fmt_s(t_d)} | {fmt_s(t_n)} | {steps} | {v_n:.12g} | {rel(v_n, v_ref)} |"
                )
                print(jax_rows[-1], flush=True, file=sys.stderr)
            for method in methods:
                t_sp, v_sp, nfev = time_ref(problem, method, tol, repeats, min_total)
                sp_rows.append(
                    f"| {name} | {fmt_tol(tol)} | {method} | {fmt_s(t_sp)} | {nfev} "
                    f"| {v_sp:.12g} | {rel(v_sp, v_ref)} |"
                )
                print(sp_rows[-1], flush=True, file=sys.stderr)
                for solver, (t_d, t_n) in jax_times.items():
                    ratio_rows.append(
                        f"| {name} | {fmt_tol(tol)} | {solver} | {method} "
                        f"| {t_sp / t_n:.1f}x | {t_sp / t_d:.1f}x |"
                    )

    print("## Paper examples\n")
    print(
        f"Reference values: JAX Dopri8 at rtol=atol={REF_TOL[0]:.0e}, max_steps=100_000, "
        "dense=False; 'check' = its relative difference from scipy DOP853 at the same "
        "tolerances.\n"
    )
    print("| problem | reference value | check (scipy DOP853 1e-14) |")
    print("|---|---|---|")
    print("\n".join(ref_rows) + "\n")
    print("### JAX (`stochplan_jax.solve`)\n")
    print(
        "'first call' = trace + compile + one run; 'per solve' = steady median. "
        "rel. error = |value - reference| / |reference| (value from dense=False).\n"
    )
    print(
        "| problem | rtol/atol | solver | first call dense=True | first call dense=False "
        "| per solve dense=True | per solve dense=False | steps | value | rel. error |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(jax_rows) + "\n")
    print("### scipy (`tests/reference.py`, `solve_ivp`)\n")
    print("| problem | rtol/atol | method | per solve | nfev | value | rel. error |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(sp_rows) + "\n")
    print("### Ratios scipy time / JAX time (same tolerances)\n")
    print(
        "| problem | rtol/atol | JAX solver | scipy method | vs JAX dense=False "
        "| vs JAX dense=True |"
    )
    print("|---|---|---|---|---|---|")
    print("\n".join(ratio_rows) + "\n", flush=True)


def scaling_table(title: str, cases, repeats: int, min_total: float) -> None:
    rows = []
    for n, n_stages in cases:
        problem = random_problem(n, n_stages)
        first, steady, v, steps = time_jax(problem, False, repeats, min_total)
        t_dop, v_dop, _ = time_ref(
            problem, "DOP853", DEFAULT_TOL, max(1, repeats // 2), min_total / 2
        )
        rows.append(
            f"| {n} | {n_stages} | {max(1, n // 2)} | {scan_runs(problem)} | {fmt_s(first)} "
            f"| {fmt_s(steady)} | {steps} | {fmt_s(t_dop)} | {t_dop / steady:.1f}x "
            f"| {rel(v_dop, v)} |"
        )
        print(rows[-1], flush=True, file=sys.stderr)
    print(f"## {title}\n")
    print(
        "JAX defaults (Dopri8, rtol=atol=1e-12), dense=False; scipy DOP853 at "
        "rtol=atol=1e-12. 'runs' = stage runs swept (one `lax.scan` per run of >1 "
        "stage). 'first call' = trace + compile + one run. Ratio = scipy / JAX. "
        "rel. diff = |value_scipy - value_jax| / |value_jax|.\n"
    )
    print(
        "| n | N | m | runs | JAX first call | JAX per solve | JAX steps | scipy DOP853 "
        "| DOP853 / JAX | rel. diff |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows) + "\n", flush=True)


def portfolio_problem(z: float = 1.5) -> sj.Problem:
    """The 2-stock Zhou–Li market of MATH_NOTES §9: E x(2) = z, Var x(2) penalised."""
    r, b = 0.03, np.array([0.08, 0.12])
    sigma = np.array([[0.2, 0.0], [0.1, 0.3]])
    stage = sj.Stage(
        2.0,
        [[r]],
        (b - r)[None, :],
        H=sigma.reshape(2, 1, 2),
        R=np.zeros((2, 2)),
        constraint=sj.Constraint([[1.0]], [z]),
        penalty=sj.Penalty(1.0),
    )
    return sj.Problem([1.0], 0.0, (stage,))


def portfolio_table(repeats: int, min_total: float) -> None:
    r, b = 0.03, np.array([0.08, 0.12])
    sigma = np.array([[0.2, 0.0], [0.1, 0.3]])
    rho = (b - r) @ np.linalg.solve(sigma @ sigma.T, b - r)
    rows = []
    for z in (1.2, 2.0):
        problem = portfolio_problem(z)
        exact = np.exp(-2 * rho) / (1 - np.exp(-2 * rho)) * (z - np.exp(2 * r)) ** 2
        f_d, t_d, v_d, steps = time_jax(problem, True, repeats, min_total)
        _, t_n, v_n, _ = time_jax(problem, False, repeats, min_total)
        t_sp, v_sp, nfev = time_ref(problem, "DOP853", DEFAULT_TOL, repeats, min_total)
        rows.append(
            f"| {z} | {fmt_s(f_d)} | {fmt_s(t_d)} | {fmt_s(t_n)} | {steps} | {fmt_s(t_sp)} "
            f"| {nfev} | {t_sp / t_n:.1f}x | {t_sp / t_d:.1f}x | {rel(v_n, exact)} "
            f"| {rel(v_sp, exact)} |"
        )
        print(rows[-1], flush=True, file=sys.stderr)
    print("## Mean–variance portfolio (control-dependent noise, R = 0)\n")
    print(
        "2 stocks, r = 0.03, b = (0.08, 0.12), sigma = [[0.2, 0], [0.1, 0.3]], T = 2, "
        "x0 = 1. JAX defaults; scipy DOP853 on the same equations (`tests/reference.py`) "
        "at rtol=atol=1e-12. rel. error against the closed form.\n"
    )
    print(
        "| z | JAX first call | JAX per solve dense=True | JAX per solve dense=False | steps "
        "| scipy DOP853 | nfev | DOP853 / JAX dense=False | DOP853 / JAX dense=True "
        "| JAX rel. error | scipy rel. error |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows) + "\n", flush=True)


# the timers' processes: the per-solve times of `run()` after a first call
_TIMES = """
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import stochplan_jax as sj
from stochplan_jax import examples


def timed(run):
    run()
    times = []
    start = time.perf_counter()
    while len(times) < REPEATS or time.perf_counter() - start < MIN_TOTAL:
        t = time.perf_counter(); run(); times.append(time.perf_counter() - t)
    return times
"""

_TIMER = (
    _TIMES
    + """
out = {}
for name in ("robot", "investment"):
    problem = getattr(examples, name)()
    for dense in (False, True):
        times = timed(lambda: jax.block_until_ready(sj.solve(problem, dense=dense)))
        out[f"{name} dense={dense}"] = statistics.median(times)
print(json.dumps(out))
"""
)

# the plain and the bounded robot (`bounded_robot`, built here from the public API, so
# that a checkout without this file's function runs it), in one process per library: the
# median and the fastest solve (on a shared machine the fastest is the steadier)
_BOUNDS_TIMER = (
    _TIMES
    + """
import equinox as eqx
import numpy as np
robot = examples.robot()
position = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
ball = sj.ChanceConstraint(position, [-1.0, 1.0], 1.0, 0.8)
tail = sj.ChanceConstraint([[1.0, 0, 0, 0]], [-1.0], 0.5, 0.9, bound="cantelli")
bounded = sj.Problem(robot.x0, robot.t0, (
    eqx.tree_at(lambda s: s.bounds, robot.stages[0], (ball,)),
    eqx.tree_at(lambda s: s.bounds, robot.stages[1], (tail,)),
))
out = {}
for formulation in ("precommitted", "stagewise"):
    for name, problem in (("robot", robot), ("bounded robot", bounded)):
        times = timed(
            lambda: jax.block_until_ready(sj.solve(problem, formulation=formulation, dense=False))
        )
        out[f"{name} {formulation} dense=False"] = statistics.median(times)
        out[f"{name} {formulation} dense=False, fastest"] = min(times)
print(json.dumps(out))
"""
)


def before_after_table(
    before: Path, repeats: int, min_total: float, rounds: int = 3, bounds: bool = False
) -> None:
    """Per-solve times of the library at `before` and of this one, alternately: the
    robot and investment, or (`bounds`) the plain and the bounded robot."""
    from _fresh import run_json

    code = (_BOUNDS_TIMER if bounds else _TIMER).replace("REPEATS", str(repeats))
    code = code.replace("MIN_TOTAL", str(min_total))
    libraries = {"before": before.resolve(), "this commit": REPO}
    times: dict[str, list[dict]] = {k: [] for k in libraries}
    for _ in range(rounds):
        for label, root in libraries.items():
            times[label].append(run_json(root, code))
            print(label, times[label][-1], file=sys.stderr, flush=True)
    print("## Before and after (the same run)\n")
    print(
        f"Median per-solve time, JAX defaults; each library in its own process, "
        f"{rounds} rounds alternately; the table gives the median over rounds. "
        f"'before' = `{before}`.\n"
    )
    print("| problem | before | this commit | this / before |")
    print("|---|---|---|---|")
    medians = {
        label: {key: statistics.median(t[key] for t in runs) for key in runs[0]}
        for label, runs in times.items()
    }
    for key, a in medians["before"].items():
        b = medians["this commit"][key]
        print(f"| {key} | {fmt_s(a)} | {fmt_s(b)} | {b / a:.2f} |")
    if bounds:  # the bounded solve in plain solves, of each library
        for formulation in ("precommitted", "stagewise"):
            for key in (f"{formulation} dense=False", f"{formulation} dense=False, fastest"):
                a, b = (m[f"bounded robot {key}"] / m[f"robot {key}"] for m in medians.values())
                print(f"| bounded / plain, {key} | {a:.1f}x | {b:.1f}x | {b / a:.2f} |")
    print(flush=True)


def bounded_robot() -> sj.Problem:
    """The robot with P(|(x, y)(3) - (-1, 1)| < 1) >= 0.8 (Markov) and
    P(x(6) <= -1.5) <= 0.1 (Cantelli), both active: `docs/bounds.md`'s example."""
    import equinox as eqx

    robot = examples.robot()
    position = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    ball = sj.ChanceConstraint(position, [-1.0, 1.0], 1.0, 0.8)
    tail = sj.ChanceConstraint([[1.0, 0, 0, 0]], [-1.0], 0.5, 0.9, bound="cantelli")
    stages = (
        eqx.tree_at(lambda s: s.bounds, robot.stages[0], (ball,)),
        eqx.tree_at(lambda s: s.bounds, robot.stages[1], (tail,)),
    )
    return sj.Problem(robot.x0, robot.t0, stages)


def bounds_table(repeats: int, min_total: float, rounds: int = 3) -> None:
    """The bounded robot against the plain robot, alternately in one process."""
    from stochplan_jax import _dual

    plain, bounded = examples.robot(), bounded_robot()
    rows = []
    for formulation in ("precommitted", "stagewise"):
        for dense in (True, False):
            kw = dict(formulation=formulation, dense=dense)

            def solve(problem, kw=kw):
                return jax.block_until_ready(sj.solve(problem, **kw))

            t = time.perf_counter()
            plan = solve(bounded)
            first = time.perf_counter() - t
            solve(plain)
            where = _dual.slots(bounded)
            opts = dict(
                solver=dfx.Dopri8(),
                stepsize_controller=dfx.PIDController(rtol=1e-12, atol=1e-12),
                dt0=None,
                max_steps=4096,
            )
            checks = (False, _dual.failure_messages(bounded, where))

            def search(opts=opts, formulation=formulation, where=where, checks=checks):
                return jax.block_until_ready(
                    _dual.search(
                        bounded, _dual.search_options(opts), formulation, where, checks, True
                    )
                )

            out = search()
            newton, chord = int(out.newton), int(out.iterations) - int(out.newton)

            times = {"plain": [], "bounded": [], "search": []}
            for _ in range(rounds):  # alternately, so that a drift of the machine hits both
                times["plain"].append(median_time(lambda: solve(plain), repeats, min_total))
                times["bounded"].append(median_time(lambda: solve(bounded), repeats, min_total))
                times["search"].append(median_time(search, repeats, min_total))
            t_p, t_b, t_s = (statistics.median(times[k]) for k in ("plain", "bounded", "search"))
            rows.append(
                f"| {formulation} | {dense} | {fmt_s(t_p)} | {fmt_s(t_b)} | {t_b / t_p:.1f}x "
                f"| {int(plan.bounds.iterations)} ({newton} + {chord}) "
                f"| {fmt_s(t_s)} ({t_s / t_b:.0%}) | {fmt_s(first)} |"
            )
            print(rows[-1], flush=True, file=sys.stderr)
    print("## Bounds: the robot with two active chance constraints\n")
    print(
        "Per solve: steady median, JAX defaults; the plain robot and the bounded one timed "
        f"alternately in this process ({rounds} rounds, the median of the rounds' medians). "
        "Ratio = bounded / plain. Iterations: the multiplier search's, Newton + chord "
        "(each one sweep with its first derivatives in the multipliers, a Newton step's "
        "with its second derivatives too, at loosened tolerances; a chord step's at the "
        "solve's, the last Newton step's Hessian held). "
        "Search: the multiplier search alone, and its share of the bounded solve. "
        "First call: trace + compile + one run of the bounded solve.\n"
    )
    print(
        "| formulation | dense | plain robot | bounded robot | ratio "
        "| iterations (Newton + chord) | search (share) | first call |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows) + "\n", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="fewer repeats and small scaling cases (smoke test)"
    )
    parser.add_argument("--no-scaling", action="store_true", help="only the paper examples")
    parser.add_argument("--only-scaling", action="store_true", help="only the scaling tables")
    parser.add_argument(
        "--before",
        type=Path,
        default=None,
        help="a checkout of an earlier commit: time its robot and investment solves "
        "against this commit's, in the same run",
    )
    parser.add_argument(
        "--only-bounds",
        action="store_true",
        help="only the bounds table (and --before's comparison of the plain and the bounded robot)",
    )
    parser.add_argument(
        "--only-noise",
        action="store_true",
        help="only the portfolio table (and --before's comparison)",
    )
    args = parser.parse_args()
    repeats, min_total = (3, 0.2) if args.quick else (15, 2.0)
    ns, Ns = ((2, 8), (1, 10)) if args.quick else ((2, 4, 8, 16, 32, 50), (1, 10, 100))
    header()
    if args.before is not None:
        before_after_table(args.before, repeats, min_total, bounds=args.only_bounds)
    if args.only_bounds:
        bounds_table(repeats, min_total)
        return
    portfolio_table(repeats, min_total)
    if args.only_noise:
        return
    if not args.only_scaling:
        examples_tables(repeats, min_total)
        bounds_table(repeats, min_total)
    if not args.no_scaling:
        scaling_table(
            "Scaling in the state dimension n (2 stages)", [(n, 2) for n in ns], repeats, min_total
        )
        scaling_table(
            "Scaling in the number of stages N (n = 4)", [(4, N) for N in Ns], repeats, min_total
        )


if __name__ == "__main__":
    main()
