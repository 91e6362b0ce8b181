"""jobs/runner.py: the library's run() knows the source's kind (issue 12, item 8)."""

from __future__ import annotations

from pathlib import Path

from lineslam.config import load_config
from lineslam.jobs.runner import run
from lineslam.sources import SourceOptions, open_source
from tests.conftest import dataset

INTEL = "intel-lab/intel-raw.clf"


def test_run_on_an_opened_log_uses_its_kind_and_its_defaults(data_dir: Path) -> None:
    """`run(open_source(intel_clf))` used to assume the simulator and give 0 features."""
    with open_source(dataset(data_dir, INTEL), SourceOptions(max_scans=30)) as source:
        assert source.kind == "carmen"
        result = run(source)
    assert len(result.map) > 0
    assert result.config.motion.model == "icp"  # the recommended real-log motion input
    assert result.config.map.min_observations == 3


def test_run_with_a_config_still_takes_the_front_end_from_the_source(data_dir: Path) -> None:
    config = load_config(None, {"source": {"max_scans": 30}})
    with open_source(dataset(data_dir, INTEL), config.source) as source:
        result = run(source, config)
    assert len(result.map) > 0
    assert result.config.motion.model == "odometry"  # the given config is used as is
