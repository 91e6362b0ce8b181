"""Export sources as ROS 1 bags (`lineslam export-bag`), e.g. for the launch file's datasets.

The simulated world is exported with raw scans and its ground truth on /lineslam/truth, so a
bag played into the ROS node behaves like a recorded robot ("dataset3" of the lab).
"""

from __future__ import annotations

import os
from pathlib import Path

from lineslam.config import Config
from lineslam.files import prepare_folder
from lineslam.sources import open_source
from lineslam.sources.rosbag import write_bag

TRUTH_TOPIC = "/lineslam/truth"


def default_cache_dir() -> Path:
    """Where lineslam writes converted bags: $LINESLAM_CACHE, else ~/.cache/lineslam."""
    return Path(os.environ.get("LINESLAM_CACHE", Path.home() / ".cache" / "lineslam"))


def default_data_dir() -> Path:
    """The shared real data: $LINESLAM_DATA, else ../shared/data next to the working folder."""
    return Path(os.environ.get("LINESLAM_DATA", Path.cwd().parent / "shared" / "data"))


def export_bag(source_path: Path | None, kind: str, config: Config, out: Path) -> Path:
    """Write one source as a ROS 1 bag; the simulated world gets scans and ground truth."""
    prepare_folder(Path(out).parent)
    sim = config.sim
    if kind == "sim" and not sim.scans:
        sim = sim.model_copy(update={"scans": True})
    with open_source(source_path, config.source, sim) as source:
        return write_bag(out, source, truth_topic=TRUTH_TOPIC if kind == "sim" else None)


def export_lab_datasets(cache: Path, data: Path, config: Config) -> list[Path]:
    """dataset1 = Intel (real, with a reference) and dataset3 = the simulated world."""
    from lineslam.errors import SourceError

    intel = data / "intel-lab" / "intel-raw.clf"
    if not intel.is_file():
        raise SourceError(f"{intel}: not found (set --data or LINESLAM_DATA)")
    prepare_folder(cache)
    return [
        export_bag(intel, "carmen", config, cache / "intel.bag"),
        export_bag(None, "sim", config, cache / "sim.bag"),
    ]
