"""Simulator glue. Importing a submodule loads that simulator."""
