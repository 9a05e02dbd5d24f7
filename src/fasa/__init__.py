"""FASA: Feedback-Aware Sampling Adaptation for diffusion and flow-matching robot policies.

``import fasa`` is light (numpy only). The torch-backed samplers live in
:mod:`fasa.sampling`, the reference policy in :mod:`fasa.policies`, the simulator glue
in :mod:`fasa.envs`; each loads its heavy dependencies only when imported.
"""

from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController, replay
from fasa.feedback import Feedback, ProprioNormalizer
from fasa.runtime import ActionResult, Encoding, FASAPolicy, FASARuntime

__version__ = "0.1.0"

__all__ = [
    "ActionResult",
    "Decision",
    "Encoding",
    "FASAConfig",
    "FASAController",
    "FASAPolicy",
    "FASARuntime",
    "Feedback",
    "ProprioNormalizer",
    "replay",
]
