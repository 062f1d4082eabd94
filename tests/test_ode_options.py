"""One set of ODE options across the entry points that integrate an ODE: `solve`,
`moments`, `search_route` and `reselect_route` take the same keywords with the defaults
of `ODEOptions`, refuse a bad one naming it before anything is traced, and pass each
one through to every `diffeqsolve` (`dt0` converted to each solve's normalised time)."""

import inspect

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stochplan_jax as sp
from stochplan_jax._ode_options import ODEOptions

FIELDS = ("solver", "stepsize_controller", "adjoint", "dt0", "max_steps", "dense", "throw")
NO_DENSE = tuple(f for f in FIELDS if f != "dense")
TAKEN = {
    sp.solve: FIELDS,
    sp.moments: NO_DENSE,
    sp.search_route: NO_DENSE,
    sp.reselect_route: tuple(f for f in NO_DENSE if f != "throw"),
    sp.study: (),  # they integrate nothing: the options go to the calls in their function
    sp.tune: (),
}

A = np.array([[0.0, 1.0], [0.0, 0.0]])
B = np.array([[0.0], [1.0]])


def _stage(**kw):
    args = dict(t1=1.0, A=A, B=B, C=[[1.0, 0.0]], candidates=[[1.0], [-0.5]])
    return sp.RouteStage(**(args | kw))


def _route(first=None, last=None):
    """Two stages of a double integrator, of lengths 1 and 1.5, two candidates each (one
    structure for every route here: one compilation of the sweeps per set of options)."""
    first = _stage(**(first or {}))
    return sp.RouteProblem([0.5, 0.0], 0.0, [first, _stage(t1=2.5, **(last or {}))])


@pytest.fixture(scope="module")
def route_result():
    route = _route()
    return route, sp.search_route(route)


class _Reached(Exception):
    pass


_SEEN: list[dict] = []


class _Spy(dfx.AbstractAdjoint):
    """An adjoint that records what `diffeqsolve` hands its loop, then stops the trace
    (nothing is compiled)."""

    def loop(self, **kwargs):
        _SEEN.append(kwargs)
        raise _Reached


def test_every_entry_point_takes_the_ode_options_by_the_same_keywords_and_defaults():
    for fn, names in TAKEN.items():
        params = inspect.signature(fn).parameters
        assert {p for p in params if p in FIELDS} == set(names), fn.__name__
        doc = inspect.getdoc(fn)
        for name in names:
            assert params[name].kind is inspect.Parameter.KEYWORD_ONLY, (fn.__name__, name)
            # the default is the field's own object: one home for each default
            assert params[name].default is getattr(ODEOptions, name), (fn.__name__, name)
            assert f"`{name}`" in doc, (fn.__name__, name)
    # an option an entry point does not take is said so in its docstring
    for fn in (sp.moments, sp.search_route):
        assert "There is no `dense`" in inspect.getdoc(fn)
    assert "no `throw`" in inspect.getdoc(sp.reselect_route)
    for fn in (sp.study, sp.tune):
        assert "takes no ODE" in inspect.getdoc(fn)


BAD = [
    (dict(dt0=0.0), r"`dt0` must be None or a nonzero finite real number .*got 0.0 \(float\)"),
    (dict(dt0="a"), r"`dt0` must be None or a nonzero finite real number .*got 'a' \(str\)"),
    (
        dict(stepsize_controller=dfx.ConstantStepSize()),
        r"`dt0` must be given with `stepsize_controller=diffrax.ConstantStepSize\(\)`: it is "
        r"the step \(its magnitude, in t\); got None\.",
    ),
    (dict(max_steps=0), r"`max_steps` must be a positive integer or None; got 0"),
    (dict(solver="dopri8"), r"`solver` must be a diffrax Solver, e.g. `diffrax.Dopri8\(\)`"),
    (dict(stepsize_controller=1e-12), r"`stepsize_controller` must be a diffrax StepSize"),
    (
        dict(stepsize_controller=dfx.PIDController(rtol=1e-20, atol=1e-20)),
        r"`stepsize_controller` asks for rtol = 1e-20, below what float64 resolves",
    ),
]
THROW = (dict(throw="yes"), r"`throw` must be True or False; got 'yes' \(str\)")
ADJOINT = (dict(adjoint=None), r"`adjoint` must be a diffrax Adjoint.*got None \(NoneType\)")


def _entry_points(robot_plan):
    route = _route()
    return {
        "moments": lambda **kw: sp.moments(robot_plan[0], **kw),
        "search_route": lambda **kw: sp.search_route(route, **kw),
        # the options are checked before `result` (here none)
        "reselect_route": lambda **kw: sp.reselect_route(
            route, None, jax.random.key(0), n_paths=100, dt=0.1, **kw
        ),
    }


@pytest.mark.parametrize("name", ["moments", "search_route", "reselect_route"])
def test_bad_ode_options_are_refused_naming_them_before_anything_is_traced(robot_plan, name):
    call = _entry_points(robot_plan)[name]
    cases = BAD + ([THROW] if name != "reselect_route" else [])
    for kw, match in cases:
        # the spy stops any trace that reached a solve: the refusal comes first
        with pytest.raises(ValueError, match=match):
            call(**(dict(adjoint=_Spy()) | kw))
    kw, match = ADJOINT
    with pytest.raises(ValueError, match=match):
        call(**kw)
    # an option that has no meaning here is not an argument: never silently ignored
    with pytest.raises(TypeError, match="dense"):
        call(dense=False)
    if name == "reselect_route":
        with pytest.raises(TypeError, match="throw"):
            call(throw=False)
    if name != "search_route":  # diffrax refused it inside the trace, in its own words
        with pytest.raises(ValueError, match=r"`adjoint=BacksolveAdjoint\(\)` cannot run"):
            call(adjoint=dfx.BacksolveAdjoint())


def test_the_options_reach_every_solve(robot_plan, route_result):
    route, result = route_result
    calls = {
        "moments": lambda **kw: sp.moments(robot_plan[0], **kw),
        "search_route": lambda **kw: sp.search_route(route, **kw),
        "brute force": lambda **kw: sp.search_route(route, method=sp.Brute(), **kw),
        "reselect_route": lambda **kw: sp.reselect_route(
            route, result, jax.random.key(0), n_paths=100, dt=0.1, **kw
        ),
    }
    for name, call in calls.items():
        for dt0 in (None, 0.3):
            _SEEN.clear()
            with pytest.raises(_Reached):
                call(adjoint=_Spy(), solver=dfx.Tsit5(), dt0=dt0, max_steps=77)
            seen = _SEEN[-1]
            assert isinstance(seen["solver"], dfx.Tsit5), name
            assert seen["max_steps"] == 77, name
            # traced here (the stage's length converts it): given or not
            assert (seen["dt0"] is None) == (dt0 is None), name


@pytest.mark.extended
def test_moments_with_a_constant_step_match_the_adaptive_default(robot_plan):
    """`dt0` reaches each stage's solve converted to its normalised time: the robot's
    stages are 3 long, so a step of 0.01 in t is 300 steps a stage, which
    `max_steps=300` allows and a step of 0.0099 (304 steps) does not."""
    plan, ref = robot_plan

    def constant(dt0):  # dt0 an array: one compilation for every step
        return sp.moments(
            plan,
            stepsize_controller=dfx.ConstantStepSize(),
            dt0=jnp.asarray(dt0),
            max_steps=300,
            throw=False,
        )

    for dt0 in (0.01, -0.01):  # the step's magnitude
        mom = constant(dt0)
        assert bool(mom.result == sp.RESULTS.successful)
        # measured: 3.6e-13 relative, 2.4e-12 on the covariances
        assert float(mom.expected_cost) == pytest.approx(float(ref.expected_cost), rel=1e-11)
        np.testing.assert_allclose(mom.cov, ref.cov, rtol=0, atol=1e-10)
        np.testing.assert_allclose(mom.mean, ref.mean, rtol=0, atol=1e-10)
    short = constant(0.0099)  # throw=False: a code, not an error
    assert bool(short.result == sp.RESULTS.max_steps_reached)
    assert np.isnan(float(short.expected_cost))


@pytest.mark.extended
def test_route_search_with_a_constant_step_matches_the_adaptive_default(route_result):
    """As for the moments: the last stage is 1.5 long, so a step of 0.05 is 30 steps,
    which `max_steps=30` allows, and a step of 0.049 (31 steps) is not; with
    `throw=False` that is a code in the result, with the default an error naming the
    stage and candidate (one compiled program for both: the sweeps never raise)."""
    route, ref = route_result
    assert bool(ref.result == sp.RESULTS.successful)

    def constant(dt0, **kw):
        return sp.search_route(
            route,
            stepsize_controller=dfx.ConstantStepSize(),
            dt0=jnp.asarray(dt0),
            max_steps=30,
            **kw,
        )

    fixed = constant(0.05)
    assert bool(fixed.result == sp.RESULTS.successful) and fixed.route == ref.route
    # measured: 1.8e-13
    assert float(fixed.value) == pytest.approx(float(ref.value), rel=1e-11)
    short = constant(0.049, throw=False)
    assert bool(short.result == sp.RESULTS.max_steps_reached)
    assert short.route == () and np.isnan(short.value) and short.survivors == (0, 0)
    with pytest.raises(
        ValueError,
        match=r"`stages\[1\]` candidate 0: the stage's sweep failed .*The sweep reported: "
        r"The maximum number of solver steps was reached.*Pass `throw=False`",
    ):
        constant(0.049)


def test_route_search_without_throw_searches_the_sequences_that_solved(route_result):
    route, _ = route_result
    # candidate 1 of the last stage overflows (alpha^2 > 1e308): the search without it
    big = _route(last=dict(candidates=[[1.0], [1e200]]))
    without = sp.search_route(_route(last=dict(candidates=[[1.0]])))
    with pytest.raises(ValueError, match=r"`stages\[1\]` candidate 1: .*infinite or NaN"):
        sp.search_route(big)
    found = sp.search_route(big, throw=False)
    assert bool(found.result == sp.RESULTS.non_finite)
    assert found.route == without.route and found.survivors == (2, 1)
    assert float(found.value) == pytest.approx(float(without.value), rel=1e-12)
    # the sweeps solve, but the values from x0 overflow
    far = sp.RouteProblem([1e160, 0.0], 0.0, route.stages)
    with pytest.raises(ValueError, match=r"the value of node sequence \[\d, \d\] from x0 came"):
        sp.search_route(far)
    assert bool(sp.search_route(far, throw=False).result == sp.RESULTS.non_finite)
    # no sequence solves (x' = 0 on the first stage: its Gramian is singular)
    stuck = _route(first=dict(A=np.zeros((2, 2))))
    none = sp.search_route(stuck, throw=False)
    assert bool(none.result == sp.RESULTS.singular_gramian)
    assert none.route == () and np.isnan(none.value) and none.values.shape == (0,)
    with pytest.raises(ValueError, match=r"`result` holds no route: no sequence solved"):
        sp.reselect_route(stuck, none, jax.random.key(0), n_paths=100, dt=0.1)


@pytest.mark.extended
def test_brute_force_without_throw_reports_the_sequences_that_failed():
    stuck = _route(first=dict(A=np.zeros((2, 2))))
    with pytest.raises(ValueError, match=r"the sweep of node sequence \[0, 0\] failed: The Gram"):
        sp.search_route(stuck, method=sp.Brute())
    none = sp.search_route(stuck, method=sp.Brute(), throw=False)
    assert bool(none.result == sp.RESULTS.singular_gramian)
    assert none.route == () and np.isnan(none.value) and np.isnan(none.values).all()
    big = _route(last=dict(candidates=[[1.0], [1e200]]))
    brute = sp.search_route(big, method=sp.Brute(), throw=False)
    exact = sp.search_route(big, throw=False)
    assert bool(brute.result == sp.RESULTS.non_finite) and brute.route == exact.route
    assert float(brute.value) == pytest.approx(float(exact.value), rel=1e-12)
    assert np.isnan(np.asarray(brute.values)).sum() == 2  # the two sequences through 1e200
