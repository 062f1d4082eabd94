"""stochplan_jax: stochastic trajectory planning for linear SDEs with multiplicative noise."""

from ._io import load_problem as load_problem, read_problem_file as read_problem_file
from ._moments import Moments as Moments, moments as moments
from ._problem import (
    Constraint as Constraint,
    Penalty as Penalty,
    Problem as Problem,
    Stage as Stage,
)
from ._solution import RESULTS as RESULTS, Plan as Plan, StageSolution as StageSolution
from ._sweep import solve as solve
from . import examples as examples

__version__ = "0.1.0"
