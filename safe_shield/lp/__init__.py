"""The paper's linear programs: one formulation of each constraint group, two solve paths."""

from .formulation import ConstraintGroup, LinearProgram, LPSolution, VariableBlock
from .programs import lp1, lp2, lp3, lp4, lp5

__all__ = [
    "ConstraintGroup",
    "LPSolution",
    "LinearProgram",
    "VariableBlock",
    "lp1",
    "lp2",
    "lp3",
    "lp4",
    "lp5",
]
