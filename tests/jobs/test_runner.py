"""jobs/runner.py: the library's run() knows the source's kind (issue 12, item 8)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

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


def test_ctrl_c_waits_for_the_record_being_processed(monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT that arrives in the middle of a filter step stops the run after that step,
    not inside it: the state stays whole and the steps so far make a Result."""
    from lineslam.config import Config
    from lineslam.sim.source import SimulatedSource
    from lineslam.slam.step import Slam

    process = Slam.process
    done: list[object] = []

    def interrupted_half_way(self: Slam, record: object) -> None:
        if len(done) == 50:
            os.kill(os.getpid(), signal.SIGINT)  # Python runs its handler right here
        process(self, record)  # type: ignore[arg-type]
        done.append(record)

    monkeypatch.setattr(Slam, "process", interrupted_half_way)
    base = Config()
    config = base.model_copy(update={"sim": base.sim.model_copy(update={"max_steps": 40})})
    result = run(SimulatedSource(config.sim), config)
    assert result.interrupted
    assert len(done) == 51  # the record being processed was finished
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
