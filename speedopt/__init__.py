"""speedopt: print-time optimiser for parallel-kinematics 3D printers."""

from .dynamics import Dynamics, dynamics_for
from .kinematics import Kinematics, WorkspaceError, kinematics_for
from .kinematics import load_checked_machine as load_machine
from .machine import Limits, Machine, MachineError, reference_machine

__version__ = "0.1.0"

__all__ = [
    "Dynamics", "Kinematics", "Limits", "Machine", "MachineError", "WorkspaceError",
    "dynamics_for", "kinematics_for", "load_machine", "reference_machine",
]
