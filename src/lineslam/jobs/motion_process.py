"""The motion input of an offline run in a second process, ahead of the filter.

The filter step and the motion input (ICP against the local map) each take about half of an
offline run, and the motion input depends on the records alone (slam/motion_ahead.py). So a
worker process reads the log itself, computes every motion call, and sends them in small
batches through a pipe; the filter (this process) takes them in order
(``MotionInput.ahead``). The results are the same values, bit for bit.

- Reading the log twice costs the worker ≈ 0.2 s on Intel, but nothing here: only the
  (u, Q, source) of each step cross the pipe (≈ 200 bytes each, pickled in batches).
- Errors: the worker sends its exception in the stream at the step where it happened; the
  filter raises it when it reaches that step, so the run fails where and as a one-process
  run would. A reader error comes from the filter's own reader first (the same records).
- Stopping: the worker ignores SIGINT (Ctrl-C reaches the whole process group; the filter
  stops it), dies on SIGTERM, and is stopped by ``MotionWorker.stop`` (terminate, then
  kill) whenever the run ends; it dies with a broken pipe if the filter's process is killed.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from lineslam.errors import LineslamError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator
    from contextlib import AbstractContextManager
    from multiprocessing.connection import Connection

    from lineslam.config import Config
    from lineslam.records import Record
    from lineslam.slam.motion import AheadMotion

MotionProcess = Literal["auto", "on", "off"]

#: Motion calls per message (≈ 1.5 kB): few enough that the filter's first wait is short
#: (8 ICP steps, ≈ 15 ms on Intel); the pipe costs ≈ 2.4 µs a call on the filter's side.
BATCH = 8


class MotionWorkerError(LineslamError):
    """The motion worker process ended without its results (killed, or crashed)."""


def motion_process_wanted(choice: str, config: Config, frontend: str) -> bool:
    """Whether to compute the motion input in a second process: "on", "off", or "auto" —
    on when a scan matcher runs (else the motion input costs nothing), the lines come from
    scans, and this process may use two CPUs."""
    if choice == "off":
        return False
    if choice == "on":
        return True
    if choice != "auto":
        raise ValueError(f"motion_process must be auto, on or off, got {choice!r}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return config.motion.model in ("icp", "scan_to_map") and frontend == "scan" and (cpus or 1) > 1


@dataclass
class _Failure:
    error: BaseException


_DONE = "done"


def _work(
    conn: Connection,
    unused: Connection,
    open_records: Callable[[], AbstractContextManager[Iterable[Record]]],
    config: Config,
    frontend: str,
) -> None:
    """The worker: every motion call of the records, in batches, then "done" (or a _Failure)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    unused.close()  # the filter's end: a dead filter then breaks this pipe
    # The filter's own reader reports the same records (a line cut short, a skipped record):
    # said once, not twice.
    logging.disable(logging.CRITICAL)
    warnings.simplefilter("ignore")
    from lineslam.slam.motion_ahead import MotionOnly

    shadow = MotionOnly(config, frontend)
    try:
        with open_records() as records:
            for record in records:
                shadow.process(record)
                if len(shadow.calls) >= BATCH:
                    conn.send(shadow.take())
            shadow.flush()
        conn.send(shadow.take())
        conn.send(_DONE)
    except (BrokenPipeError, ConnectionResetError):
        pass  # the filter is gone
    except BaseException as err:  # handed to the filter, raised there
        conn.send(shadow.take())
        conn.send(_picklable(err))
    finally:
        conn.close()


def _picklable(err: BaseException) -> _Failure:
    import pickle

    try:
        pickle.loads(pickle.dumps(err))
    except Exception:  # one that does not survive the pipe
        return _Failure(MotionWorkerError(f"motion worker: {type(err).__name__}: {err}"))
    return _Failure(err)


class MotionWorker:
    """A started worker process and the motion calls it sends (``calls``)."""

    def __init__(
        self,
        open_records: Callable[[], AbstractContextManager[Iterable[Record]]],
        config: Config,
        frontend: str,
    ) -> None:
        # fork: the worker starts at once, with everything imported (spawn would re-import
        # numpy and lineslam first, ≈ 0.5 s the filter would wait).
        methods = multiprocessing.get_all_start_methods()
        ctx: Any = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
        receive, send = ctx.Pipe(duplex=False)
        self._conn = receive
        self.process: Any = ctx.Process(
            target=_work,
            args=(send, receive, open_records, config, frontend),
            name="lineslam-motion",
            daemon=True,
        )
        self.process.start()
        send.close()  # the worker's end: its exit then ends recv() with EOFError

    def calls(self) -> Iterator[AheadMotion]:
        """The motion calls in order; raises the worker's error where it happened."""
        while True:
            try:
                message = self._conn.recv()
            except EOFError:
                self.process.join(1.0)
                raise MotionWorkerError(
                    f"the motion worker process (pid {self.process.pid}) ended without its "
                    f"results (exit code {self.process.exitcode}); run with "
                    "--motion-process off to compute the motion input in this process"
                ) from None
            if isinstance(message, _Failure):
                raise message.error
            if message == _DONE:
                return
            yield from message

    def stop(self) -> None:
        """End the worker (finished or not) and wait for it: no process is left behind."""
        self._conn.close()
        process = self.process
        process.join(0.2)  # a finished worker is exiting; an unfinished one is stopped
        if process.is_alive():
            process.terminate()
            process.join(2.0)
        if process.is_alive():
            process.kill()
            process.join()
        process.close()
