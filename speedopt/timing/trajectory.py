"""A time-parameterised trajectory: a tip path, a machine and a time law, sampled at any t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics import dynamics_for
from ..kinematics import pose_from_tip
from ..machine import Machine
from ..paths.base import ToolPath
from .laws import TimeLaw

CSV_COLUMNS = ("t,x,y,z,theta,q1,q2,q3,q4,qd1,qd2,qd3,qd4,qdd1,qdd2,qdd3,qdd4,"
               "f1,f2,f3,f4,p1,p2,p3,p4").split(",")


@dataclass
class Samples:
    """States at times t (N,); each other array is (N, 4). SI units.

    pose = (x, y, z, theta) of the axis point O; tip = nozzle tip (x, y, z, theta);
    power = f * qd per drive.  ``f_rigid`` and ``normal`` are None in samples taken for a limit
    check (:meth:`Trajectory.sample_drives`), which reads the drives only.
    """

    t: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    tip: np.ndarray
    pose: np.ndarray
    pd: np.ndarray
    pdd: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    f: np.ndarray
    f_rigid: np.ndarray | None = None
    normal: np.ndarray | None = None

    @property
    def power(self) -> np.ndarray:
        return self.f * self.qd

    def table(self) -> np.ndarray:
        """Rows in the order of :data:`CSV_COLUMNS`."""
        return np.column_stack([self.t, self.pose, self.q, self.qd, self.qdd, self.f, self.power])


def path_states(machine: Machine, path: ToolPath, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray):
    """Poses and their time derivatives at path positions s with speeds sd and accelerations sdd."""
    return states_from_tip(machine, path.evaluate_orders(s, (0, 1, 2)), sd, sdd)


def states_from_tip(machine: Machine, tip: list[np.ndarray], sd: np.ndarray, sdd: np.ndarray):
    """(tip, pose, pose rate, pose acceleration) from the tip and its first two s-derivatives
    (each (N, 4)) at path speeds sd and accelerations sdd (N,)."""
    p, dp, ddp = pose_from_tip(machine, tip)
    sd, sdd = np.asarray(sd)[:, None], np.asarray(sdd)[:, None]
    return tip[0], p, dp * sd, dp * sdd + ddp * sd**2


class Trajectory:
    """``path`` traversed under ``law`` on ``machine``; ``method`` names who made the law."""

    def __init__(self, path: ToolPath, machine: Machine, law: TimeLaw, method: str = ""):
        self.path, self.machine, self.law, self.method = path, machine, law, method

    @property
    def duration(self) -> float:
        return self.law.duration

    def sample(self, t: np.ndarray) -> Samples:
        """Every state quantity at times t (s), by the exact inverse dynamics."""
        t, s, sd, sdd, tip, p, pd, pdd = self._states(t)
        out = dynamics_for(self.machine).full(p, pd, pdd)
        return Samples(t=t, s=s, sd=sd, sdd=sdd, tip=tip, pose=p, pd=pd, pdd=pdd, q=out["q"],
                       qd=out["qd"], qdd=out["qdd"], f=out["f"], f_rigid=out["f_rigid"], normal=out["normal"])

    def sample_drives(self, t: np.ndarray, known: tuple | None = None, law_states: tuple | None = None) -> Samples:
        """:meth:`sample` without the rigid-body forces and normal reactions (None): what a limit
        check reads, by a leaner compiled Function with the same values.

        ``known``: (indices into t, tip, pose, dpose/ds, d2pose/ds2) where the path and poses are
        already evaluated at the law's s (e.g. a solve's grid), so only the other samples
        evaluate the path.  ``law_states``: ``self.law.state(t)`` (s, sd, sdd, each (N,)),
        where the caller has it."""
        t, s, sd, sdd, tip, p, pd, pdd = self._states(t, known, law_states)
        out = dynamics_for(self.machine).drives(p, pd, pdd)
        return Samples(t=t, s=s, sd=sd, sdd=sdd, tip=tip, pose=p, pd=pd, pdd=pdd, q=out["q"],
                       qd=out["qd"], qdd=out["qdd"], f=out["f"])

    def _states(self, t: np.ndarray, known: tuple | None = None,
                law_states: tuple | None = None) -> tuple[np.ndarray, ...]:
        """(t, s, sd, sdd, tip, pose, pose rate, pose acceleration) at times t (see
        :meth:`sample_drives` for ``known`` and ``law_states``)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if law_states is None:
            s, sd, sdd = (np.broadcast_to(x, t.shape).astype(float) for x in self.law.state(t))
        else:
            s, sd, sdd = law_states
        if known is None:
            tip, p, pd, pdd = path_states(self.machine, self.path, s, sd, sdd)
        else:
            rows, *given = known
            rest = np.ones(len(t), bool)
            rest[rows] = False
            others = rest.nonzero()[0]
            evaluated = self.path.evaluate_orders(s.take(others), (0, 1, 2))
            # each whole table gathered from [evaluated rows; given rows] in one np.take (numpy
            # assigns rows through an index several times slower)
            place = np.empty(len(t), dtype=np.intp)
            place[np.concatenate([others, rows])] = np.arange(len(t))
            tip, p, dp, ddp = (np.concatenate([part, value]).take(place, axis=0) for part, value in
                               zip((evaluated[0], *pose_from_tip(self.machine, evaluated)), given, strict=True))
            sd_, sdd_ = sd[:, None], sdd[:, None]
            pd, pdd = dp * sd_, dp * sdd_ + ddp * sd_**2  # (states_from_tip's rule)
        return t, s, sd, sdd, tip, p, pd, pdd

    def sample_uniform(self, n: int) -> Samples:
        return self.sample(np.linspace(0.0, self.duration, n))
