"""Route search: brute force, pruned exact search and beam search on layered graphs.

Graphs of N stages x J candidates (every candidate of a stage may follow every one of
the previous stage), for the planar robot of `examples.robot` (n = 4, C = the position,
p = 2, velocity-proportional noise of unit intensity, one time unit per stage, variance
weight 1). The candidates of stage k are gates at x = 2 (k + 1) with random heights.

For every graph: the number of admissible sequences; for each method the warm wall time
(a first call with the same shapes compiles beforehand), the sequences whose value at
x0 was computed, the single-stage sweeps, the tails kept per stage and the relative gap
to the exact optimum. Brute force (every sequence solved by `solve`, vmapped) runs where
it is feasible (at most `--brute-max` sequences), in the same run.

    python benchmarks/routes.py            # --quick: the three smallest graphs only
"""

import argparse
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402

GRAPHS = [(3, 3), (4, 4), (5, 4), (6, 5), (8, 6), (10, 6)]
BEAMS = (1, 2, 4)


def robot_graph(N: int, J: int, seed: int = 0, full_state: bool = False) -> sp.RouteProblem:
    rng = np.random.default_rng(seed)
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    B = np.zeros((4, 2))
    B[1, 0] = B[3, 1] = 1.0
    G = np.zeros((4, 4, 2))
    G[1, 1, 0] = G[3, 3, 1] = 1.0
    C = np.eye(4) if full_state else np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    # full state: the gate, crossed at velocity (2, 0)
    node = (
        (lambda y, k: [2.0 * (k + 1), 2.0, y, 0.0])
        if full_state
        else (lambda y, k: [2.0 * (k + 1), y])
    )
    stages = [
        sp.RouteStage(
            k + 1.0,
            A,
            B,
            C=C,
            candidates=[node(y, k) for y in np.sort(rng.uniform(-3, 3, J))],
            G=G,
            weight=1.0,
        )
        for k in range(N)
    ]
    return sp.RouteProblem(np.zeros(4), 0.0, stages)


def timed(fn):
    t = time.perf_counter()
    fn()  # the first call compiles (for these shapes)
    first = time.perf_counter() - t
    t = time.perf_counter()
    out = fn()
    return out, first, time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="the three smallest graphs only")
    parser.add_argument("--brute-max", type=int, default=20000, help="largest brute-force run")
    args = parser.parse_args()
    graphs = GRAPHS[:3] if args.quick else GRAPHS
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__}, float64")
    head = [
        "graph N x J",
        "C",
        "sequences",
        "method",
        "first call",
        "warm call",
        "evaluated",
        "sweeps",
        "tails kept per stage",
        "value",
        "gap to exact",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    cases = (
        [(N, J, False) for N, J in graphs]
        + [(5, 4, True)]
        + ([] if args.quick else [(10, 6, True)])
    )
    for N, J, full in cases:
        route = robot_graph(N, J, full_state=full)
        total = route.count_sequences()
        runs = []
        if total <= args.brute_max:
            runs.append(("brute", lambda r=route: sp.search_route(r, method=sp.Brute())))
        runs.append(("exact", lambda r=route: sp.search_route(r)))
        if full:
            runs.append(("dp", lambda r=route: sp.search_route(r, method=sp.DP())))
        else:
            runs += [
                (
                    f"beam K={K}",
                    lambda r=route, K=K: sp.search_route(r, method=sp.Beam(width=K)),
                )
                for K in BEAMS
            ]
        results = {}
        for name, fn in runs:
            res, first, warm = timed(fn)
            results[name] = res
            ref = results.get("exact")
            if ref is None:
                gap = "-"
            elif res.route == ref.route:
                gap = "0 (same route)"
            else:
                gap = f"{float((res.value - ref.value) / ref.value):.1e}"
            kept = "all" if name == "brute" else str(list(res.survivors))
            cells = [
                f"{N} x {J}",
                "I (full state)" if full else "position",
                f"{total:,}",
                name,
                f"{first:.2f} s",
                f"{warm:.2f} s",
                f"{res.sequences_evaluated:,}",
                f"{res.sweeps:,}",
                kept,
                f"{float(res.value):.10g}",
                gap,
            ]
            print("| " + " | ".join(cells) + " |", flush=True)
        if "brute" in results:
            # the baseline agrees with the exact search
            b, e = results["brute"], results["exact"]
            assert abs(float(b.value - e.value)) <= 1e-9 * abs(float(b.value))


if __name__ == "__main__":
    main()
