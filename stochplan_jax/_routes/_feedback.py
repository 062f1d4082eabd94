"""Feedback re-selection of the route at the waypoints, evaluated by Monte Carlo.

The open-loop route fixes the node sequence at $t_0$. Re-selection keeps the stagewise
policy on each stage but, at each waypoint $t_k$, given the realised $X(t_k)$ and the
node just targeted, switches to the kept tail (among those valid after that node) whose
cost-to-go $\\hat X(t_k)^T \\hat J_k \\hat X(t_k)$ is smallest, and follows that tail's
stage controller (its multiplier computed from $X(t_k)$). The open-loop tail is always
among those kept, so by induction backward over the waypoints the expected cost of
re-selection is never above the open-loop route's: at $t_k$ the cost-to-go of the chosen
tail is at most the open-loop tail's at every realised state.

Both policies are simulated by Euler-Maruyama on the same grid with the same normals,
every path at once: the per-tail gain tables are gathered per path at every step.
"""

import math

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from .._augmented import coefficients
from ._problem import RouteProblem
from ._search import RouteResult
from ._sweep import stage_gain_tables, sweep_options


class RouteMonteCarlo(eqx.Module):
    """The Monte Carlo comparison of [`stochplan_jax.reselect_route`][].

    **Fields:**

    - `open_loop_value`: the exact stagewise value of the open-loop route.
    - `open_loop_mean`, `open_loop_stderr`: its Monte Carlo cost (mean, standard error).
    - `feedback_mean`, `feedback_stderr`: the same for feedback re-selection.
    - `difference_mean`, `difference_stderr`: feedback minus open loop, path by path
      (the same normals drive both).
    - `switched`: the fraction of paths whose realised node sequence differs from the
      open-loop route.
    - `times`: the simulation grid, `(T+1,)`; `paths`: the first saved paths under
      re-selection, `(K, T+1, n)`; `open_loop_paths`: the same paths under the
      open-loop route; `nodes`: the node sequence each saved path followed, `(K, N)`.
    - `n_paths`, `dt`: the sample size and the nominal step.
    """

    open_loop_value: float = eqx.field(static=True)
    open_loop_mean: float = eqx.field(static=True)
    open_loop_stderr: float = eqx.field(static=True)
    feedback_mean: float = eqx.field(static=True)
    feedback_stderr: float = eqx.field(static=True)
    difference_mean: float = eqx.field(static=True)
    difference_stderr: float = eqx.field(static=True)
    switched: float = eqx.field(static=True)
    times: Float[Array, " T+1"]
    paths: Float[Array, "K T+1 n"]
    open_loop_paths: Float[Array, "K T+1 n"]
    nodes: Int[Array, "K N"]
    n_paths: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)


class _StagePolicy(eqx.Module):
    """The kept tails from one stage: gains on the grid, multiplier maps and forms."""

    ts: Float[Array, " S"]
    h: Float[Array, ""]
    K: Float[Array, "T S+1 m n+1"]  # at the S step starts and the stage end
    L: Float[Array, "T S+1 m p"]
    Lam: Float[Array, "T p n+1"]
    forms: Float[Array, "T n+1 n+1"]
    first: Int[Array, " T"]  # the tail's node at this stage
    child: Int[Array, " T"]
    allowed: Float[Array, "J T"]  # 0 where tail t may follow candidate j of stage k-1


def _policies(route: RouteProblem, result: RouteResult, dt: float, options) -> list:
    starts = [float(route.t0)] + [float(s.t1) for s in route.stages[:-1]]
    out = []
    for k, stage in enumerate(route.stages):
        tails = result.tails[k]
        L = float(stage.t1) - starts[k]
        steps = max(1, math.floor(L / dt + 0.5))  # as `monte_carlo` lays out its grid
        # the step starts and the stage end: the gain there closes the trapezoidal rule
        ts = starts[k] + L * np.arange(steps + 1) / steps
        first = np.asarray(tails.nodes[:, 0])
        nxt = result.tails[k + 1].forms if k + 1 < len(route.stages) else None
        child = np.asarray(tails.child)
        terminals = (
            np.zeros_like(np.asarray(tails.forms)) if nxt is None else np.asarray(nxt)[child]
        )
        alphas = np.asarray(stage.candidates)[first]
        K, Lg, Lam, forms, failed = stage_gain_tables(
            stage.template, starts[k], alphas, terminals, ts, options
        )
        if np.any(np.asarray(failed)):
            raise ValueError(f"`stages[{k}]`: the dense sweep of a kept tail failed.")
        J_prev = 1 if k == 0 else route.stages[k - 1].n_candidates
        allowed = np.full((J_prev, len(first)), np.inf)
        for j, rows in enumerate(tails.after):
            allowed[j, list(rows)] = 0.0
        out.append(
            _StagePolicy(
                jnp.asarray(ts[:-1]),
                jnp.asarray(L / steps),
                K,
                Lg,
                Lam,
                forms,
                jnp.asarray(first),
                jnp.asarray(child),
                jnp.asarray(allowed),
            )
        )
    return out


def _running_cost(stage, pol, sel, lam, i, t, x, ones):
    """The coefficients, the control and the running cost per path at grid point `i`."""
    c = coefficients(stage.template, t)
    xhat = jnp.concatenate([x, ones], axis=1)
    u = -jnp.einsum("pma,pa->pm", pol.K[sel, i], xhat)
    u = u - jnp.einsum("pmi,pi->pm", pol.L[sel, i], lam)
    running = jnp.einsum("pa,ab,pb->p", xhat, c.Qhat, xhat)
    running += 2 * jnp.einsum("pa,am,pm->p", xhat, c.Shat, u)
    running += jnp.einsum("pm,mn,pn->p", u, c.R, u)
    return c, u, running


def _quad(forms, xhat):
    return jnp.einsum("pa,pab,pb->p", xhat, forms, xhat)


@eqx.filter_jit
def _simulate(route, policies, sel0, key, n_paths: int, save: int, feedback):
    x = jnp.broadcast_to(route.x0, (n_paths, route.n))
    ones = jnp.ones((n_paths, 1), x.dtype)
    cost = jnp.zeros(n_paths, x.dtype)
    sel = jnp.full(n_paths, sel0, dtype=int)
    node_prev = jnp.zeros(n_paths, dtype=int)
    saved, nodes, step0 = [x[:save]], [], 0
    for k, (stage, pol) in enumerate(zip(route.stages, policies, strict=True)):
        xhat = jnp.concatenate([x, ones], axis=1)
        if k > 0:
            # a traced switch: both policies share one compiled simulation
            scores = jnp.einsum("pa,tab,pb->pt", xhat, pol.forms, xhat)
            sel = jnp.where(feedback, jnp.argmin(scores + pol.allowed[node_prev], axis=1), sel)
        lam = jnp.einsum("pia,pa->pi", pol.Lam[sel], xhat)
        d = stage.template.d

        def body(carry, xs, stage=stage, pol=pol, sel=sel, lam=lam, d=d, s0=step0):
            x, cost = carry
            i, t = xs
            c, u, running = _running_cost(stage, pol, sel, lam, i, t, x, ones)
            dZ = jnp.sqrt(pol.h) * jax.random.normal(
                jax.random.fold_in(key, s0 + i), (n_paths, d), x.dtype
            )
            dx = pol.h * (x @ c.A.T + u @ c.B.T) + jnp.einsum("pi,iac,pc->pa", x, c.G, dZ)
            x = x + dx
            return (x, cost + pol.h * running), x[:save]

        steps = pol.ts.shape[0]
        x_start = x
        (x, cost), xs_saved = jax.lax.scan(body, (x, cost), (jnp.arange(steps), pol.ts))
        # the left-point sums plus this end correction are the trapezoidal rule, as in
        # `monte_carlo` (the held multiplier's gains are finite at the waypoint)
        f0 = _running_cost(stage, pol, sel, lam, 0, pol.ts[0], x_start, ones)[2]
        t1 = pol.ts[0] + steps * pol.h
        f1 = _running_cost(stage, pol, sel, lam, steps, t1, x, ones)[2]
        cost = cost + 0.5 * pol.h * (f1 - f0)
        step0 += steps
        node = pol.first[sel]
        penalty = stage.template.penalty
        if penalty is not None:
            res = x @ stage.C.T - stage.candidates[node]
            cost = cost + penalty.weight * jnp.sum(res * res, axis=1)
        saved.append(jnp.swapaxes(xs_saved, 0, 1))
        nodes.append(node)
        node_prev = node
        sel = pol.child[sel]
    paths = jnp.concatenate([saved[0][:, None]] + saved[1:], axis=1)
    return cost, jnp.stack(nodes, axis=1), paths


def reselect_route(
    route: RouteProblem,
    result: RouteResult,
    key: PRNGKeyArray,
    n_paths: int = 10_000,
    *,
    dt: float = 1e-2,
    save_paths: int = 20,
    solver: dfx.AbstractSolver = dfx.Dopri8(),
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-12, atol=1e-12),
    max_steps: int | None = 4096,
) -> RouteMonteCarlo:
    """Feedback re-selection against the open-loop route, by Monte Carlo.

    **Arguments:**

    - `route`: the [`stochplan_jax.RouteProblem`][].
    - `result`: a [`stochplan_jax.RouteResult`][] of a backward search (`"exact"`,
      `"dp"` or `"beam"`): its kept tails are the tails re-selection chooses from.
    - `key`: a PRNG key; both policies use the same normals.
    - `n_paths`: the number of paths.
    - `dt`: the nominal Euler-Maruyama step (each stage is split into equal steps).
    - `save_paths`: how many paths to keep for plotting.
    - `solver`, `stepsize_controller`, `max_steps`: passed to diffrax for the dense
      sweeps of the kept tails (`solve`'s defaults).

    **Returns:**

    A [`stochplan_jax.RouteMonteCarlo`][].
    """
    if len(result.tails) != len(route.stages):
        raise ValueError(
            f"`result` must come from a backward search (method 'exact', 'dp' or 'beam'), "
            f"which keeps the tails of every stage; got method {result.method!r}."
        )
    if isinstance(n_paths, bool) or not isinstance(n_paths, (int, np.integer)) or n_paths < 2:
        raise ValueError(f"`n_paths` must be an integer >= 2; got {n_paths!r}.")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"`dt` must be a positive step size; got {dt!r}.")
    options = sweep_options(solver, stepsize_controller, max_steps)
    policies = _policies(route, result, float(dt), options)
    sel0 = int(np.argmin(np.asarray(result.values)))
    save = int(min(max(save_paths, 1), n_paths))
    args = (route, policies, jnp.asarray(sel0), key, int(n_paths), save)
    fb, nodes, paths = _simulate(*args, jnp.asarray(True))
    ol, _, ol_paths = _simulate(*args, jnp.asarray(False))
    fb, ol = np.asarray(fb), np.asarray(ol)
    se = lambda v: float(np.std(v, ddof=1) / math.sqrt(len(v)))  # noqa: E731
    nodes_all = np.asarray(nodes)
    times = np.concatenate([np.asarray(p.ts) for p in policies] + [[float(route.stages[-1].t1)]])
    return RouteMonteCarlo(
        open_loop_value=float(result.value),
        open_loop_mean=float(np.mean(ol)),
        open_loop_stderr=se(ol),
        feedback_mean=float(np.mean(fb)),
        feedback_stderr=se(fb),
        difference_mean=float(np.mean(fb - ol)),
        difference_stderr=se(fb - ol),
        switched=float(np.mean(np.any(nodes_all != np.asarray(result.route)[None], axis=1))),
        times=jnp.asarray(times),
        paths=paths,
        open_loop_paths=ol_paths,
        nodes=jnp.asarray(nodes_all[:save]),
        n_paths=int(n_paths),
        dt=float(dt),
    )
