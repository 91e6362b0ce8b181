"""The lab's main scenario in a real rviz (Debian's), under Xvfb: the scan shows against the map.

``roslaunch lineslam_ros ekf_slam.launch dataset2:=true dataset3:=false frequency:=2.0`` with
rviz on: a bag plays with use_sim_time, and rviz's LaserScan display must be able to transform
the scans into ``map`` (it needs map→odom no older than the scan; the node republishes its
latest map→odom at the current time, see OutputPublisher.republish_tf). Checked on a
screenshot of the X screen (``xwd -root`` → ImageMagick → PNG): the scan is drawn in a colour
nothing else in lineslam.rviz uses (magenta), and its pixels are counted, next to those of the
map's segments and the estimated path.

Needs a display stack (Xvfb, xwd, ImageMagick) and rviz; skips without, unless
LINESLAM_REQUIRE_DISPLAY=1 (CI installs them with ``.ci/install-ros.sh --rviz``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import dataset
from tests.ros_harness import (
    RosSession,
    ros,  # noqa: F401  (pytest fixture)
    wait_until,
)

pytestmark = pytest.mark.ros

POSE = "/lineslam/pose"
TOOLS = ("Xvfb", "xwd", "rviz")


def _convert() -> str | None:
    """ImageMagick's convert (Debian's; a bare `convert` earlier on PATH may be something else)."""
    for path in ("/usr/bin/convert", shutil.which("magick"), shutil.which("convert")):
        if path and os.access(path, os.X_OK):
            return path
    return None


def require_display() -> str:
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    convert = _convert()
    if convert is None:
        missing.append("convert (imagemagick)")
    if missing:
        message = f"no display stack: missing {', '.join(missing)} (bash .ci/install-ros.sh --rviz)"
        if os.environ.get("LINESLAM_REQUIRE_DISPLAY") == "1":
            pytest.fail(f"LINESLAM_REQUIRE_DISPLAY=1 but {message}")
        pytest.skip(message)
    assert convert is not None
    return convert


def free_display() -> int:
    for number in range(90 + os.getpid() % 50, 400):
        if (
            not Path(f"/tmp/.X11-unix/X{number}").exists()
            and not Path(f"/tmp/.X{number}-lock").exists()
        ):
            return number
    raise RuntimeError("no free X display number")


def screenshot(display: int, convert: str, out: Path) -> np.ndarray:
    """The X screen as an (h, w, 3) array, also written to ``out`` (PNG)."""
    from PIL import Image

    raw = out.with_suffix(".xwd")
    with raw.open("wb") as handle:
        subprocess.run(
            ["xwd", "-root", "-silent", "-display", f":{display}"], stdout=handle, check=True
        )
    subprocess.run([convert, f"xwd:{raw}", str(out)], check=True, timeout=60)
    return np.asarray(Image.open(out).convert("RGB")).astype(int)


def colour_counts(image: np.ndarray) -> dict[str, int]:
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return {
        "scan": int(((r > 200) & (g < 90) & (b > 200)).sum()),  # 255; 0; 255 in lineslam.rviz
        "path": int(((r < 80) & (g > 100) & (b > 200)).sum()),  # the estimated path, cyan-blue
        "segments": int(((r < 90) & (g > 150) & (b < 110)).sum()),  # map lines, green
    }


def test_rviz_shows_the_scan_against_the_map_with_a_bag_playing(
    ros: RosSession,  # noqa: F811
    data_dir: Path,
) -> None:
    convert = require_display()
    dataset(data_dir, "mines/exp1.bag")
    display = free_display()
    xvfb = ros.start(
        "xvfb", ["Xvfb", f":{display}", "-screen", "0", "1280x960x24", "-nolisten", "tcp"]
    )
    wait_until(
        lambda: Path(f"/tmp/.X11-unix/X{display}").exists() or not xvfb.running(),
        30.0,
        what="Xvfb",
    )
    assert xvfb.running(), xvfb.tail()
    env = {"DISPLAY": f":{display}", "LIBGL_ALWAYS_SOFTWARE": "1", "LINESLAM_DATA": str(data_dir)}
    probe = ros.probe({POSE: "geometry_msgs/PoseWithCovarianceStamped"})
    launch = ros.launch(
        ["rviz:=true", "dataset2:=true", "dataset3:=false", "frequency:=2.0"], env=env
    )
    probe.wait_for(POSE, count=40, timeout=180)
    assert launch.running(), launch.tail(40)
    assert "/rviz" in ros.nodes()

    shot = ros.workdir / "rviz.png"
    counts: dict[str, int] = {}
    shots = 0
    while shots < 6:  # rviz draws at its own pace on a software renderer
        time.sleep(2.0)
        counts = colour_counts(screenshot(display, convert, shot))
        shots += 1
        if counts["scan"] >= 100 and counts["segments"] >= 20 and counts["path"] >= 50:
            break
    print(f"rviz screenshot {shot}: {counts} pixels (screenshot {shots})")
    assert counts["scan"] >= 100, f"no scan in rviz ({counts}); see {shot}"
    assert counts["segments"] >= 20 and counts["path"] >= 50, f"no map or path ({counts})"
