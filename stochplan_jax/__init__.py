"""stochplan_jax: stochastic trajectory planning for linear SDEs with multiplicative noise."""

from . import examples as examples
from ._compare import compare_policies as compare_policies
from ._engines import AbstractEngine as AbstractEngine
from ._engines import DiffraxEngine as DiffraxEngine
from ._engines import EulerMaruyama as EulerMaruyama
from ._functionals import AbstractPathFunctional as AbstractPathFunctional
from ._functionals import Event as Event
from ._functionals import Integral as Integral
from ._functionals import RunningMaximum as RunningMaximum
from ._functionals import Terminal as Terminal
from ._io import load_problem as load_problem
from ._io import read_problem_file as read_problem_file
from ._moments import Moments as Moments
from ._moments import moments as moments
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
from ._problem import Constraint as Constraint
from ._problem import Penalty as Penalty
from ._problem import Problem as Problem
from ._problem import Stage as Stage
from ._simulate import MonteCarlo as MonteCarlo
from ._simulate import SavedPaths as SavedPaths
from ._simulate import monte_carlo as monte_carlo
from ._solution import RESULTS as RESULTS
from ._solution import Plan as Plan
from ._solution import StageSolution as StageSolution
from ._study import study as study
from ._sweep import solve as solve
from ._tuning import Tuned as Tuned
from ._tuning import tune as tune

__version__ = "0.1.0"
