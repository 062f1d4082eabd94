"""Peak memory of a dense plan against the number of stages, before and after a change.

Run from the repository root:

    python benchmarks/memory.py                      # this tree only
    python benchmarks/memory.py --before ../before   # and a checkout of an earlier commit

Each row is one fresh process (peak resident memory is a per-process figure): it builds
a random problem of `n = 4` with `N` identically shaped stages (one `lax.scan`), solves
it with `dense=True` (the default) or `dense=False`, evaluates `P(t)` on every stage,
and reports the process's peak resident set size (`ru_maxrss`), the bytes held by the
plan's arrays, the first call (trace, compile and run) and the steady time per solve
(the median of 5). With `--before`, the two libraries alternate, row by row.
"""

import argparse
import os
from pathlib import Path

from _fresh import run_json

REPO = Path(__file__).resolve().parents[1]

# the random problem of n = NSTATE and N = NSTAGES identically shaped stages, as
# `problem` (benchmarks/monte_carlo_stages.py builds the same one)
PROBLEM = r"""
n, N = NSTATE, NSTAGES
rng = np.random.default_rng(0)
m, p = 2, 2
A = rng.normal(size=(n, n)) / np.sqrt(n) - 0.5 * np.eye(n)
B = rng.normal(size=(n, m))
G = 0.1 * rng.normal(size=(n, n, 2)) / np.sqrt(n)
stages = tuple(
    sj.Stage(k + 1.0, A, B, G=G, Q=np.eye(n),
             constraint=sj.Constraint(np.eye(n)[:p], rng.normal(size=p)),
             penalty=sj.Penalty(0.1))
    for k in range(N)
)
problem = sj.Problem(rng.normal(size=n), 0.0, stages)
"""

_CODE = (
    r"""
import jax
jax.config.update("jax_enable_x64", True)
import json, resource, statistics, time
import numpy as np
import stochplan_jax as sj
dense = DENSE
"""
    + PROBLEM
    + r"""
t = time.perf_counter()
plan = sj.solve(problem, dense=dense)
jax.block_until_ready(plan)
first = time.perf_counter() - t
if dense:
    jax.block_until_ready([s.P(0.5 * (s.t0 + s.t1)) for s in plan.stages])
steady = []
for _ in range(5):
    t = time.perf_counter()
    jax.block_until_ready(sj.solve(problem, dense=dense))
    steady.append(time.perf_counter() - t)
held = sum(x.nbytes for x in jax.tree.leaves(plan) if hasattr(x, "nbytes"))
steps = max(int(s.num_steps) for s in plan.stages)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
assert sj.__file__.startswith("ROOT"), sj.__file__
print(json.dumps(dict(peak=peak, held=held, first=first, steady=statistics.median(steady),
                      steps=steps, value=float(plan.value))))
"""
)


def measure(root: Path, n: int, N: int, dense: bool) -> dict:
    code = _CODE.replace("NSTATE", str(n)).replace("NSTAGES", str(N))
    code = code.replace("DENSE", str(dense)).replace("ROOT", str(root))
    return run_json(root, code)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", type=Path, default=None, help="an earlier checkout")
    parser.add_argument("--stages", type=int, nargs="+", default=[25, 50, 100, 200])
    parser.add_argument("-n", type=int, default=4, help="the state dimension")
    args = parser.parse_args()
    trees = {"this tree": REPO}
    if args.before is not None:
        trees = {"before": args.before.resolve(), **trees}
    print(f"n = {args.n}, random problem, float64, {os.cpu_count()} CPUs\n")
    print("| tree | N | dense | peak RSS | plan's arrays | first call | steady | steps | value |")
    print("|---|---|---|---|---|---|---|---|---|")
    for N in args.stages:
        for dense in (True, False):
            for label, root in trees.items():
                r = measure(root, args.n, N, dense)
                print(
                    f"| {label} | {N} | {dense} | {r['peak'] / 2**30:.2f} GiB | "
                    f"{r['held'] / 2**20:.1f} MiB | {r['first']:.2f} s | "
                    f"{r['steady'] * 1e3:.1f} ms | {r['steps']} | {r['value']:.12g} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
