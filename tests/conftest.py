import jax
import pytest

# Tests run in float64 (the library itself never flips this flag).
jax.config.update("jax_enable_x64", True)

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
def investment():
    from stochplan_jax import examples

    return examples.investment()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_executables():
    """Drop JAX's compiled executables after each test module.

    Every XLA:CPU executable holds a dozen or so memory mappings for its JIT code. One
    pytest process compiles thousands of programs, and without this the process crosses
    Linux's `vm.max_map_count` (65530 by default) before the suite ends; XLA's compiler
    then segfaults when its next mapping fails.
    """
    yield
    jax.clear_caches()
