"""What a printer's firmware makes of G-code: its planner reimplemented, and a replay of its motion.

* :mod:`.klipper`: Klipper's toolhead look-ahead (junction deviation, trapezoids, minimum cruise
  ratio) over the moves of a file, with ``M204`` / ``SET_VELOCITY_LIMIT`` honoured per move;
* :mod:`.replay`: the planned motion sampled densely and loaded with the exact inverse dynamics
  (time, peak drive force and power, time above each limit, corner velocity jumps).
"""

from .klipper import KlipperSettings, MoveTable, Plan, moves_from_items, plan
from .replay import ReplayReport, replay_items, replay_lines, replay_plan

__all__ = ["KlipperSettings", "MoveTable", "Plan", "ReplayReport", "moves_from_items", "plan", "replay_items",
           "replay_lines", "replay_plan"]
