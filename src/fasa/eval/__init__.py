"""Evaluation in the simulator: paired episodes, summaries and reports.

``rollout`` runs one episode; ``runner`` spreads episodes over worker processes; ``results`` owns a run folder's
files; ``summary`` turns episodes into numbers (with :mod:`fasa.stats`); ``report`` into tables and plots;
``evaluate`` is `fasa eval`, ``tune`` `fasa tune`, ``calibrate`` `fasa calibrate`. The modes it runs are
:mod:`fasa.modes`, which the server shares.
"""
