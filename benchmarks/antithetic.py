"""Variance reduction of antithetic variates on the paper's examples.

Run from the repository root: `python benchmarks/antithetic.py` (about a minute).
Same key, same number of paths, with and without `antithetic=True`; prints the ratio
of the standard errors (antithetic / plain) of the waypoint means and of the cost. A
ratio r means antithetic sampling is worth 1/r^2 times as many plain paths.
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402


def main():
    n_paths = 2**15
    cases = [
        ("robot", sp.examples.robot(), 1e-3),
        ("investment", sp.examples.investment(), 0.01),
    ]
    print("| problem | waypoint | SE ratio of E{X} per component | SE ratio of the cost |")
    print("|---|---|---|---|")
    for name, problem, dt in cases:
        plan = sp.solve(problem)
        kw = dict(n_paths=n_paths, dt=dt, devices=jax.devices()[:1])
        plain = sp.monte_carlo(plan, jax.random.key(0), **kw)
        anti = sp.monte_carlo(plan, jax.random.key(0), antithetic=True, **kw)
        cost = float(anti.cost_stderr / plain.cost_stderr)
        for k in range(1, len(problem.stages) + 1):
            r = np.asarray(anti.mean_stderr[k]) / np.asarray(plain.mean_stderr[k])
            ratios = ", ".join(f"{v:.2f}" for v in r)
            print(f"| {name} | t_{k} = {float(problem.times[k]):g} | {ratios} | {cost:.2f} |")


if __name__ == "__main__":
    main()
