"""`fasa calibrate`: how few denoising steps a policy can take, measured on recorded observations.

No simulator: the recorded episodes (the demonstrations `fasa data` makes, or any episodes
recorded in the same format) are replayed request by request as a rollout would see them
(a request every ``act_horizon`` steps, the last ``obs_horizon`` observations stacked, the
first one repeated at the start). At each request the policy encodes once, samples the
reference chunk at its K steps, and every candidate schedule samples its own chunk from the
same encoding and the same noise seed (``request_seed``, as in `fasa eval`). A candidate's
deviation is the mean absolute difference of its executed actions from the reference's.

A deviation means little alone, so it is compared with the policy's own sampling spread:
``noise_spread`` is the mean absolute difference between two K-step chunks of the same
observation drawn with different noise. A schedule whose deviation is well below it moves
the actions less than a fresh noise draw at K steps would. The candidate with the fewest mean
steps whose mean deviation is at most ``tolerance`` x noise_spread is the fast end of a range.

Held against the simulator's static curves (results/calibrate/validation.json, python -m
lab.calibration_check), that fast end loses success, and no open-loop criterion is both
safe and within 2x of the simulator's answer on the held-out policies. So ``recommended`` is the
range's safe end: the fewest static N such that it and every slower static candidate have the
upper 95 % end of their mean deviation at most ``SAFE_TOLERANCE`` x noise_spread (the tolerance
that was never faster than the simulator on the fit split). `fasa tune` measures the answer.

What this does not measure: task success. The observations are the recorder's (often a
motion planner's), not the policy's own closed-loop states, and the recordings carry no
contact forces, so adaptive candidates run force-free here. `fasa eval` in the simulator is
the check of a recommendation.

One file per job: :mod:`~fasa.eval.calibrate.command` (the arguments and the command),
:mod:`~fasa.eval.calibrate.measure` (replaying the recorded episodes, measuring the deviations),
:mod:`~fasa.eval.calibrate.recommend` (each candidate's row, the range and the recommendation) and
:mod:`~fasa.eval.calibrate.report` (the plot and the table). Every name the single module had is
importable from here.
"""

from __future__ import annotations

# a name aliased to itself is outside __all__ but was the single module's, and code still reaches it here
from fasa.eval.calibrate.command import (
    CALIBRATION_FILE,
    DEFAULT_ADAPTIVE,
    PLOT_FILE,
    CalibrateArgs,
    calibrate,
    check_candidates,
    default_candidates,
)
from fasa.eval.calibrate.command import DEFAULT_DEMOS_ROOT as DEFAULT_DEMOS_ROOT
from fasa.eval.calibrate.command import DEVIATION_NOTE as DEVIATION_NOTE
from fasa.eval.calibrate.command import EVAL_SEEDS_START as EVAL_SEEDS_START
from fasa.eval.calibrate.command import FORCE_NOTE as FORCE_NOTE
from fasa.eval.calibrate.command import RECOMMENDATION_NOTE as RECOMMENDATION_NOTE
from fasa.eval.calibrate.command import SPREAD_NOTE as SPREAD_NOTE
from fasa.eval.calibrate.measure import Measurement, RecordedEpisode, load_recorded, measure, request_observations
from fasa.eval.calibrate.measure import Trace as Trace
from fasa.eval.calibrate.measure import executed_actions as executed_actions
from fasa.eval.calibrate.recommend import BOOTSTRAP_RESAMPLES as BOOTSTRAP_RESAMPLES
from fasa.eval.calibrate.recommend import SAFE_TOLERANCE as SAFE_TOLERANCE
from fasa.eval.calibrate.recommend import candidate_table, recommend, safe_end
from fasa.eval.calibrate.report import format_table, plot_calibration

__all__ = [
    "CALIBRATION_FILE",
    "DEFAULT_ADAPTIVE",
    "PLOT_FILE",
    "CalibrateArgs",
    "Measurement",
    "RecordedEpisode",
    "calibrate",
    "candidate_table",
    "check_candidates",
    "default_candidates",
    "format_table",
    "load_recorded",
    "measure",
    "plot_calibration",
    "recommend",
    "request_observations",
    "safe_end",
]
