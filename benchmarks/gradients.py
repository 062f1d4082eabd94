"""Gradient and batching benchmark: reverse mode vs finite differences, vmap vs a loop.

For the robot and the (rescaled) investment problems:

1. the gradient of J_0 with respect to every waypoint weight and waypoint (alpha, beta)
   by reverse mode (RecursiveCheckpointAdjoint and BacksolveAdjoint), as a multiple of
   one value evaluation (target <= 5x), and with diffrax's own checkpoint schedule
   (`checkpoints=90`, which the library's default replaces with one per step), and by
   DirectAdjoint and forward mode (`jax.jacfwd` with `ForwardMode`);
2. central finite differences over the same p scalars (2p solves, a loop of jitted
   solves, and the same 2p solves vmapped), as the baseline: the speedup of reverse mode;
3. 1000 variants of the problem (w_1 on a grid) solved by one `sp.study` call vs a Python
   loop of single jitted solves (target >= 50x).

Times are medians of repeated runs after compilation (compile times are printed apart).

    python benchmarks/gradients.py [--variants 1000] [--repeats 5]
"""

import argparse
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import diffrax as dfx  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import stochplan_jax as sp  # noqa: E402


def _median_time(fn, repeats):
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return float(np.median(out))


def _compile_time(fn):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def tuned_leaves(p):
    """Every waypoint weight, target alpha and penalty centre beta (a penalty that
    follows its constraint has no beta of its own: its centre is the target alpha)."""
    leaves = []
    for s in p.stages:
        if s.penalty is not None:
            leaves.append(s.penalty.weight)
            if not s.penalty.follows_constraint:
                leaves.append(s.penalty.beta)
        if s.constraint is not None:
            leaves.append(s.constraint.alpha)
    return leaves


def gradient_rows(name, problem, repeats):
    flat0, unravel = jax.flatten_util.ravel_pytree(tuned_leaves(problem))
    p = flat0.size

    def value(flat, adjoint=dfx.RecursiveCheckpointAdjoint()):
        q = eqx.tree_at(tuned_leaves, problem, unravel(flat))
        return sp.solve(q, adjoint=adjoint, dense=False).value

    f = jax.jit(value)
    g_rc = jax.jit(jax.grad(value))
    g_bs = jax.jit(jax.grad(lambda x: value(x, dfx.BacksolveAdjoint())))
    # diffrax's own number of checkpoints for max_steps = 4096 (about sqrt(2 max_steps)),
    # given explicitly: the library's default gives one per step where that fits
    g_sw = jax.jit(jax.grad(lambda x: value(x, dfx.RecursiveCheckpointAdjoint(checkpoints=90))))
    # the other ways diffrax differentiates a solve: a bounded loop that stores every
    # step (DirectAdjoint; its buffers are sized by max_steps, here 512), and forward
    # mode, one tangent per tuned scalar
    g_direct = jax.jit(
        jax.grad(
            lambda x: (
                sp.solve(
                    eqx.tree_at(tuned_leaves, problem, unravel(x)),
                    adjoint=dfx.DirectAdjoint(),
                    dense=False,
                    max_steps=512,
                ).value
            )
        )
    )
    g_fwd = jax.jit(jax.jacfwd(lambda x: value(x, dfx.ForwardMode())))
    eye = jnp.eye(p)
    h = 1e-6 * max(1.0, float(jnp.max(jnp.abs(flat0))))
    fd_batch = jax.jit(jax.vmap(value))
    shifts = jnp.concatenate([flat0 + h * eye, flat0 - h * eye])

    def fd_loop():
        vals = [f(flat0 + h * e) for e in eye] + [f(flat0 - h * e) for e in eye]
        return jnp.stack(vals)

    compile_s = {
        k: _compile_time(fn)
        for k, fn in [
            ("value", lambda: f(flat0)),
            ("grad_rc", lambda: g_rc(flat0)),
            ("grad_bs", lambda: g_bs(flat0)),
            ("grad_rc_90", lambda: g_sw(flat0)),
            ("grad_direct", lambda: g_direct(flat0)),
            ("jacfwd", lambda: g_fwd(flat0)),
            ("fd_vmap", lambda: fd_batch(shifts)),
        ]
    }
    t_value = _median_time(lambda: f(flat0), repeats)
    t_rc = _median_time(lambda: g_rc(flat0), repeats)
    t_bs = _median_time(lambda: g_bs(flat0), repeats)
    t_sw = _median_time(lambda: g_sw(flat0), repeats)
    t_direct = _median_time(lambda: g_direct(flat0), repeats)
    t_fwd = _median_time(lambda: g_fwd(flat0), repeats)
    t_fd = _median_time(fd_loop, repeats)
    t_fdv = _median_time(lambda: fd_batch(shifts), repeats)
    vals = fd_batch(shifts)
    fd = (vals[:p] - vals[p:]) / (2 * h)
    g = g_rc(flat0)
    err = float(jnp.max(jnp.abs(fd - g)) / jnp.max(jnp.abs(g)))
    agree = float(jnp.max(jnp.abs(g_bs(flat0) - g)) / jnp.max(jnp.abs(g)))
    print(f"\n## {name}: p = {p} tuned scalars (weights, alpha, beta)")
    print("compile (s): " + ", ".join(f"{k} {v:.1f}" for k, v in compile_s.items()))
    print("| quantity | time | vs one value |")
    print("|---|---|---|")
    print(f"| value J_0 | {t_value * 1e3:.2f} ms | 1 |")
    print(f"| grad, RecursiveCheckpointAdjoint | {t_rc * 1e3:.2f} ms | {t_rc / t_value:.2f}x |")
    print(f"| grad, BacksolveAdjoint | {t_bs * 1e3:.2f} ms | {t_bs / t_value:.2f}x |")
    print(
        f"| grad, RecursiveCheckpointAdjoint(checkpoints=90), diffrax's schedule | "
        f"{t_sw * 1e3:.2f} ms | {t_sw / t_value:.2f}x |"
    )
    print(
        f"| grad, DirectAdjoint (max_steps=512) | {t_direct * 1e3:.2f} ms | "
        f"{t_direct / t_value:.2f}x |"
    )
    print(
        f"| jax.jacfwd, ForwardMode ({p} tangents) | {t_fwd * 1e3:.2f} ms | "
        f"{t_fwd / t_value:.2f}x |"
    )
    print(f"| central FD, loop of {2 * p} solves | {t_fd * 1e3:.2f} ms | {t_fd / t_value:.1f}x |")
    print(f"| central FD, {2 * p} solves vmapped | {t_fdv * 1e3:.2f} ms | {t_fdv / t_value:.1f}x |")
    print(
        f"speedup of reverse mode over FD: {t_fd / t_rc:.1f}x (loop), {t_fdv / t_rc:.1f}x (vmapped)"
    )
    schedule = float(jnp.max(jnp.abs(g_sw(flat0) - g)))
    others = max(
        float(jnp.max(jnp.abs(g_direct(flat0) - g))), float(jnp.max(jnp.abs(g_fwd(flat0) - g)))
    ) / float(jnp.max(jnp.abs(g)))
    print(
        f"max |FD - grad| / max |grad| = {err:.1e}; backsolve vs recursive: {agree:.1e}; "
        f"max |diffrax's schedule - default| = {schedule:.1e}; DirectAdjoint and forward "
        f"mode vs default: {others:.1e}"
    )


def batch_rows(problem, variants, repeats):
    where = lambda p: p.stages[0].penalty.weight  # noqa: E731
    ws = jnp.linspace(0.0, 20.0, variants)

    def value(p):
        return sp.solve(p, dense=False).value

    single = jax.jit(lambda w: value(eqx.tree_at(where, problem, w)))
    batched = lambda: sp.study(value, problem, where=where, values=ws)  # noqa: E731
    c_single, c_batch = _compile_time(lambda: single(ws[0])), _compile_time(batched)
    t_batch = _median_time(batched, repeats)
    loop_n = min(variants, 200)  # the loop's time per solve is flat: time 200, scale up
    t_loop = _median_time(lambda: [single(w) for w in ws[:loop_n]], max(1, repeats // 2))
    t_loop *= variants / loop_n
    same = float(
        jnp.max(
            jnp.abs(
                batched()
                - jnp.stack([single(w) for w in ws[:loop_n]] + [single(w) for w in ws[loop_n:]])
            )
        )
    )
    print(f"\n## {variants} variants of the robot (w_1 on a grid), dense=False")
    print(f"compile (s): single {c_single:.1f}, batched {c_batch:.1f}")
    print("| method | time | per variant |")
    print("|---|---|---|")
    print(f"| Python loop of jitted solves | {t_loop:.3f} s | {t_loop / variants * 1e3:.2f} ms |")
    print(f"| one `sp.study` (vmap) call | {t_batch:.3f} s | {t_batch / variants * 1e3:.3f} ms |")
    print(f"speedup: {t_loop / t_batch:.1f}x; max |batched - loop| = {same:.1e}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(
        f"# gradients benchmark on {platform.machine()} {platform.processor() or ''}, "
        f"{jax.devices()[0].platform}, jax {jax.__version__}"
    )
    gradient_rows("robot", sp.examples.robot(), args.repeats)
    gradient_rows(
        "investment (P0 = 1, weight 0.5)", sp.examples.investment(P0=1.0, weight=0.5), args.repeats
    )
    batch_rows(sp.examples.robot(), args.variants, args.repeats)


if __name__ == "__main__":
    main()
