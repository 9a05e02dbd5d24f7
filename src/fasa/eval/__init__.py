"""Evaluation in the simulator: named modes, paired episodes, summaries and reports.

``modes`` is the one registry of evaluation modes; ``rollout`` runs one episode; ``runner``
spreads episodes over worker processes; ``results`` owns a run folder's files; ``summary``
and ``stats`` turn episodes into numbers; ``report`` into tables and plots; ``evaluate``
is `fasa eval`.
"""
