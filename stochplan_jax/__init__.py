"""stochplan_jax: stochastic trajectory planning for linear SDEs with multiplicative noise."""

# underscored, so that `dir(stochplan_jax)` lists the library's names only
import importlib as _importlib
import importlib.metadata as _metadata
from typing import TYPE_CHECKING as _TYPE_CHECKING

# The public names are imported lazily (PEP 562's module `__getattr__`): `import
# stochplan_jax`, and so `stochplan --help`, does not import JAX (about 1.5 s) until a
# name is first used. Type checkers and the API docs read the imports below; at run time
# `__getattr__` reads the table `_MODULES` after them. tests/test_structure.py checks
# that the two list the same names from the same modules.

if _TYPE_CHECKING:
    from . import examples as examples
    from ._bounds import ChanceConstraint as ChanceConstraint
    from ._bounds import SecondMomentBound as SecondMomentBound
    from ._compare import compare_policies as compare_policies
    from ._errors import SolveError as SolveError
    from ._io import load_problem as load_problem
    from ._io import read_problem_file as read_problem_file
    from ._moments import Moments as Moments
    from ._moments import moments as moments
    from ._monte_carlo._chance import chance_functionals as chance_functionals
    from ._monte_carlo._check import MonteCarloCheck as MonteCarloCheck
    from ._monte_carlo._check import StepBiasWarning as StepBiasWarning
    from ._monte_carlo._check import check_monte_carlo as check_monte_carlo
    from ._monte_carlo._engine.base import AbstractEngine as AbstractEngine
    from ._monte_carlo._engine.base import SimulatedPaths as SimulatedPaths
    from ._monte_carlo._engine.diffrax import DiffraxEngine as DiffraxEngine
    from ._monte_carlo._engine.euler import EulerMaruyama as EulerMaruyama
    from ._monte_carlo._functionals import AbstractPathFunctional as AbstractPathFunctional
    from ._monte_carlo._functionals import AtTime as AtTime
    from ._monte_carlo._functionals import Event as Event
    from ._monte_carlo._functionals import Integral as Integral
    from ._monte_carlo._functionals import RunningMaximum as RunningMaximum
    from ._monte_carlo._functionals import Terminal as Terminal
    from ._monte_carlo._mean import MeanCorrection as MeanCorrection
    from ._monte_carlo._mean import correct_mean as correct_mean
    from ._monte_carlo._results import MonteCarlo as MonteCarlo
    from ._monte_carlo._results import SavedPaths as SavedPaths
    from ._monte_carlo._run import monte_carlo as monte_carlo
    from ._monte_carlo._tables import AbstractBranching as AbstractBranching
    from ._monte_carlo._tables import ModelTable as ModelTable
    from ._monte_carlo._tables import StagePolicy as StagePolicy
    from ._monte_carlo._tables import StageTable as StageTable
    from ._monte_carlo._tables import WaypointPenalty as WaypointPenalty
    from ._nonlinear._gradients import converged_value as converged_value
    from ._nonlinear._iteration import History as History
    from ._nonlinear._iteration import NonlinearPlan as NonlinearPlan
    from ._nonlinear._iteration import solve_nonlinear as solve_nonlinear
    from ._nonlinear._model import NonlinearProblem as NonlinearProblem
    from ._nonlinear._model import NonlinearStage as NonlinearStage
    from ._nonlinear._nominal import Nominal as Nominal
    from ._objectives import ball_exit_bound as ball_exit_bound
    from ._objectives import cantelli_tail as cantelli_tail
    from ._objectives import expected_energy as expected_energy
    from ._objectives import gaussian_tail as gaussian_tail
    from ._objectives import output_mean_and_variance as output_mean_and_variance
    from ._objectives import position_spread as position_spread
    from ._parametrisations import AbstractParametrisation as AbstractParametrisation
    from ._parametrisations import Interval as Interval
    from ._parametrisations import Map as Map
    from ._parametrisations import Positive as Positive
    from ._parametrisations import PositiveDefinite as PositiveDefinite
    from ._parametrisations import Unconstrained as Unconstrained
    from ._plan_grid import PlanGrid as PlanGrid
    from ._plan_grid import StageGrid as StageGrid
    from ._policies import AbstractPolicy as AbstractPolicy
    from ._policies import Optimal as Optimal
    from ._policies import Replanning as Replanning
    from ._problem import Constraint as Constraint
    from ._problem import Penalty as Penalty
    from ._problem import Problem as Problem
    from ._problem import Stage as Stage
    from ._routes._feedback import RouteMonteCarlo as RouteMonteCarlo
    from ._routes._feedback import reselect_route as reselect_route
    from ._routes._files import load_route as load_route
    from ._routes._files import read_route_file as read_route_file
    from ._routes._problem import RouteProblem as RouteProblem
    from ._routes._problem import RouteStage as RouteStage
    from ._routes._problem import sequence_problem as sequence_problem
    from ._routes._search import DP as DP
    from ._routes._search import AbstractRouteMethod as AbstractRouteMethod
    from ._routes._search import Beam as Beam
    from ._routes._search import Brute as Brute
    from ._routes._search import Exact as Exact
    from ._routes._search import RouteResult as RouteResult
    from ._routes._search import RouteTails as RouteTails
    from ._routes._search import search_route as search_route
    from ._sampled import Sampled as Sampled
    from ._solution import RESULTS as RESULTS
    from ._solution import BoundsReport as BoundsReport
    from ._solution import Plan as Plan
    from ._solution import StageSolution as StageSolution
    from ._study import study as study
    from ._sweep import solve as solve
    from ._tuning import Tuned as Tuned
    from ._tuning import tune as tune


# each module and the public names it gives, as in the block above
_MODULES: dict[str, tuple[str, ...]] = {
    "_bounds": ("ChanceConstraint", "SecondMomentBound"),
    "_compare": ("compare_policies",),
    "_errors": ("SolveError",),
    "_io": ("load_problem", "read_problem_file"),
    "_moments": ("Moments", "moments"),
    "_monte_carlo._chance": ("chance_functionals",),
    "_monte_carlo._check": ("MonteCarloCheck", "StepBiasWarning", "check_monte_carlo"),
    "_monte_carlo._engine.base": ("AbstractEngine", "SimulatedPaths"),
    "_monte_carlo._engine.diffrax": ("DiffraxEngine",),
    "_monte_carlo._engine.euler": ("EulerMaruyama",),
    "_monte_carlo._functionals": (
        "AbstractPathFunctional",
        "AtTime",
        "Event",
        "Integral",
        "RunningMaximum",
        "Terminal",
    ),
    "_monte_carlo._mean": ("MeanCorrection", "correct_mean"),
    "_monte_carlo._results": ("MonteCarlo", "SavedPaths"),
    "_monte_carlo._run": ("monte_carlo",),
    "_monte_carlo._tables": (
        "AbstractBranching",
        "ModelTable",
        "StagePolicy",
        "StageTable",
        "WaypointPenalty",
    ),
    "_objectives": (
        "ball_exit_bound",
        "cantelli_tail",
        "expected_energy",
        "gaussian_tail",
        "output_mean_and_variance",
        "position_spread",
    ),
    "_parametrisations": (
        "AbstractParametrisation",
        "Interval",
        "Map",
        "Positive",
        "PositiveDefinite",
        "Unconstrained",
    ),
    "_policies": ("AbstractPolicy", "Optimal", "Replanning"),
    "_problem": ("Constraint", "Penalty", "Problem", "Stage"),
    "_routes._feedback": ("RouteMonteCarlo", "reselect_route"),
    "_routes._files": ("load_route", "read_route_file"),
    "_routes._problem": ("RouteProblem", "RouteStage", "sequence_problem"),
    "_routes._search": (
        "AbstractRouteMethod",
        "Beam",
        "Brute",
        "DP",
        "Exact",
        "RouteResult",
        "RouteTails",
        "search_route",
    ),
    "_nonlinear._gradients": ("converged_value",),
    "_nonlinear._iteration": ("History", "NonlinearPlan", "solve_nonlinear"),
    "_nonlinear._model": ("NonlinearProblem", "NonlinearStage"),
    "_nonlinear._nominal": ("Nominal",),
    "_plan_grid": ("PlanGrid", "StageGrid"),
    "_sampled": ("Sampled",),
    "_solution": ("BoundsReport", "Plan", "RESULTS", "StageSolution"),
    "_study": ("study",),
    "_sweep": ("solve",),
    "_tuning": ("Tuned", "tune"),
}
_EXPORTS = {name: module for module, names in _MODULES.items() for name in names}
# the public modules beside the names: the edge (CLI, demos, figures, examples)
_PUBLIC_MODULES = ("cli", "demo", "examples", "plot")
__all__ = sorted([*_EXPORTS, "examples"])


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(_importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    elif name in _PUBLIC_MODULES:
        value = _importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # the next use is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*_EXPORTS, *_PUBLIC_MODULES, "__version__"})


try:
    __version__ = _metadata.version("stochplan_jax")
except _metadata.PackageNotFoundError:  # run from a source tree, not installed
    __version__ = "0.0.0+unknown"
