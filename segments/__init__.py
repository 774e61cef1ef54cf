"""crguard.segments — continuum-segment physics: modal kinematics, sensing, dynamics, friction.

Units are SI; modal coefficients are curvatures (1/m). Every model function takes tensors with a
leading batch dimension (float64 by default, any device). This room imports nothing else of
crguard's.
"""

from .config import ConfigError, RobotConfig, SegmentConfig, load_robot_config
from .dynamics import Contacts, CycleTerms, cycle_terms
from .params import SegmentParams, build_params, stack_params
from .robot import Robot, Segment, load_robot

__all__ = [
    "ConfigError",
    "Contacts",
    "CycleTerms",
    "Robot",
    "RobotConfig",
    "Segment",
    "SegmentConfig",
    "SegmentParams",
    "build_params",
    "cycle_terms",
    "load_robot",
    "load_robot_config",
    "stack_params",
]
