"""Demonstrations: generation with ManiSkill3's motion planner, conversion, training windows."""
