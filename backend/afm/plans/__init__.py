"""Experiment procedures as data (plans) and the supervisor that executes them."""

from afm.plans.plan import Plan, PlanError, load_plan, parse_plan, preset_plans

__all__ = ["Plan", "PlanError", "load_plan", "parse_plan", "preset_plans"]
