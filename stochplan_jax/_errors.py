"""The library's own error for a computation that fails while it runs.

A failure found inside a compiled program (a singular Gramian, a lost control weight,
too many solver steps) is raised by Equinox's run-time check, whose message carries
Equinox's debugging tips and the program's stack after the library's sentence. An eager
call of an entry point raises [`stochplan_jax.SolveError`][] instead, with the library's
sentence alone. Under `jax.jit` the run-time check stays Equinox's: the program, not the
entry point, raises it.
"""

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import equinox as eqx

_Args = ParamSpec("_Args")
_Out = TypeVar("_Out")

_MARKER = "EquinoxRuntimeError: "
_TIPS = "\n\n-------------------"


class SolveError(eqx.EquinoxRuntimeError):
    """A solve, moment computation, Monte Carlo run, study, tuning or route search failed
    at run time.

    The message is the library's: what failed, on which stage, the likely causes and what
    to do. It is a subclass of `equinox.EquinoxRuntimeError`, which a jitted call raises
    for the same failure, so one `except` clause catches both.
    """


SolveError.__module__ = "stochplan_jax"  # as the user imports it, in tracebacks


def library_message(text: str) -> str:
    """The library's sentence from the text of an Equinox run-time error.

    **Arguments:**

    - `text`: `str` of the error.

    **Returns:**

    The message after Equinox's marker and before its debugging tips (the whole text,
    stripped, when it has neither).
    """
    if _MARKER in text:
        text = text.rsplit(_MARKER, 1)[1]
    return text.split(_TIPS)[0].strip()


def raises_solve_error(fn: Callable[_Args, _Out]) -> Callable[_Args, _Out]:
    """Wrap an entry point so that an eager call raises [`stochplan_jax.SolveError`][].

    **Arguments:**

    - `fn`: the entry point.

    **Returns:**

    `fn`, raising `SolveError` with the library's message in place of Equinox's
    run-time error (traced, nothing is raised here and `fn` is unchanged).
    """

    @functools.wraps(fn)
    def wrapped(*args: _Args.args, **kwargs: _Args.kwargs) -> _Out:
        try:
            return fn(*args, **kwargs)
        except SolveError:
            raise
        except eqx.EquinoxRuntimeError as e:
            # `from None`: the chained original would print Equinox's tips again
            raise SolveError(library_message(str(e))) from None

    return wrapped
