"""Planning head. The module lands next; the config is importable from here."""

from occvla.models.planning_head_config import PlanningHeadConfig

__all__ = ["PlanningHeadConfig"]
