"""Compatibility re-exports: the filter now lives in :mod:`lineslam.slam` (one file per step).

``from lineslam.pipeline import run, Slam`` keeps working for library users; new code imports
from ``lineslam.slam.step`` (Slam, run, resolve_frontend) and ``lineslam.slam.telemetry``
(StepOutput, MapSnapshot, Result).
"""

from lineslam.jobs.runner import resolve_frontend, run
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import AssociationCounts, MapSnapshot, Result, StepOutput

__all__ = [
    "AssociationCounts",
    "MapSnapshot",
    "Result",
    "Slam",
    "StepOutput",
    "resolve_frontend",
    "run",
]
