"""The filter config of a ROS node: a profile's defaults ← a YAML file ← overrides.

Both nodes take the same three parameters: ``profile`` ("rosbag": a real robot, the defaults
``lineslam run`` uses for bags; "sim": lineslam's simulated world), ``config`` (a lineslam YAML
file, optional) and ``overrides`` (a dict of config sections merged on top).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lineslam.config import Config
from lineslam.configure import layered_config
from lineslam.errors import LineslamError

PROFILES = ("rosbag", "sim")


def node_config(profile: str, path: str = "", overrides: Any = None) -> Config:
    """The config a node runs the filter with (see the module docstring)."""
    profile = profile or "rosbag"
    if profile not in PROFILES:
        raise LineslamError(f"profile must be 'rosbag' or 'sim', got {profile!r}")
    overrides = overrides or {}
    if not isinstance(overrides, dict):
        raise LineslamError(f"overrides must be a dict of config sections, got {overrides!r}")
    # keep_source=False: a node reads ROS topics, not a file source.
    return layered_config(profile, Path(path) if path else None, dict(overrides), keep_source=False)
