"""warpfdem: 2-D combined finite-discrete element simulation of fracturing brittle materials on Warp."""
from .device import configure_logging as _configure_logging

_configure_logging()

from .errors import BlowUpError, ConfigError, MeshError, TimeStepError, WarpFDEMError
from .materials import JointProperties, Material
from .mesh import TriMesh
from .model import Model, ModelBuilder
from .solver import Solver
from .state import State

__version__ = "0.1.0"

__all__ = [
    "BlowUpError", "ConfigError", "MeshError", "TimeStepError", "WarpFDEMError",
    "JointProperties", "Material", "TriMesh", "Model", "ModelBuilder", "Solver", "State",
]
