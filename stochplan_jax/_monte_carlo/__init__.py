"""Monte Carlo simulation of a plan's policy: engines, layout, statistics, checkpoints.

See `docs/architecture.md` for what lives where in this folder. The other families (the
routes' feedback re-selection) use the Monte Carlo family through the entry points
re-exported here, never its modules one by one: its argument checks, the grid rule,
the tables and their memory, the engines, and `scalar_estimates`, which runs and
reduces a caller's tables as `monte_carlo` runs a plan's.
"""

from ._checks import check_dt as check_dt
from ._checks import check_engine as check_engine
from ._checks import check_key as check_key
from ._checks import check_n_paths as check_n_paths
from ._checks import check_save_paths as check_save_paths
from ._engine.base import AbstractEngine as AbstractEngine
from ._engine.base import SimulatedPaths as SimulatedPaths
from ._engine.euler import EulerMaruyama as EulerMaruyama
from ._layout import BLOCK as BLOCK
from ._layout import available_bytes as available_bytes
from ._layout import table_bytes as table_bytes
from ._scalars import first_block as first_block
from ._scalars import scalar_estimates as scalar_estimates
from ._tables import AbstractBranching as AbstractBranching
from ._tables import StageTable as StageTable
from ._tables import WaypointPenalty as WaypointPenalty
from ._tables import grid_steps as grid_steps
from ._tables import noise_pattern as noise_pattern
from ._tables import noise_tables as noise_tables
