"""sphjax: differentiable weakly-compressible SPH for viscous shallow-depth sloshing."""

from ._version import __version__ as __version__
from .calibration import FitResult as FitResult
from .calibration import JointReference as JointReference
from .calibration import Reference as Reference
from .calibration import calibrate as calibrate
from .calibration import load_reference as load_reference
from .compile_cache import enable as enable_compilation_cache  # noqa: F401 (public)
from .config import Block as Block
from .config import ConfigError as ConfigError
from .config import GhostPressure as GhostPressure
from .config import Params as Params
from .config import Scene as Scene
from .config import Start as Start
from .config import Viscosity as Viscosity
from .config import Wall as Wall
from .config import WallCondition as WallCondition
from .driver import RunResult as RunResult
from .driver import SimulationError as SimulationError
from .driver import run as run
from .driver import simulate as simulate
from .driver import stack_params as stack_params
from .ensemble import EnsembleObjective as EnsembleObjective
from .grad import Objective as Objective
from .integrate import dt_limits as dt_limits
from .integrate import prime as prime
from .integrate import stable_dt as stable_dt
from .io import read_result as read_result
from .kernels import Kernel as Kernel
from .neighbours import allocate as allocate
from .state import State as State
from .state import initial_state as initial_state
from .sweep import SweepResult as SweepResult
from .sweep import read_sweep as read_sweep
from .sweep import run_sweep as run_sweep
from .sweep import sweep_params as sweep_params
from .sweep import write_sweep as write_sweep
