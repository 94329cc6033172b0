"""speedopt: print-time optimiser for parallel-kinematics 3D printers.

The public API, in the order data flows: machine -> kinematics -> dynamics -> path -> timing -> outputs.

Names are imported on first use (PEP 562), so ``import speedopt.cli`` (the console script) costs
milliseconds, not the ~2 s of CasADi, toppra and matplotlib: the command line can then turn a
Ctrl-C during those imports into one line (see :mod:`speedopt.cli`).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# Public name -> the module that defines it (relative to this package), in data-flow order.
_EXPORTS: dict[str, str] = {
    "InfeasibleError": ".errors", "SpeedoptError": ".errors",
    "Limits": ".machine", "Machine": ".machine", "MachineError": ".machine", "reference_machine": ".machine",
    "Kinematics": ".kinematics", "WorkspaceError": ".kinematics", "kinematics_for": ".kinematics",
    "Dynamics": ".dynamics", "dynamics_for": ".dynamics",
    "HelixPath": ".paths", "SplinePath": ".paths", "ToolPath": ".paths", "load_path": ".paths",
    "paper_helix": ".paths",
    "METHODS": ".timing", "TimingResult": ".timing", "default_limits": ".timing", "optimise_duration": ".timing",
    "optimise_methods": ".timing",
    "make_law": ".timing.laws",
    "Samples": ".timing.trajectory", "Trajectory": ".timing.trajectory",
    "RetimeOptions": ".retime", "RetimeReport": ".retime", "SpeedCaps": ".retime", "retime_file": ".retime",
    "retime_gcode": ".retime",
    "paper_study": ".studies.paper",
    "run_sweep": ".studies.sweep",
}
_ALIASES = {"load_machine": (".kinematics", "load_checked_machine")}

__all__ = sorted([*_EXPORTS, *_ALIASES])


def __getattr__(name: str) -> object:
    if name in _EXPORTS:
        module, attr = _EXPORTS[name], name
    elif name in _ALIASES:
        module, attr = _ALIASES[name]
    else:
        raise AttributeError(f"module 'speedopt' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), attr)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
