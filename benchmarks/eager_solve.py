"""Per-call time of an eager `solve` (the robot and the investment, `dense=False/True`),
against another checkout of the library in the same run.

Each round runs one fresh process per tree, alternating, so that both see the same
machine load. A process warms up with 5 calls, then times 400; the table gives the
minimum over the calls (the least disturbed call, which is what the library's own
overhead changes), one column entry per round:

    .venv/bin/python benchmarks/eager_solve.py --before /path/to/previous/checkout --rounds 3

Prints a markdown table for benchmarks/README.md.
"""

import argparse

from compile import alternate  # benchmarks/compile.py: fresh processes, trees alternating

_CHILD = r"""
import json, time
import jax
jax.config.update("jax_enable_x64", True)
import stochplan_jax as sp

out = {"library": sp.__file__}
for name in ("robot", "investment"):
    problem = getattr(sp.examples, name)()
    for dense in (False, True):
        for _ in range(5):
            jax.block_until_ready(sp.solve(problem, dense=dense).value)
        times = []
        for _ in range(400):
            t = time.perf_counter()
            jax.block_until_ready(sp.solve(problem, dense=dense).value)
            times.append(time.perf_counter() - t)
        out[f"{name} `dense={dense}`"] = min(times)
print("RESULT " + json.dumps(out))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="a checkout of the baseline commit")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    rows = alternate(args.before, args.rounds, _CHILD)
    for name, rs in rows.items():
        libraries = {r.pop("library") for r in rs}
        print(f"{name}: {', '.join(sorted(libraries))}")
    print()
    print("| solve (minimum of 400 calls, per round) | before | now |")
    print("|---|---|---|")
    for key in rows["before"][0]:
        b = ", ".join(f"{1e3 * r[key]:.2f}" for r in rows["before"])
        a = ", ".join(f"{1e3 * r[key]:.2f}" for r in rows["now"])
        print(f"| {key} | {b} ms | {a} ms |")


if __name__ == "__main__":
    main()
