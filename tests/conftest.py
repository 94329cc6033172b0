import numpy as np
import pytest

from speedopt import kinematics_for, reference_machine
from speedopt.kinematics import pose_from_tip


@pytest.fixture(scope="session")
def machine():
    return reference_machine()


def random_tips(machine, n, rng):
    """Tip points (x, y, z, theta) uniformly inside the printable region."""
    ws = machine.workspace
    r = ws.radius * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(ws.z_min, ws.z_max, n)
    th = np.radians(rng.uniform(-ws.theta_max_deg, ws.theta_max_deg, n))
    return np.column_stack([r * np.cos(a), r * np.sin(a), z, th])


@pytest.fixture(scope="session")
def random_poses(machine):
    rng = np.random.default_rng(1234)
    poses = pose_from_tip(machine, [random_tips(machine, 1000, rng)])[0]
    assert all(msg is None for msg in kinematics_for(machine).check_workspace(poses))
    return poses
