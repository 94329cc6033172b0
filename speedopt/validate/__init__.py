"""Validation of speedopt's inverse dynamics against an independent multibody engine (MuJoCo).

MuJoCo is the optional extra ``speedopt[validate]``; it is imported only inside this package's
functions, so ``import speedopt.validate`` works without it and :func:`mujoco_available` says
whether the comparison can run.
"""

from __future__ import annotations

from .compare import ForceComparison, Validation, plot, validate
from .mujoco_model import SolverSettings, build_model, mjcf

__all__ = ["ForceComparison", "SolverSettings", "Validation", "build_model", "mjcf", "mujoco_available",
           "plot", "validate"]

INSTALL_HINT = "MuJoCo is not installed: pip install 'speedopt[validate]'"


def mujoco_available() -> bool:
    """True if ``import mujoco`` succeeds (a broken install counts as missing)."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True
