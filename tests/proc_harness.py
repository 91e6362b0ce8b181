"""Processes a test owns, for the ROS 1 and ROS 2 harnesses alike (imports neither rospy nor rclpy).

Every process is started in its own process group, its output to a log file in the test's
folder, and stopped by its PID (SIGINT, then SIGTERM, then SIGKILL) when the test ends, pass or
fail; descendants that left the group are tracked by PID and start time. A *probe* process
writes one JSON line per received message; ``Probe`` reads that file while the probe runs.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TypeVar

PYTHON = sys.executable


def missing_modules(modules: Sequence[str]) -> list[str]:
    """The modules of ``modules`` that this interpreter cannot import (empty when all are)."""
    missing = []
    for module in modules:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(module)
    return missing


def require(missing: Sequence[str], what: str, hint: str, strict_var: str) -> None:
    """Skip the calling test when ``missing`` is not empty; fail instead when ``strict_var=1``."""
    import pytest

    if not missing:
        return
    message = f"{what}, missing: {', '.join(missing)} ({hint})"
    if os.environ.get(strict_var) == "1":
        pytest.fail(f"{strict_var}=1 but {message}")
    pytest.skip(message)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on the loopback interface right now (the kernel picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def wait_until(
    condition: Callable[[], bool], timeout: float, interval: float = 0.1, what: str = ""
) -> None:
    """Poll ``condition`` until it holds; raise TimeoutError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        if condition():
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what or condition}")
        time.sleep(interval)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _process_table() -> dict[int, tuple[int, int]]:
    """{pid: (parent pid, start time in clock ticks)} of every process, from /proc."""
    table: dict[int, tuple[int, int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) "
        if fields[0] in ("Z", "X"):  # exited, waiting to be reaped: nothing left to stop
            continue
        table[int(entry.name)] = (int(fields[1]), int(fields[19]))
    return table


def descendants(pid: int) -> dict[int, int]:
    """{pid: start time} of every process below ``pid`` (children, grandchildren, ...)."""
    table = _process_table()
    found: dict[int, int] = {}
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        for child, (ppid, started) in table.items():
            if ppid == parent and child not in found:
                found[child] = started
                frontier.append(child)
    return found


def same_process_alive(pid: int, started: int) -> bool:
    """Whether ``pid`` still runs *and* is the process seen before (not a reused PID)."""
    entry = _process_table().get(pid)
    return entry is not None and entry[1] == started


def stop_process(
    proc: subprocess.Popen[bytes],
    timeouts: tuple[float, float, float] = (10.0, 5.0, 5.0),
) -> int | None:
    """Stop ``proc`` and everything it started, by PID; return its exit code.

    SIGINT first (what Ctrl-C sends: roscore, roslaunch and ros2 launch then shut their
    children down cleanly), then SIGTERM, then SIGKILL, each followed by a wait, sent to the
    process group that ``spawn`` created with ``start_new_session`` (its id is the process's
    PID). roslaunch puts each node in a session of its own, outside that group, so the PIDs of
    all descendants are noted before the first signal, and any that outlive their parent are
    stopped the same way, each by its PID (checked against its start time, so a reused PID is
    left alone).
    """
    pgid = proc.pid
    below = descendants(proc.pid)
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts, strict=True):
        if proc.poll() is not None and not _group_alive(pgid):
            break
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.poll() is not None and not _group_alive(pgid):
                break
            time.sleep(0.05)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=1.0)
    below.update(
        {pid: started for pid, started in descendants(proc.pid).items() if pid not in below}
    )
    for sig, timeout in zip((signal.SIGTERM, signal.SIGKILL), timeouts[1:], strict=True):
        alive = [pid for pid, started in below.items() if same_process_alive(pid, started)]
        if not alive:
            break
        for pid in alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(
            same_process_alive(pid, below[pid]) for pid in alive
        ):
            time.sleep(0.05)
    return proc.returncode


@dataclass
class OwnedProcess:
    """A process the test started: its Popen, its name and the file its output goes to."""

    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        """Everything the process wrote so far (stdout and stderr together)."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; raise TimeoutError with its output tail."""
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired as err:
            raise TimeoutError(
                f"{self.name} still running after {timeout:.0f} s:\n{self.tail()}"
            ) from err


def spawn(
    workdir: Path, name: str, argv: Sequence[str], env: dict[str, str], cwd: Path | None = None
) -> OwnedProcess:
    """Start ``argv`` in its own process group; output to ``workdir/<name>[-N].log``.

    stdin is /dev/null (as in CI, no TTY).
    """
    log_path = workdir / f"{name}.log"
    index = 1
    while log_path.exists():
        index += 1
        log_path = workdir / f"{name}-{index}.log"
    with log_path.open("wb") as log:
        popen = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=str(cwd or workdir),
            start_new_session=True,
        )
    return OwnedProcess(name=name, argv=list(argv), popen=popen, log_path=log_path)


@dataclass
class ProcessSession:
    """The processes one test started in ``workdir``; ``stop_all`` stops them, newest first.

    Subclasses give the environment every process starts with (``base_env``).
    """

    workdir: Path
    processes: list[OwnedProcess] = field(default_factory=list)

    def base_env(self) -> dict[str, str]:
        return dict(os.environ)

    def open(self) -> None:
        """What must run before the test's processes (a ROS master, say); nothing by default."""

    def start(
        self,
        name: str,
        argv: Sequence[str],
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
    ) -> OwnedProcess:
        """Start ``argv`` in its own process group with the session's environment (+ ``env``)."""
        full_env = self.base_env()
        if env:
            full_env.update(env)
        process = spawn(self.workdir, name, argv, full_env, cwd=cwd)
        self.processes.append(process)
        return process

    def python(
        self, name: str, args: Sequence[str], env: dict[str, str] | None = None
    ) -> OwnedProcess:
        """Start the Python running the tests with ``args``."""
        return self.start(name, [PYTHON, *args], env=env)

    def start_probe(
        self, script: Path, topics: dict[str, str], name: str, full: bool, timeout: float
    ) -> Probe:
        """Run ``script probe --out FILE [--full] topic=type ...``; wait until it subscribed."""
        out = self.workdir / f"{name}.jsonl"
        spec = [f"{topic}={kind}" for topic, kind in topics.items()]
        flags = ["--full"] if full else []
        proc = self.python(name, [str(script), "probe", "--out", str(out), *flags, *spec])
        probe = Probe(process=proc, path=out)
        wait_until(
            lambda: probe.ready() or not proc.running(), timeout, what=f"probe {name} to subscribe"
        )
        if not proc.running():
            raise RuntimeError(f"probe {name} died:\n{proc.tail()}")
        return probe

    def stop(self, process: OwnedProcess) -> int | None:
        """Stop one process started by this session (and its process group)."""
        code = stop_process(process.popen)
        if process in self.processes:
            self.processes.remove(process)
        return code

    def stop_all(self) -> None:
        """Stop every process this session started, newest first."""
        while self.processes:
            self.stop(self.processes[-1])


@dataclass
class Probe:
    """The reading side of a probe process: the messages it has written so far.

    Reads the JSON-lines file incrementally (only what was appended since the last look), so
    polling it often stays cheap while a bag plays.
    """

    process: OwnedProcess
    path: Path
    _rows: list[dict[str, Any]] = field(default_factory=list)
    _offset: int = 0

    def ready(self) -> bool:
        return any(row.get("event") == "ready" for row in self.rows())

    def rows(self) -> list[dict[str, Any]]:
        """Every row written so far (messages and events)."""
        try:
            with self.path.open("rb") as handle:
                handle.seek(self._offset)
                chunk = handle.read()
        except FileNotFoundError:
            return self._rows
        end = chunk.rfind(b"\n")
        if end >= 0:  # a line without its newline is still being written: leave it
            for line in chunk[: end + 1].splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    self._rows.append(json.loads(line))
            self._offset += end + 1
        return self._rows

    def messages(self, topic: str) -> list[dict[str, Any]]:
        """Summaries of the messages received on ``topic``, oldest first."""
        return [row for row in self.rows() if row.get("topic") == topic]

    def count(self, topic: str) -> int:
        return len(self.messages(topic))

    def last(self, topic: str) -> dict[str, Any] | None:
        rows = self.messages(topic)
        return rows[-1] if rows else None

    def wait_for(self, topic: str, count: int = 1, timeout: float = 60.0) -> list[dict[str, Any]]:
        """Wait until ``count`` messages arrived on ``topic``; return them all."""
        wait_until(
            lambda: self.count(topic) >= count,
            timeout,
            what=f"{count} message(s) on {topic} (got {self.count(topic)})",
        )
        return self.messages(topic)


def yaw(q: Any) -> float:
    """The heading of quaternion ``q`` (x, y, z, w attributes), radians."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


S = TypeVar("S", bound=ProcessSession)


@contextlib.contextmanager
def session_scope(session: S) -> Iterator[S]:
    """``session`` opened in its folder (made here); every process it started is stopped on exit."""
    session.workdir.mkdir(parents=True, exist_ok=True)
    try:
        session.open()
        yield session
    finally:
        session.stop_all()


def session_fixture(name: str, require: Callable[[], None], make: Callable[[Path], S]) -> Any:
    """A pytest fixture ``name``: a session in ``tmp_path/name`` (``require`` skips or fails)."""
    import pytest

    def fixture(tmp_path: Path) -> Iterator[S]:
        require()
        with session_scope(make(tmp_path / name)) as session:
            yield session

    return pytest.fixture(name=name)(fixture)


# The probe process's side (it runs with rospy or rclpy, which the caller imports)


def probe_topics(
    specs: Sequence[str], out: IO[str], summarize: Callable[[str, Any], dict[str, Any]]
) -> Iterator[tuple[str, Any, Callable[[Any], None]]]:
    """For each ``topic=package/Type``: (topic, message class, callback writing one JSON row).

    Each row is the topic, the wall time it arrived and ``summarize(kind, msg)``.
    """
    for spec in specs:
        topic, kind = spec.split("=", 1)
        package, name = kind.split("/", 1)
        msg_class = getattr(importlib.import_module(f"{package}.msg"), name)
        yield topic, msg_class, _row_writer(out, topic, kind, summarize)


def _row_writer(
    out: IO[str], topic: str, kind: str, summarize: Callable[[str, Any], dict[str, Any]]
) -> Callable[[Any], None]:
    # A callback of exactly one parameter: rclpy passes message info to two-parameter ones.
    def callback(msg: Any) -> None:
        row = {"topic": topic, "received": time.time(), **summarize(kind, msg)}
        out.write(json.dumps(row) + "\n")

    return callback


def probe_ready(out: IO[str]) -> None:
    """Tell the test (``Probe.ready``) that every subscription is in place."""
    out.write(json.dumps({"event": "ready", "received": time.time()}) + "\n")
