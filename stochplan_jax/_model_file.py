"""Model files: a Python file that defines a problem, named `path/to/model.py:NAME`.

A problem file (`_io.py`) is data, read without running anything. A model file is the
opposite: it is *run* as Python (`runpy.run_path`), because a
[`stochplan_jax.NonlinearProblem`][] holds functions. It is run from its path, not
imported: its directory is not put on `sys.path`, it is not left in `sys.modules`,
and its `__name__` is not `"__main__"` (an `if __name__ == "__main__":` block does not
run). `NAME`, after the last colon as in `uvicorn module:app`, is a module-level name
whose value is the problem, or a function of no arguments that returns it.
"""

import inspect
import os
import reprlib
import runpy
import traceback

# the `__name__` the file runs under
RUN_NAME = "__stochplan_model__"

_BRIEF = reprlib.Repr()
_BRIEF.maxstring, _BRIEF.maxother = 40, 40


def model_spec(text: str) -> tuple[str, str | None] | None:
    """Whether a command-line argument names a model file, and its parts.

    **Arguments:**

    - `text`: the argument, e.g. `"model.py:problem"`.

    **Returns:**

    `(path, name)` for `PATH:NAME` (NAME without a colon or a path separator, PATH
    not an existing file of that whole name) or for a `.py` path without a name
    (`name` None); None for anything else, a problem file.
    """
    if os.path.isfile(text):
        return (text, None) if text.lower().endswith(".py") else None
    path, colon, name = text.rpartition(":")
    if colon and path and not any(c in name for c in "/\\"):
        return path, name
    return (text, None) if text.lower().endswith(".py") else None


def load_model(path: str, name: str | None):
    """Run a model file and return the problem it names.

    **Arguments:**

    - `path`: the Python file.
    - `name`: the module-level name of the problem, or of a function of no arguments
      returning it.

    **Returns:**

    The [`stochplan_jax.NonlinearProblem`][] (or linear [`stochplan_jax.Problem`][]).
    Every failure is a one-line `ValueError` (`FileNotFoundError` for a missing file)
    naming the file: not a `.py` file, no name given, the name missing, its value not a
    problem (saying what it is), or an exception raised while the file or the function
    ran (its type, message and line, without a traceback).
    """
    spec = f"{path}:{name}" if name is not None else path
    if not path.lower().endswith(".py"):
        raise ValueError(
            f"`{spec}`: a model file must be a Python file ending in `.py`; got `{path}`. "
            "(A problem file, .json or .toml, is given alone, without `:NAME`.)"
        )
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Model file `{path}` does not exist (or is not a file).")
    if not name or not name.isidentifier():
        given = "no name" if not name else f"{name!r}"
        raise ValueError(
            f"`{spec}`: name the problem in the model file after a colon, "
            f"`{path}:NAME`, NAME a module-level name (a Python identifier); got {given}."
        )
    namespace = _run(path)
    if name not in namespace:
        raise ValueError(f"`{spec}`: the model file defines no `{name}`; {_found(namespace)}.")
    value = namespace[name]
    if not _is_problem(value) and callable(value):
        value = _called(value, spec, path)
    if not _is_problem(value):
        raise ValueError(f"`{spec}` must be {_WANTED}; {_what(namespace[name], value)}.")
    return value


def _run(path: str) -> dict:
    """The file's module-level names, after running it; its exception in one line."""
    try:
        return runpy.run_path(path, run_name=RUN_NAME)
    except (Exception, SystemExit) as error:  # the user's code: anything, named
        raise ValueError(
            f"model file `{path}` {_described(error, path, 'while running')}"
        ) from None


def _called(function, spec: str, path: str):
    """`function()`, refused first if it needs arguments."""
    try:
        signature = inspect.signature(function)
    except (TypeError, ValueError):  # a builtin without one: call it and see
        signature = None
    if signature is not None:
        try:
            signature.bind()
        except TypeError:
            raise ValueError(
                f"`{spec}` must be {_WANTED}; got {_kind(function)}, which takes arguments "
                f"{signature}."
            ) from None
    try:
        return function()
    except (Exception, SystemExit) as error:
        raise ValueError(f"`{spec}()` {_described(error, path, 'when called')}") from None


def _is_problem(value) -> bool:
    from ._nonlinear._model import NonlinearProblem
    from ._problem import Problem

    return isinstance(value, NonlinearProblem | Problem)


_WANTED = (
    "a stochplan_jax.NonlinearProblem (or a linear Problem), or a function of no "
    "arguments returning one"
)


def _described(error: BaseException, path: str, when: str) -> str:
    """`raised TypeName when (line L): message.` on one line, L the line of the
    deepest frame in the file (of a syntax error, its own)."""
    line, text = None, str(error)
    if isinstance(error, SyntaxError):
        line, text = error.lineno, error.msg
    here = os.path.realpath(path)
    for frame in traceback.extract_tb(error.__traceback__):
        if os.path.realpath(frame.filename) == here:
            line = frame.lineno
    text = " ".join(text.split())
    where = "" if line is None else f" (line {line})"
    return f"raised {type(error).__name__} {when}{where}" + (f": {text}" if text else "") + "."


def _kind(value) -> str:
    """What `value` is, in a few words: `function drift`, `int 3`, `class Foo`."""
    if inspect.isclass(value):
        return f"the class {value.__qualname__}"
    if inspect.isfunction(value) or inspect.ismethod(value):
        return f"the function {value.__qualname__}"
    if inspect.ismodule(value):
        return f"the module {value.__name__}"
    return f"{type(value).__name__} {_BRIEF.repr(value)}"


def _what(named, value) -> str:
    if named is value:
        return f"got {_kind(value)}"
    return f"got {_kind(named)}, which returned {_kind(value)}"


def _found(namespace: dict) -> str:
    """The module-level problems of a model file, as a hint."""
    problems = sorted(k for k, v in namespace.items() if not k.startswith("_") and _is_problem(v))
    if not problems:
        return "it defines no NonlinearProblem or Problem at module level"
    return "its module-level problems: " + ", ".join(f"`{k}`" for k in problems)


def model_path(text: str | None) -> str | None:
    """The file a `solve` argument reads: a model file's path without `:NAME`.

    **Arguments:**

    - `text`: the argument, or None.

    **Returns:**

    The path (`text` itself for a problem file), or None.
    """
    if text is None:
        return None
    spec = model_spec(text)
    return text if spec is None else spec[0]
