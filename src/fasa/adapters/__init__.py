"""Adapters that put FASA into other projects' policies without changing their interface.

:mod:`fasa.adapters.lerobot` wraps LeRobot's DiffusionPolicy and its flow-matching policies (SmolVLA,
pi0, pi0.5). Importing an adapter is light; the other project loads when a wrapper is built.
"""
