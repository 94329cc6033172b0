"""speedopt: print-time optimiser for parallel-kinematics 3D printers.

The public API, in the order data flows: machine -> kinematics -> dynamics -> path -> timing -> outputs.
"""

from .dynamics import Dynamics, dynamics_for
from .errors import InfeasibleError, SpeedoptError
from .kinematics import Kinematics, WorkspaceError, kinematics_for
from .kinematics import load_checked_machine as load_machine
from .machine import Limits, Machine, MachineError, reference_machine
from .paths import HelixPath, SplinePath, ToolPath, load_path, paper_helix
from .timing import METHODS, TimingResult, default_limits, optimise_duration, optimise_methods
from .timing.laws import make_law
from .timing.trajectory import Samples, Trajectory

__version__ = "0.1.0"

# Outputs and studies import the stages above (and the version), so they come last.
from .retime import RetimeOptions, RetimeReport, SpeedCaps, retime_file, retime_gcode  # noqa: E402
from .studies.paper import paper_study  # noqa: E402
from .studies.sweep import run_sweep  # noqa: E402

__all__ = [
    "METHODS", "Dynamics", "HelixPath", "InfeasibleError", "Kinematics", "Limits", "Machine", "MachineError",
    "Samples", "SpeedCaps", "SpeedoptError", "SplinePath", "TimingResult", "ToolPath", "Trajectory", "WorkspaceError",
    "default_limits", "dynamics_for", "kinematics_for", "load_machine", "load_path", "make_law",
    "optimise_duration", "optimise_methods", "paper_helix", "paper_study", "reference_machine", "RetimeOptions",
    "RetimeReport",
    "retime_file", "retime_gcode", "run_sweep",
]
