"""Pipeline stage 1: robot models from URDF (strict parse, registry, drives, Pinocchio model)."""

from .drives import Drives, JointDrive
from .model import LoadOptions, Robot, load_robot, robot_from_options
from .registry import RobotEntry, builtin_robots, left_out

__all__ = ["Robot", "LoadOptions", "load_robot", "robot_from_options", "RobotEntry", "builtin_robots", "left_out",
           "Drives", "JointDrive"]
