"""Per-source-kind defaults that differ from the simulator's: they sit under the user's config.

The filter's default odometry noise (0.025 m, 2° per step) is the simulated world's. Real logs
step at the scan rate with very different distances per step, so their noise grows with the
distance and rotation travelled instead (issue: "noise scaled by distance and rotation").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

_REAL_ODOMETRY: dict[str, Any] = {
    "motion": {
        "sigma_xy_m": 0.005,
        "sigma_theta_deg": 0.2,
        "xy_per_m": 0.05,
        "theta_per_rad_deg": 5.0,
        "theta_per_m_deg": 1.0,
    },
}

RECOMMENDED: dict[str, dict[str, Any]] = {
    "sim": {},
    "carmen": _REAL_ODOMETRY,
    "rosbag": _REAL_ODOMETRY,
    "mrclam": _REAL_ODOMETRY,
    "victoria": {},
}


def recommended_config(kind: str, path: Path | None = None) -> dict[str, Any]:
    """The config overrides recommended for a source kind (a deep copy, safe to modify)."""
    import copy

    base = copy.deepcopy(RECOMMENDED.get(kind, {}))
    if kind != "auto":
        base.setdefault("source", {})["kind"] = kind
    return base
