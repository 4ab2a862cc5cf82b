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
from .embedding import ConvexModel, Domain, SectorBounds, convex_model, sector_bounds
from .synthesis import Design, build_problem, design, load_design, solve_problem
from .verification import Verification, verify
from .control import ComputedTorque, PDCComputedTorque
from .simulation import (PaperNoise, QuinticTrajectory, SimulationLog, SineTrajectory, Trajectory,
                         paper_trajectory, simulate)

__version__ = "0.1.0"

__all__ = [
    "Robot", "load_robot", "builtin_robots",
    "Factorization", "FactorizationBatch", "factorize", "factorize_batch",
    "Domain", "sector_bounds", "SectorBounds", "ConvexModel", "convex_model",
    "design", "Design", "load_design", "build_problem", "solve_problem",
    "verify", "Verification",
    "ComputedTorque", "PDCComputedTorque", "simulate", "SimulationLog", "Trajectory", "SineTrajectory",
    "QuinticTrajectory", "paper_trajectory", "PaperNoise",
    "CtpdcError", "InputError", "URDFError", "ConfigError", "DesignFileError", "UnknownRobotError",
    "ModelError", "SolverError", "SimulationError",
]
