"""The sweep's dense buffer: sized by the steps a solve takes, not by `max_steps`.

diffrax keeps a dense solution in a buffer of `max_steps` steps per solve (it must
know the length before the solve runs). At the default `max_steps=4096` that buffer
dominates a plan: 200 stages of n = 4 held 4.1 GiB of it (and the process peaked at
13 GiB), and filling and carrying it made a dense solve 3-5x slower than
`dense=False` (benchmarks/README.md, "Memory"). A stage of the robot takes a few dozen
steps. So an eager [`stochplan_jax.solve`][] first sweeps with a short buffer; a stage
that fills it is reported (nothing is raised), and the solve runs again with a buffer
[`GROWTH`][] times longer, up to `max_steps`. The steps, and so every value, are the
same whatever the buffer's length. The length that sufficed is remembered for the
problem's structure, so that the next solve of the same structure starts there.

Under `jax.jit`, `jax.grad` or `jax.vmap` the steps are not known while tracing, and
the buffer keeps `max_steps` steps: pass a smaller `max_steps` to bound it. A program
of the library's own that sweeps many times (the nonlinear iteration's) traces its
solves inside [`traced_buffer`][], with a length that it grows itself where a stage
fills it.
"""

import collections
import contextlib
import contextvars
from collections.abc import Callable

import jax
import jax.numpy as jnp

from ._jit import inside_a_transform
from ._ode_options import ODEOptions
from ._solution import RESULTS, Plan

# the first buffer's length, in steps per stage
FIRST_LENGTH = 64
# how much longer each retry's buffer is
GROWTH = 4
# the most structures whose buffer length is remembered
_MAX_HINTS = 256
_hints: collections.OrderedDict = collections.OrderedDict()


# the dense buffer's length of the solves traced inside `traced_buffer`, or None
_traced_length: contextvars.ContextVar = contextvars.ContextVar("traced_length", default=None)


@contextlib.contextmanager
def traced_buffer(length: int):
    """Solves traced inside this context keep a dense buffer of `length` steps per stage
    (at most `max_steps`) instead of `max_steps`: a stage that fills it reports
    `RESULTS.max_steps_reached` in its plan's result, and the caller traces again with
    a longer one. The caller's program must depend on `length` (a static argument), so
    that a program traced with one length is not reused for another.

    **Arguments:**

    - `length`: the buffer's length, in steps per stage.
    """
    token = _traced_length.set(int(length))
    try:
        yield
    finally:
        _traced_length.reset(token)


def may_fill(options: ODEOptions) -> bool:
    """Whether the sweep's dense buffer is shorter than `max_steps`, so that a stage may
    fill it: reported in its result code as `max_steps_reached`, and never raised."""
    return options.dense_steps is not None and options.dense_steps != options.max_steps


def buffer_steps(options: ODEOptions) -> int | None:
    """The length of the diffrax buffer of one stage's sweep: its `max_steps`."""
    return options.max_steps if options.dense_steps is None else options.dense_steps


def buffer_report(options: ODEOptions, first_failure: RESULTS, steps: list) -> tuple:
    """What [`sized_solve`][] reads back from a compiled sweep.

    **Arguments:**

    - `options`: the sweep's [`ODEOptions`][].
    - `first_failure`: the sweep's first failure, i.e. its latest failing stage's code
      (the stages before it inherit its values), or `RESULTS.successful`.
    - `steps`: numbers of steps: a stage's, or the most of a run of stages.

    **Returns:**

    `(filled, most)`: whether that failure is a filled dense buffer, and the most steps
    a stage took.
    """
    filled = may_fill(options) & (first_failure == RESULTS.max_steps_reached)
    return jnp.asarray(filled), jnp.max(jnp.stack(steps))


def _key(problem, options: dict, formulation: str):
    """What the remembered buffer length is keyed on: the problem's and the options'
    structure, shapes and dtypes, and the formulation; None if it cannot be hashed.

    The dtypes themselves are in the key, not their names: `str` of a numpy dtype cost
    about 8 us a leaf, and the robot's key 270 us of a 3.3 ms dense solve.
    """
    leaves, treedef = jax.tree_util.tree_flatten((problem, options))
    shapes = tuple((getattr(x, "shape", ()), getattr(x, "dtype", type(x))) for x in leaves)
    # the options' Python values, which the dict's leaves give only as types (static
    # fields of the built options, they choose the program)
    static = tuple(options[name] for name in ("max_steps", "dense", "throw"))
    key = (treedef, shapes, static, formulation)
    try:
        hash(key)
    except TypeError:  # a static field that cannot be hashed: nothing is remembered
        return None
    return key


def _length_for(steps: int, max_steps: int) -> int:
    """The shortest buffer of the growth sequence that holds `steps` steps."""
    length = FIRST_LENGTH
    while length < steps and length < max_steps:
        length *= GROWTH
    return min(length, max_steps)


def sized_solve(
    solve_once: Callable[[ODEOptions], tuple[Plan, tuple]],
    problem,
    options: dict,
    formulation: str,
) -> Plan:
    """Run `solve_once` with a dense buffer sized by the steps taken.

    **Arguments:**

    - `solve_once`: `options -> (plan, report)`, the compiled sweep, with the
      [`buffer_report`][] of its stages.
    - `problem`: the problem (its structure keys the remembered length).
    - `options`: the keyword arguments of the solve's [`ODEOptions`][], without
      `dense_steps`, which is chosen here. The options are built once per sweep run
      (`dataclasses.replace` of built ones cost about 0.1 ms of an eager solve).
    - `formulation`: the sweep's formulation (part of the key).

    **Returns:**

    The plan, as `solve_once(ODEOptions(**options))` gives it with a buffer of
    `max_steps`.
    """
    max_steps = options["max_steps"]
    if not options["dense"] or max_steps is None:
        return solve_once(ODEOptions(**options))[0]
    if inside_a_transform((problem,), {}):
        traced = _traced_length.get()
        if traced is None or traced >= max_steps:
            return solve_once(ODEOptions(**options))[0]
        return solve_once(ODEOptions(**options, dense_steps=traced))[0]
    key = _key(problem, options, formulation)
    length = min(_hints.get(key, FIRST_LENGTH) if key else FIRST_LENGTH, max_steps)
    while True:
        plan, report = solve_once(ODEOptions(**options, dense_steps=length))
        filled, taken = jax.device_get(report)
        if length >= max_steps or not filled:
            break
        length = min(length * GROWTH, max_steps)
    if key is None:
        return plan
    _hints[key] = _length_for(int(taken), max_steps)
    _hints.move_to_end(key)
    while len(_hints) > _MAX_HINTS:
        _hints.popitem(last=False)
    return plan
