"""The `stochplan` command line: `demo` (the main job), `solve`, `compare` and `route`."""

import argparse
import os
import sys
import textwrap

import numpy as np

# Nothing here imports JAX at import time: `stochplan --help` answers at once, and each
# command imports the numerical modules when its work starts.

# `--method NAME`: the command line maps names to the library's method objects
METHODS = ("exact", "brute", "dp", "beam")
# the library's `FORMULATIONS` (`_sweep.py`), named here so that parsing needs no JAX
FORMULATIONS = ("stagewise", "precommitted")
# `stochplan demo --help`: what each example is (`demo.DEMOS` holds the same names)
DEMOS = {
    "robot": "the mobile robot of the paper's Sec. 4: a planar double integrator with "
    "velocity noise, steered through two waypoints in a corridor (4 states, 2 controls)",
    "investment": "the home investment of the paper's Sec. 3: principal P and home value "
    "V with one shared market noise; the cash value V - P meets targets at 10, 20, 30 years",
    "chemostat": "a chemostat (our model, named in the paper's Sec. 1): biomass and "
    "substrate steered by the dilution rate, the biomass lowered by 1 g/L at 12 h and "
    "returned at 24 h",
    "portfolio": "the mean-variance portfolio of Zhou & Li (2000) in a 3-stock market: "
    "control-dependent noise, the efficient frontier against its closed form, the "
    "probability of reaching the target",
}


def _fmt(x) -> str:
    if x is None:
        return "-"
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    return "[" + ", ".join(f"{v:.6g}" for v in arr) + "]"


_READINGS = {
    "stagewise": "each waypoint constraint holds given the state at the previous waypoint",
    "precommitted": "each waypoint constraint holds for the mean from (t0, x0)",
}


def _named(x, names) -> str:
    """A vector with its components named (`x=-1, vx=0`), or plain without names."""
    if names is None or x is None:
        return _fmt(x)
    arr = np.atleast_1d(np.asarray(x, dtype=float))
    return "[" + ", ".join(f"{n}={v:.6g}" for n, v in zip(names, arr, strict=True)) + "]"


def summary(result: dict, problem) -> str:
    """A short human-readable summary of a result dict from `result_dict`.

    The state vectors are printed with the result's `state_names`, when it has them.
    """
    s0 = problem.stages[0]
    names = result.get("state_names")
    lines = [
        f"problem      {result['name']}  (n={problem.n}, m={s0.m}, d={s0.d}, "
        f"{len(problem.stages)} stage{'s' if len(problem.stages) > 1 else ''})",
        f"formulation  {result['formulation']} ({_READINGS[result['formulation']]})",
        f"value        J_0(x0) = {result['value']:.10g}",
        f"expected     cost of the policy (exact moments) = {result['expected_cost']:.10g}"
        f"  (relative difference {result['relative_identity_error']:.1e})",
    ]
    for k, st in enumerate(result["stages"]):
        var = st["output_variance"]
        std = None if var is None else np.sqrt(np.clip(np.diag(np.asarray(var)), 0, None))
        lines += [
            "",
            f"stage {k + 1}, ending at t = {st['t']:.6g}",
            f"  E{{X(t)}}               {_named(st['mean'], names)}",
            f"  constraint residual    {_fmt(st['constraint_residual'])}",
            f"  constrained output std {_fmt(std)}",
            f"  expected running cost  {st['running_cost']:.6g}   penalty {st['penalty_cost']:.6g}",
        ]
    return "\n".join(lines)


def monte_carlo_summary(mc: dict, result: dict) -> str:
    """The Monte Carlo lines of the summary, against the exact moments in `result`."""
    z = mc.get("cost_z")
    names = result.get("state_names")
    lines = [
        "",
        f"Monte Carlo  {mc['paths']} paths, {mc['engine']}, dt = {mc['dt']:g}, seed {mc['seed']}"
        + (", antithetic" if mc["antithetic"] else "")
        + (
            f"  (resumed {mc['resumed_chunks']} of {mc['chunks']} chunks)"
            if mc["resumed_chunks"]
            else ""
        ),
        f"  cost         {mc['cost_mean']:.6g} +- {mc['cost_stderr']:.2g} "
        f"(exact {result['expected_cost']:.6g}" + (f", z = {z:+.2f})" if z is not None else ")"),
        "  (z: Monte Carlo minus exact, in standard errors; includes the O(dt) bias of the steps)",
    ]
    for k, (st, ex) in enumerate(zip(mc["stages"], result["stages"], strict=True)):
        zs = (np.asarray(st["mean"]) - np.asarray(ex["mean"])) / np.where(
            np.asarray(st["mean_stderr"]) > 0, st["mean_stderr"], 1.0
        )
        lines.append(
            f"  stage {k + 1}      E{{X}} {_named(st['mean'], names)}  z {_fmt(zs)}  "
            f"({st['steps']} steps of {st['step_size']:.3g})"
        )
    return "\n".join(lines)


def _solve_command(args) -> int:
    import jax

    from ._io import monte_carlo_dict, result_dict, write_json_atomic
    from ._moments import moments
    from ._monte_carlo._run import monte_carlo
    from ._sweep import solve

    name, problem, labels = _problem_arg(args.file)
    plan = solve(problem, formulation=args.formulation)
    mom = moments(plan)
    result = result_dict(name, plan, mom, labels)
    print(summary(result, problem))
    if args.paths is not None:
        mc = monte_carlo(
            plan,
            jax.random.key(args.seed),
            n_paths=args.paths,
            dt=args.dt,
            chunk=args.chunk,
            antithetic=args.antithetic,
            checkpoint=args.checkpoint,
            progress=True,
        )
        result["monte_carlo"] = monte_carlo_dict(mc, args.seed, args.dt, exact=mom)
        print(monte_carlo_summary(result["monte_carlo"], result))
    if args.out is not None:
        write_json_atomic(result, args.out)
        print(f"\nwrote {args.out}")
    return 0


def compare_table(name: str, rows: list[dict], cutoff: float) -> str:
    """The `stochplan compare` table from [`stochplan_jax.compare_policies`][] rows."""
    stages = len(rows[0]["waypoint_variance"])
    head = ["policy", "value", "expected cost", "energy E int u^2 dt", "max residual"]
    head += [f"Var C X(t_{k + 1})" for k in range(stages)]
    lines = [f"problem {name}: three policies, exact moments", ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in rows:
        cells = [
            r["policy"] + (f" (cutoff {cutoff:g})" if r["policy"] == "replanning" else ""),
            "-" if r["value"] is None else f"{r['value']:.8g}",
            f"{r['expected_cost']:.8g}",
            f"{r['energy']:.6g}",
            f"{r['max_residual']:.1e}",
        ]
        cells += [_fmt(v) for v in r["waypoint_variance"]]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "value: J_0(x0), the optimal expected cost from x0 (- for re-planning, which has "
        "none); expected cost: the policy's expected total cost, from its exact moments; "
        "energy: the expected control energy E int |u|^2 dt; max residual: the largest "
        "miss of a waypoint constraint in mean, max_k |E{C_k X(t_k)} - alpha_k|; "
        "Var C X(t_k): the variance of each constrained output at waypoint k.",
        "",
        "stagewise: each constraint holds given the state at the previous waypoint (the "
        "paper's DP); precommitted: each holds for the mean from (t0, x0), the printed "
        "problem's optimum; replanning: the stagewise multiplier re-solved from the "
        "current state at every instant, not optimal under noise (its cost grows as the "
        "cutoff shrinks).",
    ]
    return "\n".join(lines)


def _compare_command(args) -> int:
    from ._compare import compare_policies
    from ._io import write_json_atomic
    from ._policies import Replanning

    name, problem, _ = _problem_arg(args.file)
    rows = compare_policies(problem, replanning=Replanning(cutoff=args.cutoff))
    print(compare_table(name, rows, args.cutoff))
    if args.out is not None:
        write_json_atomic(
            {"name": name, "replanning_cutoff": args.cutoff, "policies": rows}, args.out
        )
        print(f"\nwrote {args.out}")
    return 0


def route_summary(result: dict) -> str:
    """A short human-readable summary of a `route_result_dict`."""
    lines = [
        f"route problem  {result['name']}  (stagewise formulation)",
        f"method         {result['method']}"
        + (f" (beam width {result['beam_width']})" if result["beam_width"] else ""),
        f"route          {result['route']}  (candidate index per stage)",
        *(
            f"  waypoint {k + 1}   t = {w['t']:g}: candidate {w['candidate']}, "
            f"C x = {_fmt(w['target'])}"
            for k, w in enumerate(result.get("waypoints", []))
        ),
        f"value          J_0(x0; route) = {result['value']:.10g}",
        f"sequences      {result['sequences_evaluated']} evaluated of "
        f"{result['sequences_total']} admissible; {result['sweeps']} single-stage sweeps",
        "partial routes kept by the pruning, per stage (routes from that stage to the end "
        f"that could still be optimal): {result['survivors']} of {result['tails_total']}",
    ]
    mc = result.get("reselection")
    if mc is not None:
        (ol, ol_se), (fb, fb_se), (df, df_se) = (
            mc["open_loop_mc"],
            mc["feedback_mc"],
            mc["difference"],
        )
        lines += [
            "",
            f"Monte Carlo    {mc['paths']} paths, Euler-Maruyama dt = {mc['dt']:g}, same normals",
            f"  open-loop route      {ol:.6g} +- {ol_se:.2g}  (exact {mc['open_loop_value']:.6g})",
            f"  feedback reselection {fb:.6g} +- {fb_se:.2g}",
            f"  difference           {df:+.4g} +- {df_se:.2g}  ({100 * mc['switched']:.1f}% of "
            "paths switched route)",
        ]
    return "\n".join(lines)


def _route_command(args) -> int:
    import jax

    from ._io import write_json_atomic
    from ._routes._feedback import reselect_route
    from ._routes._files import read_route_file, route_result_dict
    from ._routes._search import DP, Beam, Brute, Exact, search_route

    if args.method == "beam" and args.beam_width is None:
        raise ValueError("`--method beam` needs `--beam-width K` (a positive integer).")
    if args.method != "beam" and args.beam_width is not None:
        raise ValueError(
            f"`--beam-width` applies to `--method beam` only; got --method {args.method}."
        )
    if args.method == "beam":
        method = Beam(width=args.beam_width)
    else:
        method = {"exact": Exact, "brute": Brute, "dp": DP}[args.method]()
    name, route = read_route_file(args.file)
    result = search_route(route, method=method)
    mc = None
    if args.paths is not None:
        if isinstance(result.method, Brute):
            result_for_mc = search_route(route)  # re-selection needs every stage's tails
        else:
            result_for_mc = result
        mc = reselect_route(route, result_for_mc, jax.random.key(args.seed), args.paths, dt=args.dt)
    out = route_result_dict(name, result, mc, route)
    print(route_summary(out))
    if args.out is not None:
        write_json_atomic(out, args.out)
        print(f"\nwrote {args.out}")
    return 0


def _demo_command(args) -> int:
    from ._io import result_dict
    from .demo import run_demo

    result = run_demo(
        args.example, n_paths=args.paths, seed=args.seed, outdir=args.outdir, log=_flush_print
    )
    print()
    names = {"state_names": result.example.state_labels}
    example = result.example
    print(summary(result_dict(example.title, result.plan, result.moments, names), example.problem))
    print()
    print("exact moments against Monte Carlo")
    print(result.table)
    print(f"\nwrote {result.figure}")
    return 0


def _flush_print(line: str) -> None:
    print(line, flush=True)


def _problem_arg(file):
    from . import examples
    from ._io import read_problem

    if file is None:
        robot = examples.example("robot")
        names = {"state_names": robot.state_labels, "control_names": robot.control_labels}
        return "robot (built-in example, paper Sec. 4)", robot.problem, names
    return read_problem(file)


def _clean_message(text: str) -> str:
    """The library's own words from an error raised inside jit (no JAX stack frames)."""
    marker = "EquinoxRuntimeError: "
    if marker in text:
        text = text.rsplit(marker, 1)[1]
    text = text.split("\n\n-------------------")[0].strip()
    # the library's advice is for its callers; a command-line user edits the file
    return text.replace(_LIBRARY_ADVICE, _FILE_ADVICE)


_LIBRARY_ADVICE = "Pass `throw=False` to get `plan.result` instead of this error."
_FILE_ADVICE = (
    "In the problem file: check that `dynamics.B` moves the outputs that "
    "`stages[k].constraint.C` constrains, give the stage more time (`stages[k].t`), or "
    "replace the constraint by a penalty (`stages[k].penalty`)."
)


def _count(text: str) -> int:
    """A positive integer, also written as 1e6."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if not value.is_integer() or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(value)


def _one_cpu_device_per_core() -> None:
    """Ask JAX for one CPU device per core, if it has not started its backends yet.

    `monte_carlo` spreads its chunks over the devices, and a single XLA CPU device does
    not keep two cores busy (measured 1.6x with 2 devices on 2 cores; see
    benchmarks/README.md). Nothing changes for GPUs or for `solve`, and nothing happens
    when the user has set the device count (`XLA_FLAGS` or `JAX_NUM_CPU_DEVICES`) or JAX
    is already running (or too old to have the `jax_num_cpu_devices` option).
    """
    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    count = getattr(jax.config, "jax_num_cpu_devices", None)
    if "xla_force_host_platform_device_count" in flags or count is None or count > 0:
        return
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # the backends are running: the device count is fixed
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the `stochplan` command line.

    **Arguments:**

    - `argv`: the arguments (default: `sys.argv[1:]`).

    **Returns:**

    The exit status: 0 on success, 2 on bad input.
    """
    parser = argparse.ArgumentParser(
        prog="stochplan", description="Stochastic trajectory planning (stochplan_jax)."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p_solve = sub.add_parser("solve", help="solve a problem file and print a summary")
    p_solve.add_argument(
        "file",
        nargs="?",
        default=None,
        help="problem file (.json or .toml); default: the built-in robot example",
    )
    p_solve.add_argument("--out", default=None, help="write the result as JSON here")
    p_solve.add_argument(
        "--formulation",
        choices=FORMULATIONS,
        default="stagewise",
        help="stagewise (default; the paper's dynamic programme: each constraint holds "
        "given the state at the previous waypoint) or precommitted (each holds for the "
        "mean from (t0, x0): the printed problem's exact optimum)",
    )
    mc = p_solve.add_argument_group("Monte Carlo (optional)")
    mc.add_argument("--paths", type=_count, default=None, help="simulate this many paths")
    mc.add_argument("--dt", type=float, default=1e-3, help="nominal step size (default 1e-3)")
    mc.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    mc.add_argument("--chunk", type=_count, default=None, help="paths per chunk (memory bound)")
    mc.add_argument("--antithetic", action="store_true", help="use antithetic pairs")
    mc.add_argument(
        "--checkpoint", default=None, help="save progress here after each chunk; resume from it"
    )
    p_cmp = sub.add_parser(
        "compare", help="the stagewise, precommitted and re-planning policies side by side"
    )
    p_cmp.add_argument("file", nargs="?", default=None, help="problem file; default: robot")
    p_cmp.add_argument(
        "--cutoff",
        type=float,
        default=1e-2,
        help="the re-planning policy's cutoff delta, a fraction of each stage (default 1e-2)",
    )
    p_cmp.add_argument("--out", default=None, help="write the comparison as JSON here")
    p_demo = sub.add_parser(
        "demo",
        help="solve a paper example, check it by Monte Carlo, write its figure",
        description="Solve a worked example, check its exact moments by Monte Carlo,\n"
        "print the comparison and write its figure (PNG).",
        epilog="examples:\n"
        + "\n".join(
            textwrap.fill(f"{k}: {v}", 88, initial_indent="  ", subsequent_indent="    ")
            for k, v in DEMOS.items()
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p_demo.add_argument(
        "example", nargs="?", default="robot", choices=DEMOS, help="which (default: robot)"
    )
    p_demo.add_argument(
        "--paths", type=_count, default=10_000, help="Monte Carlo paths (default 10000)"
    )
    p_demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p_demo.add_argument("--outdir", default="stochplan-demo", help="where to write PNGs")
    p_route = sub.add_parser(
        "route", help="the optimal route through a layered graph of candidate waypoints"
    )
    p_route.add_argument("file", help="route file (.json or .toml)")
    p_route.add_argument("--out", default=None, help="write the result as JSON here")
    p_route.add_argument(
        "--method",
        choices=METHODS,
        default="exact",
        help="exact (pruned backward search, default), brute (every sequence), dp (square "
        "C_k only) or beam (needs --beam-width)",
    )
    p_route.add_argument("--beam-width", type=_count, default=None, help="the beam's width K")
    p_route.add_argument(
        "--paths", type=_count, default=None, help="also compare feedback re-selection by MC"
    )
    p_route.add_argument("--dt", type=float, default=1e-2, help="MC step size (default 1e-2)")
    p_route.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    args = parser.parse_args(argv)
    # the work starts here, and JAX with it. An entry point chooses the precision (the
    # library never does): the examples need float64.
    import jax

    jax.config.update("jax_enable_x64", True)
    _one_cpu_device_per_core()
    commands = {
        "compare": _compare_command,
        "demo": _demo_command,
        "route": _route_command,
        "solve": _solve_command,
    }
    try:
        return commands[args.command](args)
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        sys.stderr.close()
        return 0
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        message = _clean_message(str(e))
        print(f"stochplan: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
