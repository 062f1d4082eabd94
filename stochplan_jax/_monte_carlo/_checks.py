"""The checks of `monte_carlo`'s arguments, made before any work starts."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from .._checks import as_index
from .._policies import AbstractPolicy, check_policy
from ._engine.base import AbstractEngine
from ._functionals import AbstractPathFunctional


def check_n_paths(value, least: int = 1) -> int:
    """`n_paths` as an `int` from `least` to 2**62 (the path counter is an int64): the
    one check of every entry point's `n_paths`.

    An `int`, a numpy integer or an integral float is accepted (not a bool). One path
    is accepted where `least` is 1: its standard errors are NaN, which the CLI and the
    JSON results report as null with the reason.

    **Arguments:**

    - `value`: the `n_paths` argument received.
    - `least`: the fewest paths the entry point can use (`reselect_route` compares two
      policies' standard errors: 2).

    **Returns:**

    The number of paths, an `int`.
    """
    ok = not isinstance(value, bool) and isinstance(value, (int, np.integer, float, np.floating))
    ok = ok and math.isfinite(value) and int(value) == value and least <= value <= 2**62
    if not ok:
        raise ValueError(f"`n_paths` must be an integer from {least} to 2**62; got {value!r}.")
    return int(value)


def check_save_paths(value, most: int) -> int:
    """`save_paths` as an `int` in `0..most` (anything `operator.index` takes but a
    bool: a numpy or 0-d JAX integer too)."""
    count = as_index(value)
    if count is None or not 0 <= count <= most:
        raise ValueError(f"`save_paths` must be an integer from 0 to {most}; got {value!r}.")
    return count


def check_devices(devices) -> list | None:
    """`devices` as a list of JAX devices, or None for the default."""
    if devices is None:
        return None
    if isinstance(devices, jax.Device):
        devices = [devices]
    try:
        if isinstance(devices, str | bytes):
            raise TypeError
        devices = list(devices)
    except TypeError:
        raise ValueError(
            f"`devices` must be a list of JAX devices (e.g. `jax.devices()`); got {devices!r}."
        ) from None
    bad = [d for d in devices if not isinstance(d, jax.Device)]
    if bad:
        raise ValueError(
            "`devices` must be a list of JAX devices (e.g. `jax.devices()`); got "
            f"{bad[0]!r} ({type(bad[0]).__name__}) in it."
        )
    return devices


def check_path(value, name: str):
    """A file path: a `str` or `os.PathLike`, not empty."""
    if not isinstance(value, str | os.PathLike) or not os.fspath(value):
        raise ValueError(f"`{name}` must be a file path (a str or pathlib.Path); got {value!r}.")
    return value


def check_dt(dt) -> float:
    """The nominal step `dt` as a positive, finite float."""
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"`dt` must be a positive number; got {dt!r}.") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"`dt` must be a positive, finite step size; got {dt!r}.")
    return value


def check_key(key) -> PRNGKeyArray:
    """A single typed PRNG key (a raw `jax.random.PRNGKey` is wrapped)."""
    if key is None or isinstance(key, (bool, int, float, str)):
        raise ValueError(f"`key` must be a PRNG key from `jax.random.key(seed)`; got {key!r}.")
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"`key` must be a single PRNG key; got shape {key.shape}.")
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):  # a raw `jax.random.PRNGKey`
        return jax.random.wrap_key_data(key)
    raise ValueError(
        "`key` must be a PRNG key from `jax.random.key(seed)`; "
        f"got an array of dtype {key.dtype} and shape {key.shape}."
    )


def check_functionals(functionals) -> tuple[tuple[str, AbstractPathFunctional], ...]:
    """`{name: functional}` as a tuple of pairs, each value checked."""
    if functionals is None:
        return ()
    if not isinstance(functionals, dict):
        raise ValueError(
            "`functionals` must be a dict {name: path functional}; "
            f"got {type(functionals).__name__}."
        )
    for name, f in functionals.items():
        if not isinstance(name, str) or not name:
            raise ValueError(
                f"`functionals` must be keyed by non-empty names (str); got the key {name!r}."
            )
        if not isinstance(f, AbstractPathFunctional):
            raise ValueError(
                f"`functionals[{name!r}]` must be a path functional (e.g. "
                f"`stochplan_jax.RunningMaximum(fn)`); got {type(f).__name__}."
            )
    return tuple(functionals.items())


def check_engine(engine) -> AbstractEngine:
    """`engine`, if it is an engine."""
    if not isinstance(engine, AbstractEngine):
        raise ValueError(
            "`engine` must be a Monte Carlo engine such as `stochplan_jax.EulerMaruyama()` "
            f"or `stochplan_jax.DiffraxEngine(...)`; got {type(engine).__name__}."
        )
    return engine


def check_run_policy(policy: AbstractPolicy, plan, engine: AbstractEngine) -> None:
    """Check `policy` against the plan and the engine.

    **Arguments:**

    - `policy`: the `policy` argument of `monte_carlo`.
    - `plan`: the plan it is to run on.
    - `engine`: the engine that is to simulate it: a policy whose gain is unbounded at
      a constrained waypoint (`bounded_gain` False, as `Replanning()`) needs one with
      `supports_replanning`.
    """
    check_policy(policy, plan)
    if not policy.bounded_gain and not engine.supports_replanning:
        raise ValueError(
            f"`policy={type(policy).__name__}()` runs on the `EulerMaruyama` engine, or "
            "another engine that supports it (its gain, evaluated at each step's left end, "
            f"stays finite); got {engine.name}."
        )
