"""``lineslam ros2``: the lab's launch on ROS 2, as one command (no ``launch`` package needed).

Starts, as child processes of this one, what ``ekf_slam.launch.py`` starts on a full ROS 2
install: the SLAM node; with a bag (``--bag`` or ``--dataset1|2|3``) the bag player at
``--rate`` (``--pause`` to start paused); with ``--simulator`` the simulated world and the
keyboard teleop; with ``--rviz`` rviz2 when it is installed. Every child is stopped by its PID
when this command ends (Ctrl-C, SIGTERM, or a required child exiting).

Datasets, as in the ROS 1 launch: dataset1 = Intel Research Lab (real, with a reference, a bag
converted from the CARMEN log into the cache folder on first use), dataset2 = Mines ParisTech
exp1.bag (real), dataset3 = the simulated world exported as a bag (the default).

The laser's pose is handed to the node as a parameter (read from the bag's tf by lineslam's
bag reader, or the simulator's mount), since the ROS 2 wheels have no tf2.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from lineslam.errors import LineslamError, SourceError
from lineslam.ros2 import PACKAGE_DIR

PYTHON = sys.executable


@dataclass(frozen=True)
class LaunchOptions:
    """The lab's arguments (and a few of ours)."""

    bag: Path | None = None
    rate: float = 1.0
    pause: bool = False
    simulator: bool = False
    dataset: int = 3  # 1, 2 or 3 (ignored with bag or simulator)
    rviz: bool = False
    config: Path | None = None
    data_dir: Path | None = None
    cache_dir: Path | None = None
    exit_when_done: bool = False  # stop once a played bag has been processed
    autodrive: bool = False
    teleop: bool = True
    play_delay: float = 1.0
    node_args: tuple[str, ...] = field(default_factory=tuple)  # more `-p name:=value`


def dataset_bag(number: int, data_dir: Path, cache_dir: Path) -> Path:
    """The bag of lab dataset ``number``, converted or exported into ``cache_dir`` if needed."""
    from lineslam.config import load_config
    from lineslam.jobs.export import export_bag

    if number == 2:
        bag = data_dir / "mines" / "exp1.bag"
        if not bag.is_file():
            raise SourceError(f"{bag}: not found (set --data or LINESLAM_DATA)")
        return bag
    if number == 1:
        bag = cache_dir / "intel.bag"
        if not bag.is_file():
            clf = data_dir / "intel-lab" / "intel-raw.clf"
            if not clf.is_file():
                raise SourceError(f"{clf}: not found (set --data or LINESLAM_DATA)")
            export_bag(clf, "carmen", load_config(), bag)
        return bag
    if number == 3:
        bag = cache_dir / "sim.bag"
        if not bag.is_file():
            export_bag(None, "sim", load_config(), bag)
        return bag
    raise LineslamError(f"no lab dataset {number} (1, 2 or 3)")


def _param(name: str, value: object) -> list[str]:
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, (list, tuple)):
        text = "[" + ", ".join(repr(float(v)) for v in value) + "]"
    else:
        text = str(value)
    return ["-p", f"{name}:={text}"]


@dataclass
class Child:
    name: str
    popen: subprocess.Popen[bytes]
    required: bool


class Launch:
    """The children of one ``lineslam ros2`` and their lifecycle."""

    def __init__(self, options: LaunchOptions) -> None:
        self.options = options
        self.children: list[Child] = []
        self.commands: list[tuple[str, list[str], bool]] = self._plan()

    def _plan(self) -> list[tuple[str, list[str], bool]]:
        o = self.options
        from lineslam.jobs.export import default_cache_dir, default_data_dir

        data = o.data_dir or default_data_dir()
        cache = o.cache_dir or default_cache_dir()
        bag = None if o.simulator else (o.bag or dataset_bag(o.dataset, data, cache))
        profile = "sim" if o.simulator or (o.bag is None and o.dataset == 3) else "rosbag"
        node = ["-m", "lineslam.ros2.node", "--ros-args", *_param("profile", profile)]
        if o.config is not None:
            node += _param("config", o.config)
        if o.exit_when_done and bag is not None:
            node += _param("exit_after_idle", 3.0)
        commands: list[tuple[str, list[str], bool]] = []
        if bag is not None:
            from lineslam.ros2.player import bag_laser_pose

            node += _param("laser_pose", list(bag_laser_pose(bag))) + _param("use_sim_time", True)
            player = ["-m", "lineslam.ros2.player", str(bag), "--rate", f"{o.rate:g}"]
            player += ["--delay", f"{o.play_delay:g}"] + (["--pause"] if o.pause else [])
            commands.append(("lineslam", [*node, *o.node_args], True))
            commands.append(("player", player, False))
        else:
            from lineslam.config import load_config

            sim = load_config(o.config).sim
            node += _param("laser_pose", list(sim.laser_pose))
            commands.append(("lineslam", [*node, *o.node_args], True))
            simulator = ["-m", "lineslam.ros2.sim_node", "--ros-args"]
            simulator += _param("autodrive", o.autodrive)
            if o.config is not None:
                simulator += _param("config", o.config)
            commands.append(("simulator", simulator, True))
            if o.teleop:
                commands.append(("teleop", ["-m", "lineslam.ros2.teleop"], False))
        if o.rviz:
            rviz = shutil.which("rviz2")
            if rviz is None:
                sys.stderr.write("lineslam ros2: rviz2 not found (a ROS 2 install has it)\n")
            else:
                config = str(PACKAGE_DIR / "rviz" / "lineslam.rviz")
                commands.append(("rviz2", [rviz, "-d", config], False))
        return commands

    def start(self) -> None:
        for name, args, required in self.commands:
            argv = args if os.path.isabs(args[0]) else [PYTHON, *args]
            popen = subprocess.Popen(argv)  # same terminal: the teleop and player read keys
            self.children.append(Child(name, popen, required))

    def wait(self) -> int:
        """Until a required child exits (its code) or Ctrl-C/SIGTERM (0)."""
        while True:
            for child in self.children:
                code = child.popen.poll()
                if code is not None and child.required:
                    return int(code)
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop every child by its PID: SIGINT, then SIGTERM, then SIGKILL."""
        for sig, timeout in ((signal.SIGINT, 5.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
            alive = [c for c in self.children if c.popen.poll() is None]
            if not alive:
                return
            for child in alive:
                with contextlib.suppress(ProcessLookupError):
                    child.popen.send_signal(sig)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and any(c.popen.poll() is None for c in alive):
                time.sleep(0.05)


def launch(options: LaunchOptions) -> int:
    """Run the launch until it ends; the exit code of the SLAM node (or simulator)."""
    import importlib.util

    from lineslam.errors import DependencyError
    from lineslam.ros2 import ROS2_HINT

    if importlib.util.find_spec("rclpy") is None:
        raise DependencyError(f"rclpy not found in {PYTHON}: {ROS2_HINT}")
    run = Launch(options)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        run.start()
        return run.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        run.stop()
        signal.signal(signal.SIGTERM, previous)
