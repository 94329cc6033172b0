"""speedopt: print-time optimiser for parallel-kinematics 3D printers."""

from .dynamics import Dynamics, dynamics_for
from .kinematics import Kinematics, WorkspaceError, kinematics_for
from .machine import Limits, Machine, MachineError, load_machine, reference_machine

__version__ = "0.1.0"

__all__ = [
    "Dynamics", "Kinematics", "Limits", "Machine", "MachineError", "WorkspaceError",
    "dynamics_for", "kinematics_for", "load_machine", "reference_machine",
]
