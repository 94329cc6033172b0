"""Time-optimal timing of arbitrarily long paths: topp on bounded windows with look-ahead.

A receding horizon keeps cost linear in the path length and memory bounded by the window:
window k solves ``[s_a, s_a + W + lookahead]`` with the entry speed left by window k-1 and a
rest end condition at the far end of the look-ahead, and keeps only ``[s_a, s_a + W]``.  The
kept part ends at a speed from which the path can still stop within the look-ahead, so the next
window (which starts there and is at least as long as the look-ahead) is feasible: joins never
violate a limit.  topp's power and viscous-friction treatment is conservative but linearised at
each window's own speed profile, so in rare cases a window cannot accept the entry speed; the
previous kept part is then re-solved to end slower (half the speed, then at rest).

Grid: about one point per ``spacing`` along the path, at least ``min_points_per_move`` per move
(G-code moves of a :class:`~speedopt.paths.blend.BlendedPath`, else the stretches between
breakpoints), and every breakpoint (make_grid adds points inside tight turns, and topp
constrains each interval's end with the geometry ending there).  Limits are solved at
``margin`` of their value; every kept window is re-checked with the exact inverse dynamics
(:func:`~speedopt.timing.check.check_trajectory`), and a window whose re-check finds an
overshoot between grid points is re-solved with the overshooting limits tightened by the
overshoot.

Units SI: m, s, m/s.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field, replace

import numpy as np

from ..arrays import clip, data_address, unique
from ..errors import InfeasibleError, TimingError
from ..machine import Limits, Machine
from ..paths.base import ToolPath
from ..paths.subpath import SubPath
from .check import KERNEL, LimitCheck, check_trajectory, tightened
from .grid import GRID_RESOLUTION, SPEED_CAP, PathGrid, make_grid
from .laws import GridLaw
from .statics import assert_reachable
from .topp import topp_profile
from .trajectory import Trajectory

MIN_LENGTH = GRID_RESOLUTION  # m: rest-to-rest spans shorter than this take no time (grid.py's rule)
MIN_GAP = 2e-8  # m: grid hints closer than this to a breakpoint or another hint are dropped
REPAIRS = 2  # re-solves of a window with tightened limits after a failed re-check
TIGHTENING = 0.995  # an exceeded limit is re-solved at 0.5 % below limit / overshoot (as ``margin``):
# a window is re-checked with only ``check_per_interval`` samples per grid interval, so a denser
# later check may find a little more than this one measured
KEEP_SLACK = 0.3  # the kept part ends at the slowest grid point in its last 30 %
FALLBACK_SPEEDS = (0.9, 0.6)  # entry-speed reductions tried before a stop


@dataclass(frozen=True)
class WindowSettings:
    """Receding-horizon and grid settings (m unless stated)."""

    window: float = 0.4  # kept length per window
    lookahead: float = 0.04  # extra length solved beyond the kept part, ending at rest
    batch_length: float = 0.2  # retime: chains up to this long are timed together (in all this + look-ahead)
    spacing: float = 2e-3  # grid spacing along the path
    min_points_per_move: int = 1  # evenly spaced grid points inside every move at least
    check_per_interval: int = 3  # re-check samples per grid interval (grid point + 2 inside)
    max_rounds: int = 1  # topp's tangent-point rounds for power/viscous friction
    estimate_start: bool = True  # first tangent points from topp's closed-form estimate, not a solve
    # (one toppra run per window instead of two; as good a profile on the fixtures)
    rel_tol: float = 1e-3  # stop those rounds when the duration changes less than this
    margin: float = 0.995  # solve within this fraction of each limit: overshoots between grid
    # points then stay inside the exact limit and re-solves (repairs) are rare


@dataclass
class Window:
    """One kept stretch ``[s0, s1]`` (m, on the parent path) of a windowed timing.

    ``s`` (parent arc length, m) and ``sd`` (m/s) are the grid and speeds; ``t_start`` the time
    (s) at ``s0`` since the start of the span; ``trajectory`` runs on a :class:`SubPath` from
    ``s0`` with a :class:`GridLaw`; ``check`` is its exact re-check.
    """

    s0: float
    s1: float
    s: np.ndarray
    sd: np.ndarray
    t_start: float
    trajectory: Trajectory
    check: LimitCheck
    info: dict = field(default_factory=dict)
    offset: float = 0.0  # m: add to s0, s1, s for the position along a chain timed in parts (Carry)

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    @property
    def t(self) -> np.ndarray:
        """Times (s since the span start) at the grid points."""
        return self.t_start + self.trajectory.law.t


class WindowedTiming:
    """Windowed topp over one path; :meth:`spans` yields kept :class:`Window` s in order."""

    def __init__(self, path: ToolPath, machine: Machine, limits: Limits, settings: WindowSettings | None = None,
                 move_intervals: np.ndarray | None = None, check_reach: bool = True,
                 move_speed_caps: np.ndarray | None = None, offset: float = 0.0,
                 joints: np.ndarray | None = None):
        self.path, self.machine = path, machine
        self.settings = settings or WindowSettings()
        self.limits, self.solve_limits = _window_limits(limits, self.settings.margin)
        self.check_reach = check_reach
        self._bp = np.asarray(path.breakpoints(), dtype=float)
        self._bp_sorted = bool((self._bp[1:] >= self._bp[:-1]).all())  # (False with a NaN)
        if move_intervals is None:
            move_intervals = np.column_stack([self._bp[:-1], self._bp[1:]])
        iv = np.asarray(move_intervals, dtype=float).reshape(-1, 2)
        moving = iv[:, 1] > iv[:, 0]
        self._iv = iv[moving]
        # m/s: the largest path speed in each move (e.g. a hot end's flow), one per interval
        self._caps = None
        if move_speed_caps is not None:
            caps = np.asarray(move_speed_caps, dtype=float).reshape(-1)
            if len(caps) != len(iv):
                raise ValueError("move_speed_caps needs one value per move interval")
            # a cap no speed reaches is no cap (topp never exceeds SPEED_CAP): same grid, same timing
            caps = np.where(np.isfinite(caps) & (caps > 0) & (caps < SPEED_CAP), caps, np.inf)[moving]
            self._caps = caps if np.isfinite(caps).any() else None
        self._move_points = None  # (moves, min_points_per_move): the hints inside each move (_hints)
        self._ends: np.ndarray | None = None  # _cap_ends, once needed
        self._cut: bool | None = None  # whether _sub's kernel may cut the stretches (sorted tables)
        self.windows_solved = 0
        self.fallbacks = 0
        self.grid_points = 0
        self.offset = offset  # m: this path's start along a longer chain timed in parts (see Carry)
        # m: interior points where the timing must stop (sd = 0) inside one window, e.g. the joints
        # of a ConcatPath of short chains (each must be a breakpoint, so that it is a grid point)
        self.joints = np.zeros(0) if joints is None else np.asarray(joints, dtype=float)
        self.carry: Carry | None = None  # after pieces(): where an open last piece stopped

    # --- grid ----------------------------------------------------------------------------

    def _hints(self, s0: float, s1: float) -> np.ndarray:
        """Extra grid points (local s) in [s0, s1]: at least ``min_points_per_move`` inside each move
        (the joins and tight turns are make_grid's own)."""
        parts = [np.zeros(0)]
        m = self.settings.min_points_per_move
        if m > 0 and len(self._iv):
            lo = self._iv[:, 1].searchsorted(s0, "right")
            hi = self._iv[:, 0].searchsorted(s1, "left")
            if hi > lo:
                if self._move_points is None:  # every move's points, worked out once (row by row)
                    iv = self._iv
                    frac = np.arange(1, m + 1) / (m + 1)
                    self._move_points = iv[:, :1] + (iv[:, 1:] - iv[:, :1]) * frac[None, :]
                parts.append(self._move_points[lo:hi].ravel() - s0)
        if self._caps is not None:  # where the cap changes from one move to the next: a grid point
            iv, caps = self._iv, self._caps
            change = (caps[1:] != caps[:-1]).nonzero()[0]
            ends = iv[change, 1]
            parts.append(ends[(ends > s0) & (ends < s1)] - s0)
        hint = np.concatenate(parts)
        return hint[(hint > 0) & (hint < s1 - s0)]

    def _sub(self, s0: float, s1: float) -> SubPath:
        bp = self._bp
        if self._cut is None:  # (the kernel's binary searches are numpy's on sorted tables)
            iv = self._iv
            self._cut = self._bp_sorted and bool((iv[1:] >= iv[:-1]).all()) and bp.flags.c_contiguous \
                and iv.flags.c_contiguous and iv.dtype == np.float64
        if self._cut:
            lib = KERNEL.load()
            if lib is not None:
                sub = _FastSubPath.cut(lib, self, s0, s1)
                if sub is not None:
                    return sub
        return _FastSubPath(self.path, s0, s1, self._hints(s0, s1),
                            bp[bp.searchsorted(s0, "right"):bp.searchsorted(s1, "left")] - s0)

    def _cap_ends(self) -> np.ndarray:
        """Where the speed cap changes from one move to the next (m, the moves' ends; _hints)."""
        if self._ends is None:
            if self._caps is None:
                self._ends = np.zeros(0)
            else:
                change = (self._caps[1:] != self._caps[:-1]).nonzero()[0]
                self._ends = np.ascontiguousarray(self._iv[change, 1])
        return self._ends

    # --- solving -------------------------------------------------------------------------

    def _solve(self, s0: float, s1: float, sd_start: float, sd_end: float, limits: Limits,
               s_keep: float | None = None):
        sub = self._sub(s0, s1)
        n = max(2, int(math.ceil(sub.length / self.settings.spacing)) + 1)
        s = make_grid(sub, n)  # the grid topp_profile builds from the same arguments
        on_grid = None
        if self.check_reach:
            # The look-ahead beyond s_keep is checked when a later window keeps it (or below, if
            # topp fails there first).  On topp's own evaluation of the grid (which may hold
            # midpoints between rest points on top of s: those are not checked).
            reach = s if s_keep is None else s[s <= s_keep - s0]

            def on_grid(grid):
                if len(grid.s) == len(s):  # no midpoints added: the grid is s, and reach its start
                    at = slice(0, len(reach))
                else:
                    at = np.isin(grid.s, reach)
                assert_reachable(sub, self.machine, grid.s[at], grid.tip[at], grid.p[at])
        j = self.joints
        stops = j[(j > s0 + MIN_GAP) & (j < s1 - MIN_GAP)] - s0 if len(j) else j
        try:
            grid, x, info = topp_profile(sub, self.machine, limits, n, sd_start, sd_end,
                                         max_rounds=self.settings.max_rounds, rel_tol=self.settings.rel_tol,
                                         stops=stops, estimate_start=self.settings.estimate_start,
                                         xcap=None if self._caps is None else self._xcap(s0 + s), s=s,
                                         on_grid=on_grid)
        except InfeasibleError:
            if self.check_reach and s_keep is not None:
                assert_reachable(sub, self.machine, s)  # an unreachable point is the better message
            raise
        self.windows_solved += 1
        self.grid_points += grid.n
        return grid, np.sqrt(np.maximum(x, 0.0)), info

    def _xcap(self, s: np.ndarray) -> np.ndarray | None:
        """Upper bound on sd^2 at path positions s (m): the cap of every move touching s (a point on
        a move end gets the lower of the two); None without caps."""
        if self._caps is None:
            return None
        iv, caps = self._iv, self._caps
        i = clip(iv[:, 0].searchsorted(s, "right") - 1, 0, len(iv) - 1)
        cap = np.where((s >= iv[i, 0] - MIN_GAP) & (s <= iv[i, 1] + MIN_GAP), caps[i], np.inf)
        prev = clip(i - 1, 0, len(iv) - 1)
        cap = np.where(np.abs(s - iv[prev, 1]) <= MIN_GAP, np.minimum(cap, caps[prev]), cap)
        nxt = clip(i + 1, 0, len(iv) - 1)
        cap = np.where(np.abs(s - iv[nxt, 0]) <= MIN_GAP, np.minimum(cap, caps[nxt]), cap)
        return np.where(np.isfinite(cap), cap**2, np.inf)

    def _kept(self, s0: float, s_local: np.ndarray, sd: np.ndarray, k: int, t_start: float,
              info: dict, grid: PathGrid | None = None) -> Window:
        """The solved grid's first k intervals as a window, re-checked (at the grid points on the
        path and poses ``grid``, the solve's own evaluation of them, where given)."""
        s_local, sd = s_local[:k + 1], sd[:k + 1]
        if self._bp_sorted:
            sub = _KeptPath(self.path, s0, s0 + float(s_local[-1]), self._bp)
        else:
            sub = SubPath(self.path, s0, s0 + float(s_local[-1]))
        try:
            law = GridLaw(s_local, sd, "topp")
        except ValueError as exc:
            place = str(self.path.source(s0))
            raise TimingError(f"topp: no motion possible near {place} ({exc})", None, None, place) from None
        traj = Trajectory(sub, self.machine, law, method="topp-windows")
        n = max(2, self.settings.check_per_interval * (len(s_local) - 1))
        check = check_trajectory(traj, self.limits, n_samples=n, grid=grid)
        return Window(s0, s0 + float(s_local[-1]), s0 + s_local, sd, t_start, traj, check, dict(info), self.offset)

    def _window(self, s0: float, s_far: float, s_keep: float | None, sd_start: float, sd_end: float,
                t_start: float, **info) -> Window:
        """Solve [s0, s_far] from sd_start to sd_end and keep [s0, s_k] (all if s_keep is None),
        re-checked; s_k is the slowest grid point in the last KEEP_SLACK of the kept length
        before s_keep (a corner, where the next window's entry is least sensitive)."""
        limits = self.solve_limits
        for attempt in range(REPAIRS + 1):
            grid, sd, sinfo = self._solve(s0, s_far, sd_start, sd_end, limits, s_keep)
            s = grid.s
            if s_keep is None:
                k = len(s) - 1
            else:
                hi = min(max(int(s.searchsorted(s_keep - s0)), 1), len(s) - 2)  # (clip's order)
                lo = min(max(int(s.searchsorted((s_keep - s0) * (1 - KEEP_SLACK))), 1), hi)
                k = lo + int(np.argmin(sd[lo:hi + 1]))
            win = self._kept(s0, s, sd, k, t_start, {**sinfo, **info, "repairs": attempt}, grid)
            if win.check.ok:
                return win
            if attempt == REPAIRS:
                raise win.check.error("topp-windows", "window")
            limits = tightened(limits, win.check, TIGHTENING)
        raise AssertionError("unreachable")

    def span(self, a: float, b: float, carry: Carry | None = None,
              valid_end: float | None = None) -> Generator[Window, None, Carry | None]:
        """Rest-to-rest timing of ``[a, b]`` (m) as kept windows; times start at 0 at ``a``.

        Parts of a long chain: ``carry`` (returned by the previous part's last span) gives the
        entry speed and time at ``a`` and the previous part's last kept window, which is yielded
        first (re-solved to end slower if this part cannot accept its end speed).  With
        ``valid_end`` the span is open: this path's geometry is only the chain's up to
        ``valid_end``, so no window reaches beyond it; the timing stops before such a window and
        returns a :class:`Carry` for the next part (its last kept window is not yielded).
        """
        st = self.settings
        pending = carry.pending if carry is not None else None
        owner = carry.timing if carry is not None else self  # the WindowedTiming pending belongs to
        v, t = (carry.v, carry.t) if carry is not None else (0.0, 0.0)
        if b - a < MIN_LENGTH and valid_end is None:
            if pending is not None:
                yield pending
            return None
        s_a = a
        while True:
            s_far = min(s_a + st.window + st.lookahead, b)
            last = s_far >= b - MIN_LENGTH
            if valid_end is not None and (s_far > valid_end or last):
                if pending is None and carry is not None:
                    return carry  # no progress on this part: hand the same state on
                return Carry(owner, pending, s_a + self.offset, v, t)
            try:
                win = self._window(s_a, b if last else s_far, None if last else s_a + st.window, v, 0.0, t)
            except InfeasibleError:
                if pending is None or v == 0.0:
                    raise
                # The entry speed is not accepted under this window's linearisation: end the
                # previous kept part slower and retry from there.
                self.fallbacks += 1
                tries = pending.info.get("fallback", 0)
                v = v * FALLBACK_SPEEDS[tries] if tries < len(FALLBACK_SPEEDS) else 0.0
                pending = owner._window(pending.s0, pending.s1, None, float(pending.sd[0]), v, pending.t_start,
                                        fallback=tries + 1)
                t = pending.t_start + pending.duration
                continue
            if pending is not None:
                yield pending
            pending, owner = win, self
            if last:
                break
            s_a, v, t = win.s1, float(win.sd[-1]), win.t_start + win.duration
        yield pending
        return None

    def spans(self, stops: np.ndarray | None = None, start: float = 0.0, carry: Carry | None = None,
               valid_end: float | None = None) -> Generator[tuple[int, Window], None, Carry | None]:
        """The path from ``start``, rest to rest between ``stops`` (e.g. cusps, m): (span index,
        window).  ``carry`` and ``valid_end`` (a long chain timed in parts) apply to the first and
        the last span, as in :meth:`span`; the open last span's :class:`Carry` is returned and
        kept in ``carry``."""
        stops = np.asarray(stops if stops is not None else [], float)
        if valid_end is not None:
            stops = stops[stops < valid_end]  # beyond it this path is not the chain's
        cuts = unique(np.concatenate([[start], stops, [self.path.length]]))
        cuts = cuts[(cuts >= start) & (cuts <= self.path.length)]
        if len(cuts) < 2:
            cuts = np.array([start, max(start, self.path.length)])
        result = None
        n = len(cuts) - 1
        for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            gen = self.span(float(a), float(b), carry if i == 0 else None, valid_end if i == n - 1 else None)
            while True:
                try:
                    win = next(gen)
                except StopIteration as stop:
                    result = stop.value
                    break
                yield i, win
        self.carry = result
        return result

    # Old names ("piece" now means a stretch of one move written with one F; see the naming note
    # in speedopt.timing), kept until speedopt.retime calls span() and spans().


_LIMITS: dict = {}  # (limits, margin) -> _window_limits' pair (Limits are frozen: shared)


def _window_limits(limits: Limits, margin: float) -> tuple[Limits, Limits]:
    """(limits without jerk, those solved with: each limit times ``margin``) of a WindowedTiming,
    made once per limits and margin (a timing is made per chain)."""
    key = (limits, margin)
    known = _LIMITS.get(key)
    if known is None:
        checked = replace(limits, jerk=None)  # topp does not model jerk
        solved = replace(checked, **{k: v * margin for k, v in checked.as_dict().items()
                                     if v is not None and k != "jerk"})
        if len(_LIMITS) > 64:
            _LIMITS.clear()
        known = _LIMITS[key] = (checked, solved)
    return known


@dataclass
class Carry:
    """Where the timing of one part of a long chain stopped: the next part starts there.

    ``s`` is the position along the chain (m, including the part's ``offset``), ``v`` the speed
    (m/s) and ``t`` the time (s since the span start) there; ``pending`` is the last kept window
    of ``timing`` (the previous part), not yet handed out, so that it can still be re-solved to end
    slower if the next part cannot accept ``v``.  The speed is carried across: no stop at the cut.
    """

    timing: WindowedTiming
    pending: Window | None
    s: float
    v: float
    t: float


class _FastSubPath(SubPath):
    """A SubPath whose breakpoints were cut from the parent's once (no O(parent) work per window).

    Grid hints closer than MIN_GAP to a breakpoint or to each other are dropped: a near-empty
    grid interval would turn rounding of sd into a huge sdd.
    """

    def __init__(self, parent: ToolPath, s0: float, s1: float, hint: np.ndarray, local_bp: np.ndarray):
        super().__init__(parent, s0, s1, hint)
        bp = np.concatenate([[0.0], local_bp, [self.length]])
        h = unique(hint[(hint > 0) & (hint < self.length)])
        if len(h):
            j = clip(bp.searchsorted(h), 1, len(bp) - 1)
            near = np.minimum(np.abs(h - bp[j - 1]), np.abs(bp[j] - h))
            h = h[near > MIN_GAP]
            if len(h) > 1:
                keep = np.empty(len(h), dtype=bool)
                keep[0] = True
                np.greater(h[1:] - h[:-1], MIN_GAP, out=keep[1:])
                h = h[keep]
        self._points = unique(np.concatenate([bp, h]))
        self._joins = bp

    @classmethod
    def cut(cls, lib, timing: WindowedTiming, s0: float, s1: float) -> _FastSubPath | None:
        """The stretch ``[s0, s1]`` of ``timing``'s path with the hints of
        :meth:`WindowedTiming._hints`, its breakpoints and joins cut by the kernel
        (``window_points``: the same values); None where numpy must (``timing``'s breakpoints
        and move intervals sorted, as the caller checked)."""
        sub = cls.__new__(cls)
        SubPath.__init__(sub, timing.path, s0, s1)
        bp, iv, ends = timing._bp, timing._iv, timing._cap_ends()
        per = timing.settings.min_points_per_move
        nbp, nce = len(bp), len(ends)
        room = (nbp + 2) * max(per, 1) + nce + 8
        address = data_address
        for _ in range(2):
            # joins (nbp + 2), points (nbp + 2 + room), scratch (room), the two counts
            at_counts = 2 * (nbp + 2) + 2 * room
            work = np.empty(at_counts + 2)
            a = address(work)
            status = lib.window_points(nbp, address(bp) if nbp else a, s0, s1, sub.length, len(iv),
                                       address(iv) if len(iv) else a, per, nce, address(ends) if nce else a,
                                       MIN_GAP, room, a, a + 8 * (nbp + 2), a + 8 * (at_counts - room),
                                       a + 8 * at_counts)
            counts = work[at_counts:].view(np.int64)
            if status != -2:
                break
            room = int(counts[0])
        if status < 0:
            return None
        nj, npoints = int(counts[0]), int(counts[1])
        sub._joins = work[:nj].copy()
        sub._points = work[nbp + 2:nbp + 2 + npoints].copy()
        return sub

    def breakpoints(self) -> np.ndarray:
        return self._points

    def joins(self) -> np.ndarray:
        return self._joins


class _KeptPath(SubPath):
    """A window's kept SubPath whose breakpoints are cut from the parent's once, by two binary
    searches (``parent_bp``: the parent's breakpoints, sorted): the values SubPath.breakpoints
    gives, without asking the parent again."""

    def __init__(self, parent: ToolPath, s0: float, s1: float, parent_bp: np.ndarray):
        super().__init__(parent, s0, s1)
        self._parent_bp = parent_bp
        self._points: np.ndarray | None = None

    def breakpoints(self) -> np.ndarray:
        if self._points is None:
            bp = self._parent_bp
            inside = bp[bp.searchsorted(self.s0, "right"):bp.searchsorted(self.s1, "left")] - self.s0
            self._points = unique(np.concatenate([[0.0], inside, [self.length]]))
        return self._points
