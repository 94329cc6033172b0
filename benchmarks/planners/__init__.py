"""Baseline planners for the benchmarks: what users would run instead of speedopt."""

from .firmware import FirmwareLaw, FirmwarePlan, FirmwareSettings, MoveList, firmware_law, plan

__all__ = ["FirmwareLaw", "FirmwarePlan", "FirmwareSettings", "MoveList", "firmware_law", "plan"]
