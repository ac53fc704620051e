"""Occupancy head. The module lands next; the config is importable from here."""

from occvla.models.occupancy_head_config import OccLossMask, OccupancyHeadConfig

__all__ = ["OccLossMask", "OccupancyHeadConfig"]
