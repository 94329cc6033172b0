"""speedopt's inverse dynamics against an independent multibody engine (MuJoCo), paper Fig. 14.

Skipped without the optional extra ``speedopt[validate]``.  One validation run (~8 s) is shared.
"""

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="MuJoCo validation needs the optional extra: pip install "
                                                "'speedopt[validate]'")

from dataclasses import replace  # noqa: E402

from speedopt import reference_machine  # noqa: E402
from speedopt.paths import paper_helix  # noqa: E402
from speedopt.paths.base import ToolPath  # noqa: E402
from speedopt.timing.laws import make_law  # noqa: E402
from speedopt.timing.trajectory import Trajectory  # noqa: E402
from speedopt.validate import build_model, validate  # noqa: E402
from speedopt.validate.compare import N_COMPARE, inverse_forces  # noqa: E402

# Friction on: MuJoCo's frictionloss is a constraint (static friction at rest, a stiff but finite
# transition through zero velocity) while speedopt's Coulomb term is 0.8 N tanh(v / 1 mm/s).  The two
# differ only where a slider reverses (about 80 reversals at 10 s) and at the start and end at rest,
# by up to the full 0.8 N for a few ms each; that is ~2 % RMS.  Away from reversals they must agree
# closely, which is the sharper check.
FRICTION_RELATIVE_RMS = 0.03
FRICTION_SLIDING_SPEED = 0.02  # m/s: tanh(20) = 1 and MuJoCo's friction force is saturated
FRICTION_SLIDING_MAX_ERROR = 0.1  # N, an eighth of the Coulomb force
VIOLATION_BOUND = 1e-6  # m, loop closures along the forward simulation


@pytest.fixture(scope="module")
def result():
    return validate(reference_machine(), duration=10.0, law="constant")


def test_model_compiles_with_all_bodies():
    model = build_model(reference_machine())
    # world + 4 sliders + 8 links + platform + 2 connectors; 8 loop closures
    assert model.nbody == 16 and model.neq == 8
    assert model.nv == 4 + 16 + 6 + 2


@pytest.mark.slow
def test_friction_off_relative_rms_below_one_percent(result):
    assert len(result.inverse.t) == N_COMPARE
    assert np.all(result.inverse.relative_rms < 0.01), result.inverse.relative_rms
    # The simulated motion (stiff servos, no feed-forward) gives the same forces.
    assert np.all(result.forward.relative_rms < 0.01), result.forward.relative_rms


@pytest.mark.slow
def test_inverse_problem_is_well_posed(result):
    assert result.inverse_residual_N < 1e-8
    assert result.null_space_f < 1e-9  # the drive forces are unique despite redundant closures
    assert result.violation_inverse_m < 1e-12  # speedopt's state closes every loop


class TiltingHelix(ToolPath):
    """The paper's helix with the platform rocking, theta = amp sin(2 pi cycles s / length): the paper's
    path keeps theta = 0, which leaves the rotation terms (Ixx theta'', Rx(theta), connectors) untested."""

    name = "tilting-helix"

    def __init__(self, amp: float = 0.4, cycles: float = 5.0):
        self.helix, self.amp = paper_helix(), amp
        self.w = 2 * math.pi * cycles / self.helix.length

    @property
    def length(self):
        return self.helix.length

    def evaluate(self, s, order=0):
        out = self.helix.evaluate(s, order)
        out[:, 3] = self.amp * self.w**order * np.sin(self.w * np.atleast_1d(s) + order * math.pi / 2)
        return out


def _general_machine():
    """Tilted rails at different heights, heavier links and connectors, an off-axis centre of mass,
    a non-symmetric inertia and tilted gravity: nothing of the reference machine's symmetry."""
    m = reference_machine()
    pods = []
    for i, p in enumerate(m.pods):
        k = np.array([0.15 * np.sign(p.rail_point[0]), 0.1 * np.sign(p.rail_point[1]), 1.0])
        pods.append(replace(p, rail_direction=tuple(k / np.linalg.norm(k)),
                            rail_point=(p.rail_point[0], p.rail_point[1], 0.02 * i)))
    return m.with_values(pods=tuple(pods), link_mass=0.05, connector_mass=0.04, platform_com=(0.01, 0.005, -0.03),
                         platform_inertia=(4e-4, 3e-4, 2e-4), gravity=(0.5, 0.0, -9.81))


@pytest.mark.parametrize("machine_kind", ["reference", "general"])
def test_inverse_with_rotation_and_any_machine(machine_kind):
    machine = (reference_machine() if machine_kind == "reference" else _general_machine()).without_friction()
    path = TiltingHelix()
    s = Trajectory(path, machine, make_law("quintic", path.length, 10.0)).sample(np.linspace(0, 10, 201))
    assert np.ptp(s.pose[:, 3]) > 0.7  # the platform really rotates
    f, residual, null_f, gap = inverse_forces(machine, s)
    rel = np.sqrt(np.mean((f - s.f_rigid) ** 2, axis=0) / np.mean(s.f_rigid**2, axis=0))
    assert np.all(rel < 0.01), rel
    assert residual < 1e-8 and null_f < 1e-9 and gap < 1e-12


@pytest.mark.slow
def test_friction_on(result):
    comp = result.forward_friction
    assert np.all(comp.relative_rms < FRICTION_RELATIVE_RMS), comp.relative_rms
    sliding = np.abs(result.qd) > FRICTION_SLIDING_SPEED
    assert sliding.mean() > 0.9
    err = np.where(sliding, np.abs(comp.error), 0.0).max(axis=0)
    assert np.all(err < FRICTION_SLIDING_MAX_ERROR), err
    # friction does matter here: it changes the forces by far more than the tolerance
    assert np.all(np.sqrt(np.mean((comp.speedopt - result.inverse.speedopt) ** 2, axis=0)) > 0.3)


@pytest.mark.slow
def test_constraint_violation_bound(result):
    assert result.violation_forward_m < VIOLATION_BOUND
    assert result.tracking_error_m < 1e-4


def _speedopt(*args):
    exe = os.path.join(os.path.dirname(sys.executable), "speedopt")
    exe = exe if os.path.exists(exe) else shutil.which("speedopt")
    assert exe, "the speedopt console script is not installed"
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_cli_json_and_plot(tmp_path):
    png = tmp_path / "fig14.png"
    # The quintic law reaches the machine's 20 N force limit at 10 s: the other law, peak forces 4x the
    # constant law's and accelerations twice as high (a smaller timestep is chosen for them).
    res = _speedopt("validate", "--duration", "10", "--law", "quintic", "--json", "--plot", str(png))
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["engine"] == "mujoco" and data["duration_s"] == 10.0 and data["law"] == "quintic"
    for key in ("rms_error_N", "max_error_N", "relative_rms"):
        assert len(data[key]) == 4
    assert max(data["relative_rms"]) < 0.01
    assert len(data["friction_on"]["relative_rms"]) == 4
    assert data["max_constraint_violation_m"] < VIOLATION_BOUND
    assert png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_cli_table():
    res = _speedopt("validate", "--duration", "1")
    assert res.returncode == 0, res.stderr
    assert "relative rms" in res.stdout and "friction on" in res.stdout


def test_cli_without_mujoco():
    # Hide mujoco from the interpreter: the command must say how to install it and exit 2.
    code = ("import sys; sys.modules['mujoco'] = None; from speedopt.cli import main; "
            "sys.exit(main(['validate']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "pip install 'speedopt[validate]'" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
