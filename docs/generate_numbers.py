"""Write the numbers that the docs pages show, computed by the library, between markers.

A page marks each generated block with a pair of comments, on lines of their own around
a table or a paragraph, or inside a sentence:

    <!-- numbers:portfolio-mid -->
    | $z$ | $z_{mid}$ | ... |
    <!-- /numbers -->

This script computes every block and rewrites the text between its markers; `--check`
writes nothing and fails, with a diff, where a page differs (a last printed digit one
unit off, as another machine rounds it, is not a difference). Blocks drawn from Monte
Carlo runs, or that compile many programs, are *extended* (minutes). `--exact` computes
the cheap blocks only, and of a Monte Carlo table only its exact columns, keeping the
page's Monte Carlo cells. `tests/test_docs.py` checks the cheap blocks in the default
test run and every block under `-m slow` (minutes, outside CI).

    python docs/generate_numbers.py                  # rewrite every block (a few minutes)
    python docs/generate_numbers.py --check          # exit status 1 where a page differs
    python docs/generate_numbers.py --exact --check  # the cheap blocks and columns (seconds)
    python docs/generate_numbers.py portfolio-mid    # the named blocks only

Measured numbers (times, test counts) are not generated here: the pages date them
with the commit they were measured at.
"""

import argparse
import dataclasses
import difflib
import functools
import math
import re
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # as the CLI and the notebooks do

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import stochplan_jax as sp  # noqa: E402

DOCS = Path(__file__).resolve().parent
MARK = re.compile(r"<!-- numbers:([a-z0-9-]+) -->(.*?)<!-- /numbers -->", re.S)
# a cell (between `|`) or a line (one in a block: then the lines in its place) that only
# a Monte Carlo run computes: `--exact` keeps the page's text there
ANY = "\x00monte-carlo\x00"


@dataclasses.dataclass(frozen=True)
class Block:
    page: str
    render: Callable[[bool], str]  # render(monte_carlo): the text, ANY where not computed
    cheap: bool  # render(False) takes seconds: checked by the default test run
    inline: bool  # inside a sentence (else: on lines of its own)
    monte_carlo: bool  # render(True) runs Monte Carlo (minutes)


BLOCKS: dict[str, Block] = {}


def _block(name: str, page: str, *, cheap: bool, inline: bool = False, mc: bool = False):
    def register(render):
        BLOCKS[name] = Block(page, render, cheap, inline, mc)
        return render

    return register


def _pm(x: float, se: float) -> str:
    """`x ± se`, the standard error to two significant digits and `x` to its place."""
    places = max(0, 1 - math.floor(math.log10(se))) if se > 0 else 4
    return f"{x:.{places}f} ± {se:.{places}f}"


def _below(x: float) -> str:
    """A number at the solver's tolerance, as the power of ten above it: `< 1e-9`."""
    return f"< 1e-{math.floor(-math.log10(x))}" if 0 < x < 1 else f"{x:.1e}"


def _e(x: float, places: int = 0) -> str:
    """`8e-7` rather than Python's `8e-07`."""
    return re.sub(r"e([+-])0*(\d)", r"e\1\2", f"{x:.{places}e}").replace("e+", "e")


def _wrap(paragraph: str) -> str:
    return textwrap.fill(paragraph, 88, break_on_hyphens=False, break_long_words=False)


def _row(*cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


# -- the portfolio (docs/portfolio.md) -------------------------------------------------

MARKET = sp.examples.PORTFOLIO_MARKET


@functools.cache
def _portfolio_exact() -> dict:
    """The frontier's exact columns, by the calls `sp.demo.frontier` makes."""
    z = np.asarray(sp.demo.PORTFOLIO_TARGETS)
    exact, kappa = sp.examples.portfolio_frontier(z)
    value = np.array([float(sp.solve(sp.examples.portfolio(z=float(a))).value) for a in z])
    z_mid = np.sqrt(MARKET["x0"] * z)
    mid_value = np.array(
        [
            float(sp.solve(sp.examples.portfolio(z=float(a), z_mid=float(b)), dense=False).value)
            for a, b in zip(z, z_mid, strict=True)
        ]
    )
    mid_exact = sp.examples.portfolio_frontier(z, z_mid=z_mid)[0]
    best = sp.examples.portfolio_frontier(z, z_mid=sp.examples.portfolio_best_mid(z))[0]
    return dict(
        z=z,
        exact=exact,
        value=value,
        kappa=kappa,
        z_mid=z_mid,
        mid_value=mid_value,
        mid_exact=mid_exact,
        best_mid_exact=best,
    )


@functools.cache
def _portfolio_frontier() -> sp.demo.Frontier:
    """The frontier of `stochplan demo portfolio`: its seed (the demo's + 1), paths and step."""
    example = sp.examples.example("portfolio")
    return sp.demo.frontier(n_paths=10_000, seed=1, dt=example.dt)


@_block("portfolio-market", "portfolio.md", cheap=True)
def _market_table(monte_carlo: bool) -> str:
    b, sigma = np.asarray(MARKET["b"]), np.asarray(MARKET["sigma"])
    vol = np.linalg.norm(sigma, axis=1)
    corr = (sigma @ sigma.T) / np.outer(vol, vol)
    _, kappa = sp.examples.portfolio_frontier(1.0)
    T, r, x0 = MARKET["T"], MARKET["r"], MARKET["x0"]
    loadings = ["(" + ", ".join(f"{v:.2f}" if v else "0" for v in row) + ")" for row in sigma]
    lines = [
        "| " + _row(*(f"stock {i + 1}" for i in range(len(b)))),
        _row(*["---"] * (len(b) + 1)),
        _row(r"mean return $b_i$ (1/year)", *(f"{v:.2f}" for v in b)),
        _row(r"loadings $\sigma_i$ (row of $\sigma$)", *loadings),
        _row(r"volatility $\lvert\sigma_i\rvert$", *(f"{v:.3f}" for v in vol)),
        "",
        _wrap(
            f"with the riskless rate $r = {r:g}$, correlations {corr[0, 1]:.2f} (stocks 1–2), "
            f"{corr[0, 2]:.2f} (1–3) and {corr[1, 2]:.2f} (2–3), horizon $T = {T:g}$ years and "
            f"$x_0 = {x0:g}$. Then $\\kappa = {kappa:.6f}$ per year "
            f"($\\kappa T = {kappa * T:.3f}$) "
            f"and $x_0 e^{{rT}} = {x0 * np.exp(r * T):.6f}$. The example's default target is "
            f"$z = {float(sp.examples.portfolio().stages[-1].constraint.alpha[0]):g}$."
        ),
    ]
    return "\n".join(lines)


@_block("portfolio-frontier", "portfolio.md", cheap=True, mc=True)
def _frontier_table(monte_carlo: bool) -> str:
    e = _portfolio_exact()
    f = _portfolio_frontier() if monte_carlo else None
    lines = [
        "| $z$ | closed form | `plan.value` | rel. diff | MC $\\mathrm{Var}\\,x(T)$ "
        "| MC $E\\{x(T)\\}$ | MC $P$(hit) |",
        _row(*["---"] * 7),
    ]
    for k, z in enumerate(e["z"]):
        exact, value = e["exact"][k], e["value"][k]
        rel = abs(value - exact) / exact  # at the solver's tolerance: a bound
        rel = "< 1e-13" if rel < 1e-13 else _e(rel, 1)
        mc = [ANY] * 3
        if f is not None:
            mc = [
                _pm(f.mc_var[k], f.mc_var_se[k]),
                _pm(f.mc_mean[k], f.mc_mean_se[k]),
                _pm(f.hit[k], f.hit_se[k]),
            ]
        lines.append(_row(f"{z:g}", f"{exact:#.10g}", f"{value:#.10g}", rel, *mc))
    if f is None:
        return "\n".join([*lines, "", ANY])
    mean_z = np.abs((f.mc_mean - f.z) / f.mc_mean_se)
    var_z = (f.mc_var - f.exact) / f.mc_var_se
    lines += [
        "",
        _wrap(
            f"In this run the Monte Carlo means meet the targets within {mean_z.max():.1f} "
            f"standard errors, and the variances lie {var_z.min():+.1f} to {var_z.max():+.1f} "
            "standard errors from the closed form (the five runs use independent keys). On the "
            f"Euler grid the target is reached with probability {f.hit.min():.3f} to "
            f"{f.hit.max():.3f} (± {f.hit_se.max():.3f}), against {f.hit_exact:.4f} "
            "continuously monitored (below)."
        ),
    ]
    return "\n".join(lines)


@_block("portfolio-mid", "portfolio.md", cheap=True)
def _mid_table(monte_carlo: bool) -> str:
    e = _portfolio_exact()
    lines = [
        "| $z$ | $z_{mid}$ | `plan.value` | composed closed form | one target | best $z_{mid}$ |",
        _row(*["---"] * 6),
    ]
    for k, z in enumerate(e["z"]):
        lines.append(
            _row(
                f"{z:g}",
                f"{e['z_mid'][k]:.5g}",
                f"{e['mid_value'][k]:#.10g}",
                f"{e['mid_exact'][k]:#.10g}",
                f"{e['exact'][k]:.4g}",
                f"{e['best_mid_exact'][k]:.4g}",
            )
        )
    return "\n".join(lines)


@_block("portfolio-mid-ratio", "portfolio.md", cheap=True, inline=True)
def _mid_ratio(monte_carlo: bool) -> str:
    _, kappa = sp.examples.portfolio_frontier(1.0)
    return f"{1 + np.exp(-kappa * MARKET['T'] / 2):.4f}"


def _gamma_and_kurtosis(z: float = 1.3) -> tuple[float, float]:
    _, kappa = sp.examples.portfolio_frontier(1.0)
    r, T, x0 = MARKET["r"], MARKET["T"], MARKET["x0"]
    gamma = (z - x0 * np.exp((r - kappa) * T)) / (1 - np.exp(-kappa * T))
    s2 = kappa * T  # the log-normal's log-variance; an affine image keeps the kurtosis
    return gamma, np.exp(4 * s2) + 2 * np.exp(3 * s2) + 3 * np.exp(2 * s2) - 3


@_block("portfolio-bound", "portfolio.md", cheap=True, inline=True)
def _bound(monte_carlo: bool) -> str:
    return f"{_gamma_and_kurtosis(1.3)[0]:.3f} for $z = 1.3$"


@_block("portfolio-kurtosis", "portfolio.md", cheap=True, inline=True)
def _kurtosis(monte_carlo: bool) -> str:
    return f"kurtosis {_gamma_and_kurtosis()[1]:.1f}"


@_block("portfolio-hit", "portfolio.md", cheap=True, inline=True)
def _hit(monte_carlo: bool) -> str:
    _, kappa = sp.examples.portfolio_frontier(1.0)
    return f"{sp.examples.portfolio_hit_probability(kappa, MARKET['T']):.4f}"


@_block("portfolio-hit-min", "portfolio.md", cheap=True, inline=True)
def _hit_min(monte_carlo: bool) -> str:
    best = scipy.optimize.minimize_scalar(
        lambda s: sp.examples.portfolio_hit_probability(s, 1.0),
        bounds=(0.05, 5.0),
        method="bounded",
        options={"xatol": 1e-8},
    )
    return f"{best.fun:.4f} (at $\\kappa T = {best.x:.3f}$)"


@_block("portfolio-precommitted", "portfolio.md", cheap=False)
def _precommitted(monte_carlo: bool) -> str:
    T, z = MARKET["T"], 1.5
    plan = sp.solve(sp.examples.portfolio(z=z))
    own = float(sp.moments(plan, np.array([0.0, T / 2, T])).ts_mean[1, 0])
    problem = sp.examples.portfolio(z=z, z_mid=own)
    pre = float(sp.solve(problem, dense=False, formulation="precommitted").value)
    stage = float(sp.solve(problem, dense=False).value)
    return (
        'The precommitted reading (`solve(..., formulation="precommitted")`) constrains the\n'
        "unconditional means instead. With $z_{mid}$ set to the single-target plan's own mean "
        f"at\n$T/2$ ({own:.6f} for $z = {z:g}$, from `sp.moments`), the precommitted "
        f"two-waypoint value is\nthe single target's, {pre:#.10g}, while the stagewise one is "
        f"{stage:#.8g}\n(`notebooks/portfolio.ipynb`)."
    )


@_block("portfolio-tuned", "portfolio.md", cheap=True, inline=True)
def _tuned(monte_carlo: bool) -> str:
    _, kappa = sp.examples.portfolio_frontier(1.0)
    V, q = 0.1, np.exp(-kappa * MARKET["T"])
    riskless = MARKET["x0"] * np.exp(MARKET["r"] * MARKET["T"])
    return f"{riskless + np.sqrt(V * (1 - q) / q):.10f}"


# -- the two readings and the re-planning policy (docs/formulations.md) ---------------

CUTOFFS = (1e-1, 1e-2, 1e-3, 1e-4)
LOOSE = dict(rtol=1e-8, atol=1e-10)  # below 1e-2 the default 1e-12 fails with max_steps


@functools.cache
def _cutoffs() -> list[tuple[float, float, list[float], str]]:
    plan = sp.solve(sp.examples.robot())
    rows = []
    for cutoff in CUTOFFS:
        options, label = {}, "default (1e-12)"
        if cutoff < 1e-2:
            import diffrax

            options = dict(stepsize_controller=diffrax.PIDController(**LOOSE), max_steps=16384)
            label = "rtol 1e-8, atol 1e-10, max_steps 16384"
        mom = sp.moments(plan, policy=sp.Replanning(cutoff=cutoff), **options)
        rows.append((cutoff, float(mom.expected_cost), np.asarray(mom.energy).tolist(), label))
    return rows


@_block("formulations-cutoff", "formulations.md", cheap=False)
def _cutoff_table(monte_carlo: bool) -> str:
    lines = [
        "| cutoff $\\delta$ | expected cost | energy, stage 1 | energy, stage 2 | controller |",
        "|---|---|---|---|---|",
    ]
    for cutoff, cost, energy, label in _cutoffs():
        # the looser tolerances below 1e-2 leave about 0.05 of the cost uncertain
        places = (3, 2) if cutoff >= 1e-2 else (1, 1)
        cells = f"{cost:.{places[0]}f}", *(f"{e:.{places[1]}f}" for e in energy)
        lines.append(_row(f"$10^{{{round(math.log10(cutoff))}}}$", *cells, label))
    return "\n".join(lines)


@_block("formulations-cutoff-growth", "formulations.md", cheap=False, inline=True)
def _cutoff_growth(monte_carlo: bool) -> str:
    rows = _cutoffs()
    first = [energy[0] for _, _, energy, _ in rows]
    growth = (first[-1] - first[0]) / (len(first) - 1)
    return (
        f"Stage 1's energy grows by about {growth:.1f} per decade of $\\delta$.\nStage 2 ends "
        "at rest, where the noise vanishes, and its energy converges\n"
        f"({rows[-1][2][1]:.1f})"
    )


@_block("formulations-replanning-mc", "formulations.md", cheap=False, inline=True, mc=True)
def _replanning_mc(monte_carlo: bool) -> str:
    plan = sp.solve(sp.examples.robot())
    runs = [
        sp.monte_carlo(plan, jax.random.key(0), n_paths=20_000, dt=dt, policy=sp.Replanning())
        for dt in (1e-2, 1e-3)
    ]
    a, b = (_pm(float(mc.cost_mean), float(mc.cost_stderr)) for mc in runs)
    return (
        f"By Monte Carlo (20,000 paths, seed 0) the re-planning cost is {a} at\n"
        f"$dt = 10^{{-2}}$ and {b} at $dt = 10^{{-3}}$. In both regularisations it is far\n"
        f"above the stagewise optimum, {float(plan.value):.3f}"
    )


@functools.cache
def _compare(name: str) -> list[dict]:
    return sp.compare_policies(sp.examples.example(name).problem)


def _compare_table(name: str, header: str) -> str:
    lines = [header, "|---" * header.count(" | ") + "|---|"]
    for row in _compare(name):
        value = "-" if row["value"] is None else f"{row['value']:.8g}"
        policy = row["policy"] + (" (cutoff 0.01)" if row["policy"] == "replanning" else "")
        variances = [v for v in row["waypoint_variance"] if v is not None]
        cells = [", ".join(f"{x:.6g}" for x in v) for v in variances]
        lines.append(
            _row(
                policy,
                value,
                f"{row['expected_cost']:.8g}",
                f"{row['energy']:.6g}",
                _below(row["max_residual"]),
                *cells,
            )
        )
    return "\n".join(lines)


def _ratios(name: str) -> tuple[float, float]:
    stagewise, precommitted, replanning = _compare(name)
    below = 1 - precommitted["value"] / stagewise["value"]
    return below, replanning["expected_cost"] / stagewise["value"]


@_block("formulations-compare-robot", "formulations.md", cheap=False)
def _compare_robot(monte_carlo: bool) -> str:
    header = (
        "| policy | value | expected cost | energy | max residual | Var C X(t_1) "
        "| Var C X(t_2) (diagonal) |"
    )
    return _compare_table("robot", header)


@_block("formulations-robot-ratios", "formulations.md", cheap=False, inline=True)
def _robot_ratios(monte_carlo: bool) -> str:
    below, ratio = _ratios("robot")
    return f"{100 * below:.1f}% below the stagewise one"


@_block("formulations-robot-replanning", "formulations.md", cheap=False, inline=True)
def _robot_replanning(monte_carlo: bool) -> str:
    return f"{_ratios('robot')[1]:.1f} times"


@_block("formulations-compare-investment", "formulations.md", cheap=False)
def _compare_investment(monte_carlo: bool) -> str:
    header = (
        "| policy | value | expected cost | energy | max residual | Var C X(10) "
        "| Var C X(20) | Var C X(30) |"
    )
    return _compare_table("investment", header)


@_block("formulations-investment-ratios", "formulations.md", cheap=False, inline=True)
def _investment_ratios(monte_carlo: bool) -> str:
    below, ratio = _ratios("investment")
    return f"differ by {_e(below)} relative"


@_block("formulations-investment-replanning", "formulations.md", cheap=False, inline=True)
def _investment_replanning(monte_carlo: bool) -> str:
    return f"{_ratios('investment')[1]:.1f} times"


# -- route optimisation (docs/routes.md) ----------------------------------------------


@functools.cache
def _route_mc():
    route = sp.examples.robot_route()
    result = sp.search_route(route)
    # `stochplan route examples/robot_route.json --paths 10000`: key 0, dt 1e-2
    return result, sp.reselect_route(route, result, jax.random.key(0), n_paths=10_000, dt=1e-2)


@_block("routes-reselect", "routes.md", cheap=False, mc=True)
def _route_table(monte_carlo: bool) -> str:
    result, mc = _route_mc()
    route = ", ".join(str(int(j)) for j in result.route)
    f = {
        k: float(getattr(mc, k))
        for k in (
            "open_loop_value",
            "open_loop_mean",
            "open_loop_stderr",
            "feedback_mean",
            "feedback_stderr",
            "difference_mean",
            "difference_stderr",
            "switched",
        )
    }
    return "\n".join(
        [
            "| | cost |",
            "|---|---|",
            f"| open-loop route ({route}), exact value | {f['open_loop_value']:.4f} |",
            f"| open-loop route, Monte Carlo | {_pm(f['open_loop_mean'], f['open_loop_stderr'])} |",
            "| feedback re-selection, Monte Carlo | "
            f"{_pm(f['feedback_mean'], f['feedback_stderr'])} |",
            "| difference (paired, same normals) | "
            f"{_pm(f['difference_mean'], f['difference_stderr'])} |",
            f"| paths that switched route | {100 * f['switched']:.1f} % |",
        ]
    )


@_block("routes-saving", "routes.md", cheap=False, inline=True, mc=True)
def _route_saving(monte_carlo: bool) -> str:
    _, mc = _route_mc()
    saving = -float(mc.difference_mean) / float(mc.open_loop_mean)
    return f"re-selection saves about {100 * saving:.1f}% here"


# -- reading and writing the pages ----------------------------------------------------


def blocks_in(text: str, page: str = "") -> dict[str, str]:
    """The blocks of a page, by name: the text between their markers."""
    found: dict[str, str] = {}
    for match in MARK.finditer(text):
        name = match.group(1)
        if name in found:
            raise ValueError(f"{page}: block {name!r} appears twice")
        found[name] = match.group(2)
    return found


def merge(current: str, generated: str) -> str | None:
    """`generated` with its `ANY` cells and lines taken from `current` (None: no match)."""
    if ANY not in generated:
        return generated
    old, new = current.split("\n"), generated.split("\n")
    if ANY in new and len(old) >= len(new):  # a line ANY: the page's lines in its place
        i, extra = new.index(ANY), len(old) - len(new)
        old[i : i + extra + 1] = ["\n".join(old[i : i + extra + 1])]
    if len(old) != len(new):
        return None
    out = []
    for o, n in zip(old, new, strict=True):
        if n == ANY:
            out.append(o)
        elif ANY not in n:
            out.append(n)
        else:
            cells_o, cells_n = o.split("|"), n.split("|")
            if len(cells_o) != len(cells_n):
                return None
            merged = (c if m.strip() == ANY else m for c, m in zip(cells_o, cells_n, strict=True))
            out.append("|".join(merged))
    return "\n".join(out)


def render(name: str, monte_carlo: bool) -> str:
    """A block's text as it stands between its markers."""
    block = BLOCKS[name]
    text = block.render(monte_carlo)
    return text if block.inline else "\n" + text + "\n"


def update(text: str, generated: dict[str, str], page: str = "") -> tuple[str, list[str]]:
    """The page with the generated blocks written in, and the blocks that could not be."""
    present = blocks_in(text, page)
    problems = [f"{page}: no block {name!r}" for name in generated if name not in present]

    def replace(match):
        name, current = match.group(1), match.group(2)
        if name not in generated:
            return match.group(0)
        merged = merge(current, generated[name])
        if merged is None:
            problems.append(f"{page}: block {name!r} changed shape; run without --exact")
            return match.group(0)
        return f"<!-- numbers:{name} -->{merged}<!-- /numbers -->"

    return MARK.sub(replace, text), problems


# a printed decimal number (a point or an exponent): the rounding of its last digit may
# differ between machines (XLA's code for another CPU rounds otherwise), which a check
# forgives: one unit of the last printed digit
_DECIMAL = re.compile(r"(\d+\.\d+(?:e[-+]?\d+)?|\d+e[-+]?\d+)")


def _last_unit(token: str) -> float:
    mantissa, _, exponent = token.partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 10.0 ** (int(exponent or 0) - decimals)


def agrees(old: str, new: str) -> bool:
    """Whether two renderings of a page say the same: equal but for printed decimal
    numbers of the same form whose last digits differ by at most one unit."""
    old_lines, new_lines = old.splitlines(), new.splitlines()
    if len(old_lines) != len(new_lines):
        return False
    for a, b in zip(old_lines, new_lines, strict=True):
        if a == b:
            continue
        pa, pb = _DECIMAL.split(a), _DECIMAL.split(b)
        if len(pa) != len(pb) or pa[::2] != pb[::2]:  # the text between the numbers
            return False
        for x, y in zip(pa[1::2], pb[1::2], strict=True):
            unit = _last_unit(x)
            if unit != _last_unit(y) or abs(float(x) - float(y)) > 1.001 * unit:
                return False
    return True


def run(names, *, exact: bool, check: bool, docs: Path = DOCS, log=print) -> int:
    """Compute the blocks, then rewrite or check their pages; the exit status."""
    unknown = [n for n in names if n not in BLOCKS]
    if unknown:
        log(f"unknown blocks {unknown}; known: {sorted(BLOCKS)}")
        return 2
    names = [n for n in names or BLOCKS if not exact or BLOCKS[n].cheap]
    pages: dict[str, dict[str, str]] = {}
    for name in names:
        pages.setdefault(BLOCKS[name].page, {})[name] = render(name, not exact)
    status = 0
    for page, generated in pages.items():
        path = docs / page
        old = path.read_text()
        new, problems = update(old, generated, page)
        for problem in problems:
            log(problem)
            status = 1
        if new != old and check and agrees(old, new):
            log(f"{page}: the same numbers, a last printed digit rounded otherwise")
        elif new != old:
            if check:
                log(f"{page} differs from docs/generate_numbers.py:")
                diff = difflib.unified_diff(
                    old.splitlines(), new.splitlines(), page, "numbers", lineterm="", n=0
                )
                log("\n".join(diff))
                status = 1
            else:
                path.write_text(new)
                log(f"wrote {page}")
    return status


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("blocks", nargs="*", help=f"the blocks (default: all): {sorted(BLOCKS)}")
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 on a change")
    parser.add_argument("--exact", action="store_true", help="the cheap blocks and columns only")
    args = parser.parse_args(argv)
    return run(args.blocks, exact=args.exact, check=args.check)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
