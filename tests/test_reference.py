"""The augmented form (2.7) in JAX against the split form (2.6) in scipy."""

import numpy as np
import pytest
from helpers import STRUCTURES, random_problem
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import reference_solve

import stochplan_jax as sp


def _compare(problem, rel=1e-7):
    plan = sp.solve(problem)  # defaults: Dopri8, rtol = atol = 1e-12
    ref = reference_solve(problem, rtol=1e-13, atol=1e-13)  # the tighter reference
    assert float(plan.value) == pytest.approx(ref["value"], rel=rel)
    n = problem.n
    for k, sol in enumerate(plan.stages):
        Ph = np.asarray(sol.Phat0)
        scale = max(1.0, np.max(np.abs(ref["P0"][k])))
        np.testing.assert_allclose(Ph[:n, :n], ref["P0"][k], rtol=rel, atol=rel * scale)
        np.testing.assert_allclose(Ph[:n, n], ref["p0"][k], rtol=rel, atol=rel * scale)
        assert Ph[n, n] == pytest.approx(ref["rho0"][k], rel=rel, abs=rel * scale)
        if ref["W0"][k] is None:
            assert sol.W0 is None
            continue
        Nh = np.asarray(sol.Nhat0)
        np.testing.assert_allclose(Nh[:n], ref["N0"][k], rtol=rel, atol=rel)
        np.testing.assert_allclose(Nh[n], ref["m0"][k], rtol=rel, atol=rel)
        np.testing.assert_allclose(sol.W0, ref["W0"][k], rtol=rel, atol=rel * 1e-3)
        if ref["multiplier_map"][k] is not None:
            WiNT, Wim = ref["multiplier_map"][k]
            Lam = np.asarray(sol.multiplier_map)
            # W^{-1}(...) amplifies the integration error: on the investment problem W
            # itself is only good to ~1e-8 at rtol 1e-12 (checked against rtol 1e-14)
            np.testing.assert_allclose(Lam[:, :n], WiNT, rtol=1e-5, atol=1e-8)
            np.testing.assert_allclose(Lam[:, n], Wim, rtol=1e-5, atol=1e-8)
    return plan


@pytest.mark.strict
@pytest.mark.parametrize("name", ["robot", "investment"])
def test_examples_agree_with_the_split_form(name, request):
    _compare(request.getfixturevalue(name))


@pytest.mark.parametrize("shape", ["scalar", "seed7", "seed1", "seed5"])
@settings(max_examples=3)
@given(seed=st.integers(0, 2**31 - 1))
def test_random_problems_agree_with_the_split_form(shape, seed):
    """Random values on fixed structures (helpers.STRUCTURES): one compilation each."""
    _compare(random_problem(seed, **STRUCTURES[shape]))


@pytest.mark.strict
def test_unconstrained_boundaries_carry_the_multiplier():
    """Constraint ranks (0, 2, 0, 1): two boundaries that are not re-planning points."""
    problem = random_problem(5, 3, 2, 1, 4, constraint_ranks=[0, 2, 0, 1])
    plan = _compare(problem)
    assert [s.segment_start for s in plan.stages] == [True, False, True, False]


@pytest.mark.strict
@pytest.mark.parametrize("seed", [0, 1])
def test_default_tolerances_give_1e8_relative_accuracy(seed, robot):
    """The defaults reach 1e-8 on well-scaled problems (reference: scipy at 1e-13)."""
    problem = robot if seed == 0 else random_problem(seed, 3, 2, 2, 3)
    value = float(sp.solve(problem).value)
    ref = reference_solve(problem, rtol=1e-13, atol=1e-13)["value"]
    assert abs(value - ref) <= 1e-8 * abs(ref)
