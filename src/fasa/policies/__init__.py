"""Policies FASA can drive. Each implements :class:`fasa.runtime.FASAPolicy`."""
