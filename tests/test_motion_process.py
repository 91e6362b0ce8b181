"""The motion input in a second process (jobs/motion_process.py): the same run, bit for bit;
a worker's error as the one-process run's; no process left behind."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lineslam.configure import build_config
from lineslam.errors import SourceError
from lineslam.jobs.motion_process import MotionWorkerError, motion_process_wanted
from lineslam.jobs.runner import run_source
from lineslam.slam.motion import IcpMotion
from lineslam.slam.telemetry import Result
from tests.conftest import REPO_ROOT, dataset

INTEL = "intel-lab/intel-raw.clf"
RADISH = "radish/csail-drift.clf"
LONG_LOG = "radish/infinite-corridor-drift.clf"
ARRAYS = ("stamps", "poses", "covariances", "odometry_poses", "n_features", "nees", "nis")


def _run(path: Path | None, mode: str, **sets: Any) -> Result:
    config, kind = build_config(None, path, dict(sets))
    return run_source(path, kind, config, motion_process=mode)  # type: ignore[arg-type]


def _assert_same(a: Result, b: Result) -> None:
    assert a.steps == b.steps > 0
    for name in ARRAYS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), name
    assert repr(a.map) == repr(b.map)
    assert a.associations == b.associations


@pytest.mark.parametrize(
    ("log", "sets"),
    [
        (INTEL, {"source.max_scans": 400}),
        (RADISH, {"source.max_scans": 300}),
        (INTEL, {"source.max_scans": 120, "motion.model": "scan_to_map"}),
    ],
)
def test_second_process_gives_the_same_run(data_dir: Path, log: str, sets: dict) -> None:
    path = dataset(data_dir, log)
    one = _run(path, "off", **sets)
    two = _run(path, "on", **sets)
    _assert_same(one, two)
    assert multiprocessing.active_children() == []


def test_second_process_gives_the_same_simulated_run() -> None:
    one = _run(None, "off", **{"sim.laps": 0.3, "motion.model": "icp", "sim.scans": True})
    two = _run(None, "on", **{"sim.laps": 0.3, "motion.model": "icp", "sim.scans": True})
    _assert_same(one, two)


def test_truncated_log_gives_the_same_run(data_dir: Path, tmp_path: Path) -> None:
    """The same steps, and the cut-off record is reported once (by the filter's reader)."""
    lines = dataset(data_dir, INTEL).read_bytes().splitlines(keepends=True)[:900]
    cut = tmp_path / "cut.clf"
    cut.write_bytes(b"".join(lines) + lines[-1][: len(lines[-1]) // 2])  # a record cut off
    _assert_same(_run(cut, "off"), _run(cut, "on"))
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT / "src"))
    done = subprocess.run(
        [sys.executable, "-m", "lineslam.cli", "run", str(cut), "--out", str(tmp_path / "o"),
         "--quiet", "--no-plots", "--motion-process", "on"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (done.stdout + done.stderr).count("cut short") == 1


def _fail_at(call: int, action: Any) -> Any:
    original = IcpMotion.increment
    seen = [0]

    def increment(self: IcpMotion, *args: Any) -> Any:
        seen[0] += 1
        if seen[0] == call:
            action()
        return original(self, *args)

    return increment


def test_worker_error_is_the_one_process_error(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker computes ICP; its error stops the run as the filter's own would."""
    path = dataset(data_dir, INTEL)

    def bad() -> None:
        raise SourceError(f"{path}: scan 40: ranges are not finite")

    errors = []
    for mode in ("off", "on"):
        monkeypatch.setattr(IcpMotion, "increment", _fail_at(40, bad))  # fork: seen in both
        with pytest.raises(SourceError) as caught:
            _run(path, mode, **{"source.max_scans": 100})
        errors.append(str(caught.value))
        monkeypatch.undo()
    assert errors[0] == errors[1] and "scan 40" in errors[1]
    assert multiprocessing.active_children() == []


def test_dead_worker_is_a_clean_error(data_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = dataset(data_dir, INTEL)
    monkeypatch.setattr(IcpMotion, "increment", _fail_at(30, lambda: os._exit(3)))
    with pytest.raises(MotionWorkerError) as caught:
        _run(path, "on", **{"source.max_scans": 100})
    message = str(caught.value)
    assert "exit code 3" in message and "--motion-process off" in message
    assert "\n" not in message
    assert multiprocessing.active_children() == []


def test_interrupted_run_keeps_its_steps_and_stops_the_worker(data_dir: Path) -> None:
    from lineslam.jobs.runner import run_source_tracked

    path = dataset(data_dir, INTEL)
    config, kind = build_config(None, path, {"source.max_scans": 300})
    results = []
    for mode in ("off", "on"):

        def stop(step: Any) -> None:
            if step.index == 120:
                raise KeyboardInterrupt

        result, _ = run_source_tracked(path, kind, config, on_step=stop, motion_process=mode)
        assert result.interrupted
        results.append(result)
    _assert_same(*results)
    assert results[1].steps == 121
    assert multiprocessing.active_children() == []


def test_auto_wants_a_scan_matcher_and_scans() -> None:
    config, _ = build_config(None, None, {"motion.model": "icp"})
    odometry, _ = build_config(None, None, {"motion.model": "odometry"})
    two_cpus = len(os.sched_getaffinity(0)) > 1
    assert motion_process_wanted("auto", config, "scan") is two_cpus
    assert not motion_process_wanted("auto", odometry, "scan")
    assert not motion_process_wanted("auto", config, "lines")
    assert motion_process_wanted("on", odometry, "lines")
    assert not motion_process_wanted("off", config, "scan")
    with pytest.raises(ValueError, match="auto, on or off"):
        motion_process_wanted("yes", config, "scan")


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _run_with_worker(
    data_dir: Path, out: Path, group: bool = False
) -> tuple[subprocess.Popen[bytes], list[int]]:
    """``lineslam run`` on the long log with the motion input in a second process, once that
    process exists: (the run, its worker pids)."""
    log = dataset(data_dir, LONG_LOG)
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT / "src"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "lineslam.cli", "run", str(log), "--out", str(out), "--quiet",
         "--no-plots", "--motion-process", "on"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=group,
    )  # fmt: skip
    workers: list[int] = []
    deadline = time.monotonic() + 60
    while not workers and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        workers = _children(proc.pid)
    assert workers, "the worker process never started"
    return proc, workers


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.parametrize(
    ("group", "sig", "code"), [(False, signal.SIGTERM, 143), (True, signal.SIGINT, 130)]
)
def test_stopped_run_keeps_its_steps_and_leaves_no_worker(
    data_dir: Path, tmp_path: Path, group: bool, sig: int, code: int
) -> None:
    """SIGTERM to the filter's process (timeout, systemd), or Ctrl-C to the whole process group
    (a terminal): the run's results are written and the worker is gone."""
    out = tmp_path / "X"
    proc, workers = _run_with_worker(data_dir, out, group)
    time.sleep(3.0)
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err.decode()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["steps"] > 0
    time.sleep(0.5)
    assert [pid for pid in workers if _alive(pid)] == []


@pytest.mark.parametrize(
    ("gate", "disorder", "check"),
    [(None, False, False), (1.0, False, False), (None, True, False), (None, False, True)],
)
def test_motion_computed_ahead_replaces_the_filters_own(
    data_dir: Path, gate: float | None, disorder: bool, check: bool
) -> None:
    """In one process: MotionOnly's calls, fed to a filter, give its run and its ICP outcome
    counts (used, fallbacks by reason, reseeds, doubted headings) exactly. A tight odometry
    gate makes fallbacks; ``disorder`` repeats scans (same instant: no motion call) and
    replays old ones (out of order: skipped); ``check``: a heading check tight enough to doubt
    some matches."""
    from lineslam.jobs.runner import slam_for
    from lineslam.slam.motion_ahead import MotionOnly
    from lineslam.sources import open_source

    path = dataset(data_dir, INTEL)
    sets: dict[str, Any] = {"source.max_scans": 250}
    if gate is not None:
        sets["motion.icp.odometry_gate"] = gate
    if check:
        sets["motion.heading_check.disagreement_sigma"] = 1.0
        sets["motion.heading_check.when_lines_silent"] = True
    config, kind = build_config(None, path, sets)
    with open_source(path, config.source) as source:
        records = list(source)
    if disorder:
        from lineslam.records import ScanRecord

        scans = [i for i, r in enumerate(records) if isinstance(r, ScanRecord)]
        for k, i in enumerate(reversed(scans[5::20])):
            records.insert(i + 1, records[i] if k % 2 else records[scans[0]])
    shadow = MotionOnly(config, "scan")
    for record in records:
        shadow.process(record)
    shadow.flush()
    calls = shadow.take()
    slams = [slam_for(config, kind), slam_for(config, kind)]
    slams[1].motion.ahead = iter(calls)
    for slam in slams:
        for record in records:
            slam.process(record)
        slam.flush()
    _assert_same(slams[0].result(), slams[1].result())
    assert slams[0].icp_counts == slams[1].icp_counts
    assert sum(slams[0].icp_counts.values()) == 249  # repeated and old scans: no call
    assert len(slams[0].icp_counts) > (1 if gate else 0)
    assert slams[0].motion.icp.reseeded == slams[1].motion.icp.reseeded
    doubted = [slam.motion.icp.heading_doubted for slam in slams]
    assert doubted[0] == doubted[1] == shadow.motion.icp.heading_doubted
    assert (doubted[0] > 0) == check
    assert next(slams[1].motion.ahead, None) is None  # every call was taken, in order


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_killed_filter_leaves_no_worker_behind(data_dir: Path, tmp_path: Path) -> None:
    """SIGKILL runs no cleanup: the worker ends on its own (the pipe to the filter breaks)."""
    proc, workers = _run_with_worker(data_dir, tmp_path / "X")
    time.sleep(2.0)
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert [pid for pid in workers if _alive(pid)] == []
