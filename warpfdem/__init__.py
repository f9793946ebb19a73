"""warpfdem: 2-D combined finite-discrete element simulation of fracturing brittle materials on Warp."""
from .device import init as _init_warp

_init_warp()  # quietly: no banner, and no CUDA-driver warning on a machine without the driver

from .errors import BlowUpError, ConfigError, MeshError, TimeStepError, WarpFDEMError
from .materials import JointProperties, Material
from .mesh import TriMesh
from .model import Model, ModelBuilder
from .solver import Solver
from .state import State

__version__ = "0.1.0"

from .lab import LabResult, read_history, run_lab  # noqa: E402  (the lab layer reads __version__)

__all__ = [
    "BlowUpError", "ConfigError", "MeshError", "TimeStepError", "WarpFDEMError",
    "JointProperties", "Material", "TriMesh", "Model", "ModelBuilder", "Solver", "State",
    "LabResult", "run_lab", "read_history",
]
