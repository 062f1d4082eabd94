"""First-call (trace + compile + run) and steady times of the robot's solve, moments and
Monte Carlo, against another checkout of the library in the same run.

Each measurement is a fresh Python process (compiled programs live in the process), and
the two trees alternate, so that both see the same machine load:

    .venv/bin/python benchmarks/compile.py --before /path/to/previous/checkout --repeats 3

Prints a markdown table for benchmarks/README.md.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

_CHILD = r"""
import json, time
import jax
jax.config.update("jax_enable_x64", True)
import stochplan_jax as sp

def first(f):
    t = time.perf_counter()
    out = f()
    jax.block_until_ready(out)
    return time.perf_counter() - t, out

def steady(f, k):
    best = float("inf")
    for _ in range(k):
        t = time.perf_counter()
        jax.block_until_ready(f())
        best = min(best, time.perf_counter() - t)
    return best

problem = sp.examples.robot()
t_solve, plan = first(lambda: sp.solve(problem))
t_mom, _ = first(lambda: sp.moments(plan))
mc = lambda n: sp.monte_carlo(plan, jax.random.key(0), n_paths=n, dt=1e-2).cost_mean
t_mc, cost = first(lambda: mc(1000))
out = dict(
    solve_first=t_solve, moments_first=t_mom, mc_first=t_mc,
    solve=steady(lambda: sp.solve(problem).value, 20),
    moments=steady(lambda: sp.moments(plan).mean, 10),
    mc_20k=steady(lambda: mc(20_000), 3),
    value=float(plan.value), cost=float(cost), library=sp.__file__,
)
print("RESULT " + json.dumps(out))
"""


def run(tree: str | None, child: str = _CHILD) -> dict:
    """Run `child` (a script that prints `RESULT <json>`) in a fresh process that imports
    the library of `tree` (None: the installed one); its result. Shared with
    `eager_solve.py`."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = os.path.abspath(tree)
    # from a neutral directory, so that PYTHONPATH (or the installed library) decides
    proc = subprocess.run(
        [sys.executable, "-c", child],
        env=env,
        cwd="/",
        capture_output=True,
        text=True,
        check=True,
    )
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def alternate(before: str, rounds: int, child: str = _CHILD) -> dict:
    """`{"before": [...], "now": [...]}`: `rounds` results of `child` for each tree, the
    checkout `before` and this one alternating. Shared with `eager_solve.py`."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = {"before": [], "now": []}
    for _ in range(rounds):
        rows["before"].append(run(before, child))
        rows["now"].append(run(here, child))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="a checkout of the baseline commit")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rows = alternate(args.before, args.repeats)
    for name, rs in rows.items():
        print(f"{name}: {rs[0]['library']}, value {rs[0]['value']!r}, cost {rs[0]['cost']!r}")
    keys = [
        ("solve_first", "first `solve`", "s"),
        ("moments_first", "first `moments`", "s"),
        ("mc_first", "first `monte_carlo` (1000 paths, dt 1e-2)", "s"),
        ("solve", "`solve`, steady", "ms"),
        ("moments", "`moments`, steady", "ms"),
        ("mc_20k", "`monte_carlo` 20,000 paths, steady", "ms"),
    ]
    print()
    title = f"robot (median of {args.repeats} fresh processes each)"
    print(f"| {title} | before | now | before / now |")
    print("|---|---|---|---|")
    for key, label, unit in keys:
        b = statistics.median(r[key] for r in rows["before"])
        a = statistics.median(r[key] for r in rows["now"])
        scale = 1e3 if unit == "ms" else 1.0
        print(f"| {label} | {b * scale:.3g} {unit} | {a * scale:.3g} {unit} | {b / a:.2f} |")


if __name__ == "__main__":
    main()
