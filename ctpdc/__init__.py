"""ctpdc: robust computed-torque tracking controllers with a PDC outer loop.

The pipeline, one stage per module:
robot model (:mod:`ctpdc.robot`) → factorization (:mod:`ctpdc.factorization`)
→ convex embedding → LMI synthesis → verification → control and simulation.

Sign convention everywhere: e = q_d − q, ė = v_d − v, ē = [e; ė].
"""

from .errors import (ConfigError, CtpdcError, DesignFileError, InputError, ModelError, SimulationError,
                     SolverError, UnknownRobotError, URDFError)
from .factorization import Factorization, FactorizationBatch, factorize, factorize_batch
from .robot import Robot, builtin_robots, load_robot

__version__ = "0.1.0"

__all__ = [
    "Robot", "load_robot", "builtin_robots",
    "Factorization", "FactorizationBatch", "factorize", "factorize_batch",
    "CtpdcError", "InputError", "URDFError", "ConfigError", "DesignFileError", "UnknownRobotError",
    "ModelError", "SolverError", "SimulationError",
]
