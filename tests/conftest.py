import os
from pathlib import Path

import jax
import pytest

# Tests run in float64 (the library itself never flips this flag).
jax.config.update("jax_enable_x64", True)
# Two CPU devices, so that sharded Monte Carlo runs in this process (the device count is
# fixed when JAX starts its backends, which nothing here has done yet). `monte_carlo`'s
# default `devices=jax.devices()` therefore spreads over both in the tests; results do
# not depend on the device count (up to the rounding of the sums' order).
jax.config.update("jax_num_cpu_devices", 2)

# The suite is bound by XLA compiling programs that then run for milliseconds, so this
# process compiles them with LLVM at -O0 (measured on the whole default run: XLA's
# compile time 548 -> 416 s, the sweep's 150 -> 105 s; the robot's sweep then runs a third
# slower, which the tests barely notice). The Monte Carlo chunk kernels are the exception:
# they run long enough that -O0 would make them several times slower, and the library
# compiles them at its own level (-O1, `_monte_carlo/_devices.compiler_options`), which
# a per-program option sets over this flag, so they compile here as a user's do. The
# flag is read when JAX starts its backends, here; the environment is then restored, so
# that the processes the tests start (the CLI, the demos) compile as a user's would.
_XLA_FLAGS = os.environ.get("XLA_FLAGS")
os.environ["XLA_FLAGS"] = f"{_XLA_FLAGS or ''} --xla_backend_optimization_level=0".strip()
jax.devices()
if _XLA_FLAGS is None:
    del os.environ["XLA_FLAGS"]
else:
    os.environ["XLA_FLAGS"] = _XLA_FLAGS

# One on-disk compilation cache for the test processes: the two xdist workers, and the
# later pytest runs of .ci/run, load what another has compiled instead of compiling it
# again. JAX keys an entry by the program, the compile options and the XLA_FLAGS in the
# environment, and the -O0 above is no longer there, so the directory is named for it
# and only these processes use it (set here, not in the environment that the CLI and
# demo subprocesses inherit). JAX writes no program that holds a host callback, which
# the sweep and the moments do (equinox's run-time error checks), so what is shared is
# mostly the Monte Carlo kernels. A fresh checkout starts cold; delete the directory to
# start cold again. Measured on the 2-core machine (2026-12-17): the default run cold
# 574 s, then warm 427 s; the strict step 132 s cold, 105 s after the default run.
jax.config.update(
    "jax_compilation_cache_dir",
    str(Path(__file__).resolve().parents[1] / ".jax-cache" / "tests-llvm-O0"),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

# STOCHPLAN_STRICT=1 (a step of .ci/run, on the tests marked `strict`): no implicit dtype
# promotion, no implicit rank promotion, and jaxtyping checks every annotated function
# and dataclass of the library at run time (with beartype). The import hook must be in
# place before anything imports `stochplan_jax`: conftest is imported first.
STRICT = os.environ.get("STOCHPLAN_STRICT", "") == "1"
# Every module of the library is instrumented. Some tests are not marked `strict`
# because strict mode changes what they check, not because the library fails it:
# tests of bad input (jaxtyping's TypeCheckError, naming the argument, comes before the
# library's own ValueError), the diffrax engine (diffrax's dense interpolation
# multiplies a float time by the solution's integer direction, strongly typed once the
# tables have been to the host and back), `tune` (optax adds a Python float to an int32
# step count) and the test-file engine `PathByPath` of `tests/test_contracts.py` (which
# broadcasts by rank, as a user's engine may).
UNCHECKED: tuple[str, ...] = ()


def _checked_modules() -> list[str]:
    package = Path(__file__).resolve().parents[1] / "stochplan_jax"
    names = []
    for path in sorted(package.rglob("*.py")):
        if path.name == "__init__.py":  # a package's name would take in all its modules
            continue
        name = ".".join(path.relative_to(package.parent).with_suffix("").parts)
        if not any(name == u or name.startswith(u + ".") for u in UNCHECKED):
            names.append(name)
    return names


if STRICT:
    import sys

    jax.config.update("jax_numpy_dtype_promotion", "strict")
    jax.config.update("jax_numpy_rank_promotion", "raise")
    if "stochplan_jax" in sys.modules:  # pragma: no cover - a plugin imported it first
        raise RuntimeError("STOCHPLAN_STRICT=1: stochplan_jax was imported before conftest")
    from jaxtyping import install_import_hook

    install_import_hook(_checked_modules(), "beartype.beartype")


from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "default",
    max_examples=8,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile("default")


@pytest.fixture(scope="session")
def robot():
    from stochplan_jax import examples

    return examples.robot()


@pytest.fixture(scope="session")
def robot_plan(robot):
    """The robot's plan and its exact moments, shared by every module of a worker."""
    import stochplan_jax as sp

    plan = sp.solve(robot)
    return plan, sp.moments(plan)


@pytest.fixture(scope="session")
def investment():
    from stochplan_jax import examples

    return examples.investment()


def _memory_maps_in_use() -> float:
    """This process's memory mappings as a fraction of Linux's `vm.max_map_count`."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read())
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f) / limit
    except (OSError, ValueError):  # not Linux: no such limit to watch
        return 0.0


@pytest.fixture(autouse=True)
def _release_compiled_executables_near_the_map_limit():
    """Drop JAX's compiled executables once the process nears the memory-map limit.

    Every XLA:CPU executable holds a dozen or so memory mappings for its JIT code. One
    pytest process compiles thousands of programs, and without this the process crosses
    Linux's `vm.max_map_count` (65530 by default) before the suite ends; XLA's compiler
    then segfaults when its next mapping fails. Clearing after every module instead
    would make every module compile the same programs again (the robot's sweep, the
    moments, the Monte Carlo kernels), which was most of the suite's time; so the caches
    are kept until 60% of the limit is in use.
    """
    yield
    if _memory_maps_in_use() > 0.6:
        jax.clear_caches()
