"""The first Monte Carlo call against the number of stages, before and after a change.

Run from the repository root:

    python benchmarks/monte_carlo_stages.py                      # this tree only
    python benchmarks/monte_carlo_stages.py --before ../before   # and an earlier checkout

Each row is one fresh process: it builds the random problem of `benchmarks/memory.py`
(`n = 4`, `N` identically shaped stages), solves it, and times `monte_carlo` with 1024
paths at `dt = 0.05` twice: the first call (tabulating the policy and compiling the
tables' and the chunk's programs) and the second (both compiled). It also reports the
XLA compile time of those two programs (JAX's compile log) and the estimated cost.
With `--before`, the two libraries alternate, row by row.
"""

import argparse
import os
from pathlib import Path

from _fresh import run_json
from memory import PROBLEM

REPO = Path(__file__).resolve().parents[1]

_CODE = (
    r"""
import jax
jax.config.update("jax_enable_x64", True)
import json, logging, re, time
import numpy as np
import stochplan_jax as sj

compiles = []
class Compiles(logging.Handler):
    def emit(self, record):
        pattern = r"Finished XLA compilation of jit\((\w+)\) in ([0-9.e-]+) sec"
        m = re.search(pattern, record.getMessage())
        if m:
            compiles.append((m.group(1), float(m.group(2))))

"""
    + PROBLEM
    + r"""
plan = sj.solve(problem)
jax.block_until_ready(plan)
mc = sj.monte_carlo
assert sj.__file__.startswith("ROOT"), sj.__file__
jax.config.update("jax_log_compiles", True)
handler = Compiles()
for name in ("jax._src.interpreters.pxla", "jax._src.dispatch", "jax._src.compiler"):
    logging.getLogger(name).addHandler(handler)
t = time.perf_counter()
out = mc(plan, jax.random.key(0), n_paths=1024, dt=0.05)
jax.block_until_ready(out)
first = time.perf_counter() - t
jax.config.update("jax_log_compiles", False)
t = time.perf_counter()
jax.block_until_ready(mc(plan, jax.random.key(1), n_paths=1024, dt=0.05))
second = time.perf_counter() - t
tables = sum(s for f, s in compiles if f == "_plan_tables")
chunk = max((s for f, s in compiles if f != "_plan_tables"), default=0.0)
print(json.dumps(dict(first=first, second=second, tables=tables, chunk=chunk,
                      cost=float(out.cost_mean))))
"""
)


def measure(root: Path, n: int, N: int) -> dict:
    code = _CODE.replace("NSTATE", str(n)).replace("NSTAGES", str(N)).replace("ROOT", str(root))
    return run_json(root, code)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", type=Path, default=None, help="an earlier checkout")
    parser.add_argument("--stages", type=int, nargs="+", default=[1, 25, 100])
    parser.add_argument("-n", type=int, default=4, help="the state dimension")
    args = parser.parse_args()
    trees = {"this tree": REPO}
    if args.before is not None:
        trees = {"before": args.before.resolve(), **trees}
    print(f"n = {args.n}, random problem, float64, 1024 paths, dt = 0.05, {os.cpu_count()} CPUs\n")
    print("| tree | N | first call | second call | XLA: tables | XLA: largest other | cost |")
    print("|---|---|---|---|---|---|---|")
    for N in args.stages:
        for label, root in trees.items():
            r = measure(root, args.n, N)
            print(
                f"| {label} | {N} | {r['first']:.2f} s | {r['second'] * 1e3:.1f} ms | "
                f"{r['tables']:.2f} s | {r['chunk']:.2f} s | {r['cost']:.10g} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
