"""Repair: the pure planner (paper, section 3.3); executors live at the edge."""

from .planner import Action, RepairPlan, Step, plan_repair, restart_set

__all__ = ["Action", "RepairPlan", "Step", "plan_repair", "restart_set"]
