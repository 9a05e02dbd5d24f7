"""The `fasa serve` and `fasa loadtest` commands, each in its own module (:mod:`fasa.serve.serve_command`,
:mod:`fasa.serve.loadtest_command`; heavy imports happen when they run), importable from here as before."""

from __future__ import annotations

from fasa.serve.client import api_key_or_env
from fasa.serve.loadtest_command import DEFAULT_RECORDING, SERVE_OPTIONS, LoadtestArgs, loadtest
from fasa.serve.serve_command import ServeArgs, exposure_warning, file_handles_for, read_api_key, serve

__all__ = [
    "DEFAULT_RECORDING",
    "SERVE_OPTIONS",
    "LoadtestArgs",
    "ServeArgs",
    "api_key_or_env",
    "exposure_warning",
    "file_handles_for",
    "loadtest",
    "read_api_key",
    "serve",
]
