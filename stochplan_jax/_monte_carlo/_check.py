"""A Monte Carlo run against the exact moments: z-scores, the step's bias, a smaller step.

The exact moments of a plan ([`stochplan_jax.moments`][]) carry no time-step error; a
Monte Carlo estimate carries its sampling error, which its standard error measures, and
the weak bias of the time step, which nothing in the estimate measures. Where the two
disagree by many standard errors, the bias is the likely cause, and because the Euler
scheme's weak bias is about proportional to the step, the size of the disagreement says
how much smaller a step would hide it.
"""

import math
import warnings

import equinox as eqx
import jax
import numpy as np

from .._custom_types import is_concrete
from .._moments import Moments
from ._checks import check_n_paths
from ._results import MonteCarlo

# |z| beyond which an estimate and its exact value are said to disagree: the house's
# "within 4 standard errors" (a chance exceedance for one quantity: 6e-5)
THRESHOLD = 4.0
# a difference larger than this fraction of the exact value (of the exact standard
# deviation, for a mean) is not put down to the step. Euler's weak bias at a step that
# resolves the dynamics is a few per cent (the robot at dt = 1e-2: 4% of a standard
# deviation, its worst mean), at most some tens (a geometric Brownian motion's second
# moment at sigma^2 t = 30, dt = 1e-2: 14% low); the unit-volatility investment's sample
# variances at t = 20, 30 are 80-99.9% below the exact ones at any step (heavy tails),
# with |z| of 30 to 10^4
MAX_STEP_BIAS = 0.5


class StepBiasWarning(UserWarning):
    """A Monte Carlo estimate differs from its exact value by more than the threshold.

    Raised by [`stochplan_jax.check_monte_carlo`][]; its message names the quantity, the
    likely cause (the time step's $O(dt)$ weak bias) and a smaller step.
    """


class MonteCarloCheck(eqx.Module):
    """Monte Carlo estimates against their exact values, from [`stochplan_jax.check_monte_carlo`][].

    Each z-score is (Monte Carlo minus exact) / standard error; it is NaN where the
    standard error is zero or not a number (the deterministic $X(t_0)$, or fewer than
    two sampling units).

    **Fields:**

    - `cost_z`: of the expected cost.
    - `output_mean_z`, `output_var_z`: per stage, of the constrained output's mean and
      variances, `(p,)` (None without a constraint).
    - `mean_z`, `var_z`: of the state's mean and variances at the waypoint times,
      `(N+1, n)`.
    - `max_abs_z`: the largest $|z|$ (NaN if no z-score is defined); `worst`: the
      quantity it belongs to, in words.
    - `exceeding`: `((quantity, z, relative difference), ...)` for every $|z|$ above
      `threshold`, the largest first. The relative difference is $|\text{Monte Carlo} -
      \text{exact}|$ over the exact value (the cost, a variance) or over the exact
      standard deviation (a mean).
    - `heavy_tailed`: the quantities of `exceeding` whose relative difference is above
      one half: too large for a step bias (see [`stochplan_jax.check_monte_carlo`][]).
    - `flagged`: whether any $|z|$ exceeds `threshold`.
    - `threshold`: the $|z|$ beyond which a difference is flagged.
    - `step`: the largest step the run took (`max(mc.step_sizes)`); `n_paths`: its paths.
    - `suggested_dt`: when a difference is put down to the step, a step that should
      bring it down to about one standard error at `n_paths` paths (see
      [`stochplan_jax.check_monte_carlo`][]); None otherwise.
    - `message`: the verdict in words.
    """

    cost_z: float
    output_mean_z: tuple
    output_var_z: tuple
    mean_z: np.ndarray
    var_z: np.ndarray
    max_abs_z: float = eqx.field(static=True)
    worst: str = eqx.field(static=True)
    exceeding: tuple = eqx.field(static=True)
    heavy_tailed: tuple = eqx.field(static=True)
    flagged: bool = eqx.field(static=True)
    threshold: float = eqx.field(static=True)
    step: float = eqx.field(static=True)
    n_paths: int = eqx.field(static=True)
    suggested_dt: float | None = eqx.field(static=True)
    message: str = eqx.field(static=True)


def _z(estimate, exact, stderr) -> np.ndarray:
    """(estimate - exact) / stderr, NaN where the standard error is not positive and finite."""
    se = np.asarray(stderr, dtype=float)
    ok = np.isfinite(se) & (se > 0)
    diff = np.asarray(estimate, dtype=float) - np.asarray(exact, dtype=float)
    return np.where(ok, diff / np.where(ok, se, 1.0), np.nan)


def _diag(x):
    return None if x is None else np.diag(np.asarray(x, dtype=float))


def round_down_125(x: float) -> float:
    """The largest $\\{1, 2, 5\\} \\times 10^e$ not above `x > 0`."""
    power = 10.0 ** math.floor(math.log10(x))
    # a tolerance: 2e-4 / 1e-4 must read as 2, not 1.9999999999999998
    mantissa = max(c for c in (1.0, 2.0, 5.0) if c <= x / power * (1 + 1e-12))
    return float(f"{mantissa * power:.1g}")


class Verdict(eqx.Module):
    """What [`verdict`][] found: the fields of the same names of `MonteCarloCheck`."""

    max_abs_z: float = eqx.field(static=True)
    worst: str = eqx.field(static=True)
    exceeding: tuple = eqx.field(static=True)
    heavy_tailed: tuple = eqx.field(static=True)
    suggested_dt: float | None = eqx.field(static=True)
    message: str = eqx.field(static=True)


def _listed(items: tuple) -> str:
    head, z, r = items[0]
    return f"largest: {head}, z = {z:+.1f}, off by {100 * r:.3g}%"


def verdict(
    scores: list[tuple[str, float, float]],
    *,
    step: float,
    n_paths: int,
    threshold: float,
    engine: str,
) -> Verdict:
    """Judge named z-scores: flag, attribute to the step or to heavy tails, suggest a step.

    **Arguments:**

    - `scores`: `(quantity, z, relative difference)` triples; NaN z-scores are skipped.
    - `step`: the largest step of the run; `n_paths`: its paths; `engine`: its engine's name.
    - `threshold`: the $|z|$ beyond which a difference is flagged.

    **Returns:**

    The [`Verdict`][].
    """
    n_paths = check_n_paths(n_paths)
    defined = [(q, float(z), abs(float(r))) for q, z, r in scores if math.isfinite(z)]
    if not defined:
        message = (
            "no z-scores: the standard errors are undefined (fewer than 2 sampling units), "
            "so the Monte Carlo run cannot be checked against the exact moments."
        )
        return Verdict(math.nan, "", (), (), None, message)
    worst, z_max, _ = max(defined, key=lambda e: abs(e[1]))
    exceeding = tuple(
        sorted((e for e in defined if abs(e[1]) > threshold), key=lambda e: -abs(e[1]))
    )
    if not exceeding:
        message = (
            f"Monte Carlo agrees with the exact moments: all {len(defined)} |z| <= "
            f"{threshold:g} (largest {abs(z_max):.2f}, {worst})."
        )
        return Verdict(abs(z_max), worst, (), (), None, message)
    # NaN (no exact spread to measure it by) counts as a plausible step bias
    step_like = tuple(e for e in exceeding if not e[2] > MAX_STEP_BIAS)
    tails = tuple(e for e in exceeding if e[2] > MAX_STEP_BIAS)
    message = (
        f"Monte Carlo differs from the exact moments by more than {threshold:g} standard "
        f"errors in {len(exceeding)} of {len(defined)} quantities."
    )
    suggested = None
    if step_like:
        name, z, _ = step_like[0]
        suggested = round_down_125(step / abs(z))
        message += (
            f" The likely cause of {'all' if not tails else len(step_like)} of them"
            f" (largest: {name}, z = {z:+.1f}) is the O(dt) weak bias of the time step "
            f"({step:.3g}, {engine}), about proportional to the step and not reduced by "
            f"more paths. Try dt = {suggested:g} (the step / that |z|, rounded down to 1, 2 "
            f"or 5 x 10^e: {step / suggested:.3g}x the steps), which should bring it to about "
            f"one standard error at {n_paths} paths (more paths need a smaller step still); "
            "if it does not, look elsewhere."
        )
    if tails:
        message += (
            f" {'All' if not step_like else len(tails)} of them ({_listed(tails)}) differ by "
            f"more than {100 * MAX_STEP_BIAS:g}% of the exact value (a mean: of its exact standard "
            "deviation), too much for a step bias: the likely cause is heavy tails, whose "
            "sample variances (and their standard errors) converge slowly and come out "
            "too small. A smaller step will not help there; trust the exact moments."
        )
    return Verdict(abs(z_max), worst, exceeding, tuple(e[0] for e in tails), suggested, message)


def _relative(diff, scale) -> np.ndarray:
    """|diff| / |scale|, NaN where the scale is zero."""
    scale = np.abs(np.asarray(scale, dtype=float))
    return np.where(scale > 0, np.abs(diff) / np.where(scale > 0, scale, 1.0), np.nan)


def _scores(mc: MonteCarlo, mom: Moments, z: dict) -> list[tuple[str, float, float]]:
    """Every z-score with the quantity it belongs to, in words, and its relative size.

    The relative size is the difference over the exact value (the cost, a variance) or
    over the exact standard deviation (a mean).
    """
    cost = float(mom.expected_cost)
    out = [("expected cost", float(z["cost"]), _relative(float(mc.cost_mean) - cost, cost)[()])]
    for k, (r_mc, r, c_mc, v) in enumerate(
        zip(mc.residuals, mom.residuals, mc.output_cov, mom.output_variance, strict=True)
    ):
        if r is None:
            continue
        t = float(mc.times[k + 1])
        var, var_mc = _diag(v), _diag(c_mc)
        rel_mean = _relative(np.asarray(r_mc) - np.asarray(r), np.sqrt(np.clip(var, 0, None)))
        rel_var = _relative(var_mc - var, var)
        for i in range(var.shape[0]):
            where = f"output {i + 1} at waypoint {k + 1} (t = {t:g})"
            out.append((f"mean of {where}", float(z["output_mean"][k][i]), rel_mean[i]))
            out.append((f"variance of {where}", float(z["output_var"][k][i]), rel_var[i]))
    var = np.diagonal(np.asarray(mom.cov, dtype=float), axis1=1, axis2=2)
    var_mc = np.diagonal(np.asarray(mc.cov, dtype=float), axis1=1, axis2=2)
    rel_mean = _relative(np.asarray(mc.mean) - np.asarray(mom.mean), np.sqrt(np.clip(var, 0, None)))
    rel_var = _relative(var_mc - var, var)
    for k in range(1, var.shape[0]):  # X(t_0) = x0: no spread, no z
        t = float(mc.times[k])
        for i in range(var.shape[1]):
            out.append((f"mean of X_{i + 1}(t = {t:g})", float(z["mean"][k, i]), rel_mean[k, i]))
            out.append((f"variance of X_{i + 1}(t = {t:g})", float(z["var"][k, i]), rel_var[k, i]))
    return out


def _check_arguments(mc, mom, threshold) -> None:
    if not isinstance(mc, MonteCarlo):
        raise ValueError(
            "`mc` must be a `stochplan_jax.MonteCarlo` (from `monte_carlo`); got "
            f"{type(mc).__name__}."
        )
    if not isinstance(mom, Moments):
        raise ValueError(
            "`mom` must be the `stochplan_jax.Moments` of the plan simulated (from "
            f"`moments(plan)`); got {type(mom).__name__}."
        )
    if not all(is_concrete(x) for x in jax.tree.leaves((mc, mom))):
        raise ValueError(
            "`check_monte_carlo` reads the values of `mc` and `mom`: call it outside "
            "`jax.jit` and other transforms."
        )
    a, b = np.asarray(mc.times, dtype=float), np.asarray(mom.times, dtype=float)
    if a.shape != b.shape or not np.allclose(a, b, rtol=1e-12, atol=0.0):
        raise ValueError(
            "`mom` must be the moments of the plan that `mc` simulated: its waypoint times "
            f"must be `mc.times` = {a.tolist()}; got {b.tolist()}."
        )
    if (
        isinstance(threshold, bool)
        or not isinstance(threshold, (int, float))
        or not (math.isfinite(threshold) and threshold > 0)
    ):
        raise ValueError(f"`threshold` must be a finite number > 0; got {threshold!r}.")


def check_monte_carlo(
    mc: MonteCarlo, mom: Moments, *, threshold: float = THRESHOLD, warn: bool = True
) -> MonteCarloCheck:
    """Compare a Monte Carlo run with the plan's exact moments, and name a step bias.

    Every estimate that has an exact counterpart is scored,
    $z = (\\text{Monte Carlo} - \\text{exact}) / \\text{standard error}$: the expected
    cost, each constrained output's mean and variances at its waypoint, and the state's
    mean and variances at every waypoint time after $t_0$. Sampling error alone keeps
    $|z|$ below 4 but for one quantity in $1.6 \\times 10^4$; a larger $|z|$ is most
    likely the weak bias of the time step, which the standard errors do not include and
    more paths do not shrink (Euler-Maruyama has weak order 1: the bias of a mean, a
    variance or the cost is about proportional to `dt`).

    **The suggested step.** The bias $b \\approx c\\,h$ of the largest step $h$ shows as
    $|z| \\approx |b| / \\mathrm{SE}$, so the step $h / |z|_{max}$ would bring the worst
    difference to about one standard error at the same number of paths; `suggested_dt`
    is that step rounded down to $1$, $2$ or $5 \\times 10^k$. The run then costs about
    $h / \\text{suggested\\_dt}$ times the steps. With $k$ times the paths the standard
    error is $\\sqrt{k}$ times smaller, and so must the step be. The estimate of $|b|$
    by $|z|$ includes about one standard error of noise, so a suggestion from a
    $|z|$ near the threshold is a rough one. The step is suggested from the largest
    $|z|$ among the flagged quantities that a step bias can explain.

    **Not the step.** A step that resolves the dynamics biases an estimate by a few per
    cent at most. A flagged quantity that differs from its exact value by more than half
    of it (a mean: by half its exact standard deviation) is put down to heavy tails
    instead (`heavy_tailed`): the sample variance of a heavy-tailed quantity converges
    slowly and comes out too small, and so does its standard error, so $|z|$ grows with
    the paths and a smaller step does not help (the unit-volatility investment: the
    variances at $t = 30$ are 99.9% low, $|z| \approx 2000$ at `dt = 1e-2` and $10^4$
    at `1e-3`). The message says which is which.

    **Arguments:**

    - `mc`: the [`stochplan_jax.MonteCarlo`][] of a plan's policy.
    - `mom`: the exact [`stochplan_jax.Moments`][] of the same plan and policy.
    - `threshold`: the $|z|$ beyond which a difference is flagged (default 4).
    - `warn`: when a difference is flagged, also issue a `StepBiasWarning` (a
      `UserWarning`; filter it with `warnings.filterwarnings`) with the message.

    **Returns:**

    A `MonteCarloCheck`: the z-scores, the largest, whether it is `flagged`, the
    `suggested_dt` and a `message` in words.
    """
    _check_arguments(mc, mom, threshold)
    z = {
        "cost": _z(mc.cost_mean, mom.expected_cost, mc.cost_stderr)[()],
        "output_mean": tuple(
            None if r is None else _z(mc_r, r, se)
            for mc_r, r, se in zip(mc.residuals, mom.residuals, mc.output_mean_stderr, strict=True)
        ),
        "output_var": tuple(
            None if v is None else _z(_diag(c), _diag(v), se)
            for c, v, se in zip(
                mc.output_cov, mom.output_variance, mc.output_var_stderr, strict=True
            )
        ),
        "mean": _z(mc.mean, mom.mean, mc.mean_stderr),
        "var": _z(
            np.diagonal(np.asarray(mc.cov), axis1=1, axis2=2),
            np.diagonal(np.asarray(mom.cov), axis1=1, axis2=2),
            mc.var_stderr,
        ),
    }
    step = float(np.max(np.asarray(mc.step_sizes)))
    found = verdict(
        _scores(mc, mom, z),
        step=step,
        n_paths=mc.n_paths,
        threshold=float(threshold),
        engine=mc.engine,
    )
    if found.exceeding and warn:
        warnings.warn(found.message, StepBiasWarning, stacklevel=2)
    return MonteCarloCheck(
        cost_z=float(z["cost"]),
        output_mean_z=z["output_mean"],
        output_var_z=z["output_var"],
        mean_z=z["mean"],
        var_z=z["var"],
        max_abs_z=found.max_abs_z,
        worst=found.worst,
        exceeding=found.exceeding,
        heavy_tailed=found.heavy_tailed,
        flagged=bool(found.exceeding),
        threshold=float(threshold),
        step=step,
        n_paths=mc.n_paths,
        suggested_dt=found.suggested_dt,
        message=found.message,
    )


def check_dict(check: MonteCarloCheck) -> dict:
    """The `"check"` block of a result JSON: the verdict and every z-score (NaN as None).

    **Arguments:**

    - `check`: a `MonteCarloCheck`.

    **Returns:**

    A JSON-serialisable dict.
    """

    def plain(x):
        if x is None:
            return None
        arr = np.asarray(x, dtype=float)
        return np.where(np.isfinite(arr), arr, None).tolist()

    return {
        "flagged": check.flagged,
        "threshold": check.threshold,
        "max_abs_z": plain(check.max_abs_z),
        "worst": check.worst or None,
        "exceeding": [
            {"quantity": q, "z": z, "relative_difference": plain(r)} for q, z, r in check.exceeding
        ],
        "heavy_tailed": list(check.heavy_tailed),
        "step": check.step,
        "suggested_dt": check.suggested_dt,
        "message": check.message,
        "cost_z": plain(check.cost_z),
        "output_mean_z": [plain(z) for z in check.output_mean_z],
        "output_var_z": [plain(z) for z in check.output_var_z],
        "mean_z": plain(check.mean_z),
        "var_z": plain(check.var_z),
    }
