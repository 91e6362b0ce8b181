"""The motion input of a run, computed apart from the filter.

Predict's input (odometry, ICP against the local map: slam/motion.py) depends on the records
alone, never on the filter's state. ``MotionOnly`` is the filter with everything but the
motion input left out: it takes the same records through the same event order as Slam
(inherited: odometry brackets, out-of-order and same-instant records, flush), and makes
the same motion calls, which it keeps as AheadMotion items. A run fed those items
(``MotionInput.ahead``) gives the filter the values it would have computed itself.
jobs/motion_process.py runs this in a second process, ahead of the filter.

Kept in step with Slam._filter_step's motion branch (first step: start; a later instant:
increment; the same instant: nothing). Should the motion input ever read the filter's state
(a seed from the estimate, say), computing it ahead is wrong and must be switched off.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

from lineslam.slam.motion import AheadMotion
from lineslam.slam.step import Slam

if TYPE_CHECKING:
    from lineslam.config import Config
    from lineslam.features.base import FloatArray
    from lineslam.records import ScanRecord
    from lineslam.slam.step import _Event


def _counted(before: Counter[str], after: Counter[str], name: str) -> list[tuple[str, str]]:
    return [(name, key) for key, n in after.items() for _ in range(n - before.get(key, 0))]


class MotionOnly(Slam):
    """Slam's record handling and motion calls, without the filter (see the module doc)."""

    def __init__(self, config: Config, frontend: str) -> None:
        super().__init__(config, frontend=frontend, history=False)
        #: The motion calls made so far and not yet taken (``take``).
        self.calls: list[AheadMotion] = []
        self._started = False

    def take(self) -> list[AheadMotion]:
        calls, self.calls = self.calls, []
        return calls

    def _extract(self, scan: ScanRecord) -> None:  # type: ignore[override]
        return None  # no lines: the filter extracts them

    def _filter_step(self, event: _Event, odom: FloatArray | None) -> None:
        motion = self.motion
        icp_before, s2m_before = Counter(motion.icp.counts), Counter(motion.scan_to_map.counts)
        reseeded, doubted = motion.icp.reseeded, motion.icp.heading_doubted
        stamp = None if event.scan is None else event.scan.stamp
        if not self._started:  # Slam: the state is None until the first step
            self._started = True
            motion.start(event.scan)
            item = AheadMotion("start", stamp, None, None, "odometry", (), 0)
        elif event.stamp > self._last_stamp:
            u, q, source = motion.increment(odom, event.scan)
            counted = _counted(icp_before, motion.icp.counts, "icp")
            counted += _counted(s2m_before, motion.scan_to_map.counts, "scan_to_map")
            item = AheadMotion(
                "increment",
                stamp,
                u,
                q,
                source,
                tuple(counted),
                motion.icp.reseeded - reseeded,
                motion.icp.heading_doubted - doubted,
            )
        else:  # another record of the same instant: Slam calls no motion
            item = None
        motion.stepped(odom)
        self._last_stamp = event.stamp
        self._step += 1
        if item is not None:
            self.calls.append(item)
