"""The diffrax options of every ODE solve: the sweep, the moments and the route sweeps."""

import diffrax as dfx
import equinox as eqx
import numpy as np

from ._checks import checked_count, flag, is_count, shown
from ._custom_types import is_concrete


def _plain(value):
    """A numpy integer or bool as the Python one; anything else as it is (for the
    checks to refuse)."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


class ODEOptions(eqx.Module):
    """How the library's ODEs are integrated: the arguments given to `diffrax.diffeqsolve`.

    The defaults are [`stochplan_jax.solve`][]'s, written here once: every entry point
    that integrates an ODE takes these options as keyword-only arguments of the same
    names, with `ODEOptions.<field>` as their defaults, so that `solve`, the moments and
    the route searches agree:

    - [`stochplan_jax.solve`][]: every field but `dense_steps`;
    - [`stochplan_jax.moments`][] and [`stochplan_jax.search_route`][]: every field but
      `dense` (the moments and the route's forms need no dense solution) and
      `dense_steps`;
    - [`stochplan_jax.reselect_route`][]: `solver`, `stepsize_controller`, `adjoint`,
      `dt0` and `max_steps` (its sweeps are dense, for the policy tables; and like
      `monte_carlo` it returns no `result` code, so it takes no `throw`).

    An option that has no meaning for an entry point is not one of its arguments (so
    passing it is a `TypeError`, never ignored), and its docstring says why.
    [`stochplan_jax.study`][] and [`stochplan_jax.tune`][] integrate nothing themselves:
    the options go to the `solve` and `moments` calls of their `fn` or `objective`.

    **Fields:**

    - `solver`: the diffrax solver; default `diffrax.Dopri8()`.
    - `stepsize_controller`: default `diffrax.PIDController(rtol=1e-12, atol=1e-12)`.
      Every solve runs in a stage's normalised time $s = (t - t_k)/(t_{k+1} - t_k)$, so
      its `dtmin`, `dtmax`, `step_ts` and `jump_ts` are read in $s$.
    - `adjoint`: default `diffrax.RecursiveCheckpointAdjoint()`, which `solve` and
      `moments` give one checkpoint per step where that fits (see
      [`step_checkpointed`][]).
    - `dt0`: the initial step's magnitude in $t$ (each solve converts it to its
      normalised time and direction), or None to let the controller choose; a
      `diffrax.ConstantStepSize()` needs it.
    - `max_steps`: the most steps per solve (default 4096).
    - `dense`: keep the dense solution of the sweep (`solve` alone takes it).
    - `dense_steps`: the length of the sweep's dense buffer (diffrax sizes it by the
      solve's `max_steps`), or None for `max_steps`. [`stochplan_jax.solve`][] sets it:
      a stage that fills a shorter buffer is reported, not raised, and the solve is
      run again with a longer one (see `_dense_buffer.py`).
    - `throw`: raise on a failed solve (and, in the sweep, a singular Gramian); with
      False the failure is reported in a `RESULTS` code.

    Every field is checked when the options are built (a `ValueError` naming the
    argument, what it must be and what it got), so every entry point refuses a bad
    argument before anything is traced; a numpy integer or bool is taken as the Python
    one.
    """

    solver: dfx.AbstractSolver = dfx.Dopri8()
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-12, atol=1e-12)
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint()
    dt0: float | None = None
    # Python structure: these choose what is traced, so they are static
    # (a numpy integer or bool is made a Python one: a static numpy scalar is traced
    # as an array inside diffrax)
    max_steps: int | None = eqx.field(static=True, default=4096, converter=_plain)
    dense: bool = eqx.field(static=True, default=True, converter=_plain)
    dense_steps: int | None = eqx.field(static=True, default=None, converter=_plain)
    throw: bool = eqx.field(static=True, default=True, converter=_plain)

    def __check_init__(self):
        # every entry point that takes these as keyword arguments builds its options
        # here, so each argument is named as the caller passed it (read from the
        # instance's dict: an equinox attribute access costs about a microsecond)
        fields = vars(self)
        for name, kind, example in _KINDS:
            value = fields[name]
            if not isinstance(value, kind):
                raise ValueError(
                    f"`{name}` must be a diffrax {kind.__name__.removeprefix('Abstract')}, "
                    f"e.g. {example}; got {shown(value)}."
                )
        for name in ("max_steps", "dense_steps"):
            checked_count(fields[name], name, none=True, show=shown)
        for name in ("dense", "throw"):
            flag(fields[name], name, show=shown)
        if fields["dt0"] is not None and not _is_step(fields["dt0"]):
            raise ValueError(
                "`dt0` must be None or a nonzero finite real number (the first step's "
                f"magnitude, in t); got {shown(fields['dt0'])}."
            )
        # diffrax raised this one while tracing, in its own words
        controller = fields["stepsize_controller"]
        if fields["dt0"] is None and isinstance(controller, dfx.ConstantStepSize):
            raise ValueError(
                "`dt0` must be given with `stepsize_controller=diffrax.ConstantStepSize()`: "
                "it is the step (its magnitude, in t); got None."
            )


_KINDS = (
    ("solver", dfx.AbstractSolver, "`diffrax.Dopri8()`"),
    (
        "stepsize_controller",
        dfx.AbstractStepSizeController,
        "`diffrax.PIDController(rtol=1e-12, atol=1e-12)`",
    ),
    ("adjoint", dfx.AbstractAdjoint, "`diffrax.RecursiveCheckpointAdjoint()`"),
)


def _is_step(value) -> bool:
    """Whether `dt0` is a usable step: a traced value passes (it is not known yet)."""
    if isinstance(value, bool | np.bool_ | str | bytes):
        return False
    if not is_concrete(value):
        return True
    try:
        x = np.asarray(value)
    except (TypeError, ValueError):
        return False
    return x.ndim == 0 and x.dtype.kind in "iuf" and bool(np.isfinite(x)) and x != 0


# Reverse-mode differentiation with diffrax's `RecursiveCheckpointAdjoint` stores
# checkpoints of the solver's loop state on the way forward and runs steps again from
# them on the way back. Given one checkpoint per step (`checkpoints == max_steps`),
# equinox's checkpointed loop skips its online schedule (Stumm and Walther's), which
# `checkpoints=None` (about sqrt(2 max_steps) checkpoints) runs on every step: the
# robot's gradient took 3.4 times a value instead of 3.85 times, bit for bit the same
# (benchmarks/README.md, "One checkpoint per step"). Under `grad` the checkpoints are
# allocated in full, `max_steps` loop states per solve, so the library asks for them
# only while they stay below this many bytes for the whole sweep:
STEP_CHECKPOINT_BYTES = 64 * 2**20


def step_checkpointed(
    adjoint: dfx.AbstractAdjoint, max_steps: int | None, state_size: int, solves: int, itemsize: int
) -> dfx.AbstractAdjoint:
    """`adjoint` with one checkpoint per step, if it is the default and the checkpoints
    fit in [`STEP_CHECKPOINT_BYTES`][].

    An adjoint other than `diffrax.RecursiveCheckpointAdjoint(checkpoints=None)`, e.g.
    one with its own `checkpoints`, is kept as given. The forward solve does not change:
    the checkpoints exist only under reverse-mode differentiation. Decided before the
    options are built, so that an eager call pays for no second [`ODEOptions`][]
    (replacing the adjoint of built options with `eqx.tree_at` cost about 0.2 ms of a
    2.5 ms robot solve).

    **Arguments:**

    - `adjoint`: the adjoint given to a sweep or to the moments.
    - `max_steps`: their `max_steps`.
    - `state_size`: an upper bound on the number of entries of one solve's state.
    - `solves`: how many solves the checkpoints are held for at once (the stages).
    - `itemsize`: the bytes of one entry (8 for float64).

    **Returns:**

    The adjoint, or `RecursiveCheckpointAdjoint(checkpoints=max_steps)` where that fits.
    """
    if (
        type(adjoint) is not dfx.RecursiveCheckpointAdjoint
        or adjoint.checkpoints is not None
        or not is_count(max_steps)  # None, or refused by `ODEOptions`
    ):
        return adjoint
    # a checkpoint holds the state and the solver's last derivative (FSAL), the times,
    # the step counts and the controller's scalars (measured: 2 states and 14 scalars)
    per_step = 4 * state_size * itemsize + 128
    if max_steps * per_step * solves > STEP_CHECKPOINT_BYTES:
        return adjoint
    return dfx.RecursiveCheckpointAdjoint(checkpoints=int(max_steps))


def solve_arguments(options: ODEOptions, **replaced) -> dict:
    """`options` as the keyword arguments of [`stochplan_jax.solve`][], for a solve
    inside another entry point that runs with that entry point's options.

    **Arguments:**

    - `options`: the [`ODEOptions`][].
    - `replaced`: fields to give another value (e.g. `dense=False`).

    **Returns:**

    A dict of every field but `dense_steps` (which `solve` sets itself), by name.
    """
    fields = vars(options)
    return {name: fields[name] for name in _SOLVE_FIELDS} | replaced


_SOLVE_FIELDS = ("solver", "stepsize_controller", "adjoint", "dt0", "max_steps", "dense", "throw")


def refuse_backsolve(adjoint: dfx.AbstractAdjoint, what: str, because: str, instead: str) -> None:
    """Refuse `diffrax.BacksolveAdjoint()` where an entry point saves what diffrax's
    `BacksolveAdjoint` cannot (diffrax raised it while tracing, in its own words).

    **Arguments:**

    - `adjoint`: the entry point's `adjoint`.
    - `what`: what cannot be run, e.g. `"the moments"`.
    - `because`: what those solves save that `BacksolveAdjoint` does not support.
    - `instead`: the adjoints to use instead.

    **Raises:**

    A `ValueError` naming the argument, if `adjoint` is a `BacksolveAdjoint`.
    """
    if isinstance(adjoint, dfx.BacksolveAdjoint):
        raise ValueError(
            f"`adjoint=BacksolveAdjoint()` cannot run {what}: {because}, which diffrax's "
            f"BacksolveAdjoint does not support. Use {instead}."
        )
