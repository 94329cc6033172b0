"""Time laws s(t) along a path: analytic ones (the paper's study) and grid ones (optimisers).

A law maps time t in [0, duration] to (s, sd, sdd): path position (m), speed (m/s) and
acceleration (m/s^2) along the path.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from ..arrays import clip, data_address

LAWS = ("constant", "quintic")
DEFAULT_RAMP_FRACTION = 0.05  # of the duration, for each of the start and stop ramps
INVERSION_SAMPLES = 200001  # s(t) table inverted by interpolation where a law has no closed-form inverse


class TimeLaw(ABC):
    name: str
    duration: float
    length: float

    @abstractmethod
    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sd, sdd) at times t (vectorised; t is clipped to [0, duration])."""

    def check_times(self, n: int) -> np.ndarray:
        """Times at which to check limits: n evenly spaced samples by default."""
        return np.linspace(0.0, self.duration, n)

    def jerk_times(self, n: int) -> np.ndarray:
        """Times between which jerk is taken as a difference quotient of acceleration."""
        return self.check_times(n)

    def times_at(self, s: np.ndarray) -> np.ndarray:
        """Times at which the law reaches path positions s (s(t) is non-decreasing).

        By interpolation in a dense table of s(t); exact where a law knows better.
        """
        t = np.linspace(0.0, self.duration, INVERSION_SAMPLES)
        pos = np.maximum.accumulate(self.state(t)[0])
        return np.interp(s, pos, t)


class QuinticLaw(TimeLaw):
    """Rest to rest: s = S (10 tau^3 - 15 tau^4 + 6 tau^5), tau = t / T."""

    name = "quintic"

    def __init__(self, length: float, duration: float):
        if duration <= 0:
            raise ValueError("duration must be > 0")
        self.length, self.duration = length, duration

    def state(self, t):
        T, S = self.duration, self.length
        x = clip(np.asarray(t, dtype=float) / T, 0.0, 1.0)
        s = S * x**3 * (10 - 15 * x + 6 * x**2)
        sd = S / T * 30 * x**2 * (1 - x) ** 2
        sdd = S / T**2 * 60 * x * (1 - x) * (1 - 2 * x)
        return s, sd, sdd


class ConstantSpeedLaw(TimeLaw):
    """Constant speed V between smooth start and stop ramps of ``ramp_fraction * T`` each.

    The ramps follow the quintic smoothstep h(x) = 10x^3 - 15x^4 + 6x^5 in speed, so
    acceleration is continuous and jerk bounded; V = S / (T (1 - ramp_fraction)).
    """

    name = "constant"

    def __init__(self, length: float, duration: float, ramp_fraction: float = DEFAULT_RAMP_FRACTION):
        if duration <= 0:
            raise ValueError("duration must be > 0")
        if not 0 < ramp_fraction <= 0.5:
            raise ValueError("ramp_fraction must be in (0, 0.5]")
        self.length, self.duration, self.ramp_fraction = length, duration, ramp_fraction
        self.speed = length / (duration * (1 - ramp_fraction))

    def state(self, t):
        T, V = self.duration, self.speed
        tr = self.ramp_fraction * T
        t = clip(np.asarray(t, dtype=float), 0.0, T)
        # Time from the nearer end, and +1 for the start ramp, -1 for the stop ramp.
        start = t < 0.5 * T
        tau = np.where(start, t, T - t)
        x = clip(tau / tr, 0.0, 1.0)
        h = x**3 * (10 - 15 * x + 6 * x**2)
        dh = 30 * x**2 * (1 - x) ** 2 / tr
        H = tr * x**4 * (2.5 - 3 * x + x**2)  # integral of h over the ramp, tr/2 at x = 1
        in_ramp = tau < tr
        dist = np.where(in_ramp, V * H, V * (0.5 * tr + (tau - tr)))
        s = np.where(start, dist, self.length - dist)
        sd = np.where(in_ramp, V * h, V)
        sdd = np.where(in_ramp, np.where(start, V * dh, -V * dh), 0.0)
        return s, sd, sdd


def make_law(name: str, length: float, duration: float) -> TimeLaw:
    """A law by name: 'constant' or 'quintic'."""
    if name == "constant":
        return ConstantSpeedLaw(length, duration)
    if name == "quintic":
        return QuinticLaw(length, duration)
    raise ValueError(f"unknown time law {name!r}; choose from {', '.join(LAWS)}")


class GridLaw(TimeLaw):
    """Speeds sd_k at grid points s_k with constant sdd on each interval (the TOPP model).

    On interval k: sdd = (sd_{k+1}^2 - sd_k^2) / (2 ds_k) and dt_k = 2 ds_k / (sd_k + sd_{k+1}).
    """

    def __init__(self, s: np.ndarray, sd: np.ndarray, name: str):
        self.s = np.asarray(s, dtype=float)
        self.sd = np.maximum(np.asarray(sd, dtype=float), 0.0)
        self.name = name
        n = len(self.s)
        if _tables(self, n):
            return
        ds = np.diff(self.s)
        speed_sum = self.sd[:-1] + self.sd[1:]
        if np.any(speed_sum <= 0):
            k = int(np.argmax(speed_sum <= 0))
            raise ValueError(f"speed is zero on both ends of grid interval {k} (s = {self.s[k]:.4g} m)")
        self.dt = 2 * ds / speed_sum
        self.t = np.concatenate([[0.0], self.dt.cumsum()])
        self.sdd = (self.sd[1:] ** 2 - self.sd[:-1] ** 2) / (2 * ds)
        self.duration = float(self.t[-1])
        self.length = float(self.s[-1] - self.s[0])

    def state(self, t):
        t = clip(np.asarray(t, dtype=float), 0.0, self.duration)
        k = clip(self.t.searchsorted(t, side="right") - 1, 0, len(self.dt) - 1)
        tau = t - self.t[k]
        u = self.sdd[k]
        return self.s[k] + self.sd[k] * tau + 0.5 * u * tau**2, self.sd[k] + u * tau, u

    def jerk_times(self, n: int) -> np.ndarray:
        """The grid points: sdd is constant between them, so jerk is the jump over the interval."""
        return self.t

    def times_at(self, s: np.ndarray) -> np.ndarray:
        s = clip(np.asarray(s, dtype=float), self.s[0], self.s[-1])
        return grid_times_at(self.s, self.t, self.sd, s, self.sdd)

    def check_fractions(self, n: int) -> np.ndarray:
        """Where :meth:`check_times` samples each interval, as fractions of its length in s: the
        grid point (0) and evenly spaced points inside, enough for at least n samples in all."""
        per = max(1, int(np.ceil(n / len(self.dt))))
        return np.arange(per) / per

    def check_times(self, n: int) -> np.ndarray:
        """Grid points plus evenly spaced points inside intervals, at least n in all: the
        intervals' samples in order (:meth:`check_fractions` each), then the end."""
        frac = self.check_fractions(n)
        # Split each interval evenly in s; invert s(t) on the interval for the times.
        ds = np.diff(self.s)
        s_in = self.s[:-1, None] + ds[:, None] * frac[None, :]
        tau = _time_to_reach(self.sd[:-1, None], self.sdd[:, None], s_in - self.s[:-1, None])
        times = (self.t[:-1, None] + tau).ravel()
        return np.concatenate([times, [self.duration]])


_CHECK_KERNEL: list = []  # [speedopt.timing.check.KERNEL], once imported


def _tables(law: GridLaw, n: int) -> bool:
    """GridLaw's dt, t, sdd, duration and length by the re-check's kernel (``grid_law`` in
    check_kernel.c: the same operations in the same order, so the same values); False where
    numpy must make them (no kernel, fewer than 2 points, other shapes).  Raises GridLaw's
    ValueError for an interval with both speeds 0."""
    s, sd = law.s, law.sd
    if n < 2 or s.shape != (n,) or sd.shape != (n,):
        return False
    if not _CHECK_KERNEL:
        from .check import KERNEL  # (check imports this module)

        _CHECK_KERNEL.append(KERNEL)
    lib = _CHECK_KERNEL[0].load()
    if lib is None:
        return False
    if not s.flags.c_contiguous:
        s = np.ascontiguousarray(s)
    block = np.empty(3 * n - 2)  # dt (n - 1), t (n), sdd (n - 1)
    at = data_address(block)
    status = lib.grid_law(n, data_address(s), data_address(sd), at, at + 8 * (n - 1), at + 16 * n - 8)
    if status:
        k = status - 1
        raise ValueError(f"speed is zero on both ends of grid interval {k} (s = {law.s[k]:.4g} m)")
    law.dt, law.t, law.sdd = block[:n - 1], block[n - 1:2 * n - 1], block[2 * n - 1:]
    law.duration = float(law.t[-1])
    law.length = float(law.s[-1] - law.s[0])
    return True


def grid_times_at(s_grid: np.ndarray, t_grid: np.ndarray, sd_grid: np.ndarray, s: np.ndarray,
                  sdd: np.ndarray | None = None) -> np.ndarray:
    """Times at positions ``s`` (m) of a grid profile (s_k m, t_k s, sd_k m/s) with constant sdd
    on each interval: the :class:`GridLaw` model, also for profiles joined from several laws.

    ``sdd`` (per interval, m/s^2) defaults to (sd_{k+1}^2 - sd_k^2) / (2 ds_k); positions outside
    the grid take the time of its nearer end.
    """
    s = np.asarray(s, dtype=float)
    k = clip(s_grid.searchsorted(s, side="right") - 1, 0, len(s_grid) - 2)
    ds = s_grid[k + 1] - s_grid[k]
    if sdd is None:
        sdd_k = (sd_grid[k + 1] ** 2 - sd_grid[k] ** 2) / (2 * np.where(ds > 0, ds, 1.0))
    else:
        sdd_k = sdd[k]
    d = clip(s - s_grid[k], 0.0, ds)
    return t_grid[k] + _time_to_reach(sd_grid[k], sdd_k, d)


def _time_to_reach(v0: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Time to cover distance d from speed v0 at constant acceleration a (stable form)."""
    disc = np.sqrt(np.maximum(v0**2 + 2 * a * d, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(v0 + disc > 0, 2 * d / (v0 + disc), 0.0)
    return t
