"""The heading check of the motion input (frontend/heading_check.py): the scans' line vote, and
on a simulated sequence one injected gross heading failure of ICP flagged and widened (or
replaced by the odometry's heading), while a normal sequence — and a step where the odometry,
not ICP, is off — is left bit for bit as it was."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import lineslam.frontend.icp as icp_module
from lineslam.config import MotionConfig
from lineslam.frontend.heading_check import (
    HeadingCheckParams,
    doubted_increment,
    doubts_heading,
    line_turn,
)
from lineslam.frontend.icp import IcpParams
from lineslam.frontend.line_extraction import LineExtractionParams
from lineslam.geometry import between, compose, wrap_angle
from lineslam.records import LineObservations, ScanRecord
from lineslam.sim import SimConfig, default_world
from lineslam.sim.robot import NoiseStreams, Sensors
from lineslam.slam.motion import IcpMotion

CHECK = HeadingCheckParams(disagreement_sigma=3.0)


def _lines(phis: list[float], lengths: list[float]) -> LineObservations:
    """Segments at normal angles ``phis`` (ρ 2 m), each ``length`` long along its line."""
    lines, ends = [], []
    for phi, length in zip(phis, lengths, strict=True):
        n = np.array([math.cos(phi), math.sin(phi)])
        t = np.array([-n[1], n[0]])
        lines.append([2.0, phi])
        ends.append([2.0 * n - 0.5 * length * t, 2.0 * n + 0.5 * length * t])
    k = len(phis)
    return LineObservations(
        0.0, np.array(lines), np.tile(np.eye(2) * 1e-4, (k, 1, 1)), np.array(ends)
    )


def test_the_line_vote_finds_the_turn_through_the_mod_pi_flip() -> None:
    turn = math.radians(7.0)
    before = [0.3, 0.3 + math.pi / 2, -2.0]
    # The third wall's φ crosses ±π after the turn: its ρ ≥ 0 form flips by π.
    after = [float(wrap_angle(p - turn)) for p in before[:2]] + [
        float(wrap_angle(-2.0 - turn + math.pi))
    ]
    got = line_turn(
        _lines(before, [3.0, 2.0, 1.5]), _lines(after, [3.0, 2.0, 1.5]), (0.0, 0.02), CHECK
    )
    assert got is not None
    assert abs(got - turn) < math.radians(0.05)
    # Short segments do not vote; outside the window there is no vote.
    assert line_turn(_lines(before, [0.5] * 3), _lines(after, [0.5] * 3), (0.0, 0.0), CHECK) is None
    far = HeadingCheckParams(disagreement_sigma=3.0, line_window_deg=2.0)
    assert line_turn(_lines(before, [3.0] * 3), _lines(after, [3.0] * 3), (0.0, 0.0), far) is None


def test_the_longer_walls_outvote_a_stray_segment() -> None:
    turn = math.radians(-4.0)
    before = [0.0, math.pi / 2, 1.0]
    after = [-turn, math.pi / 2 - turn, 1.0 - turn + math.radians(6.0)]  # a stray 6° off
    got = line_turn(
        _lines(before, [4.0, 4.0, 1.0]), _lines(after, [4.0, 4.0, 1.0]), (turn, 0.0), CHECK
    )
    assert got is not None and abs(got - turn) < math.radians(0.1)


def test_doubt_needs_the_odometry_gap_and_the_lines_on_its_side() -> None:
    q = np.diag([1e-4, 1e-4, math.radians(0.5) ** 2])
    q_odom = np.diag([1e-4, 1e-4, math.radians(1.0) ** 2])
    u_odom = np.array([0.3, 0.0, math.radians(10.0)])
    u = np.array([0.3, 0.0, math.radians(20.0)])  # 10° off: ~9σ of the two together
    assert doubts_heading(u, q, u_odom, q_odom, math.radians(10.5), CHECK)
    assert not doubts_heading(u, q, u_odom, q_odom, math.radians(19.0), CHECK)  # lines: ICP
    assert not doubts_heading(u, q, u_odom, q_odom, None, CHECK)  # lines silent
    silent = HeadingCheckParams(disagreement_sigma=3.0, when_lines_silent=True)
    assert doubts_heading(u, q, u_odom, q_odom, None, silent)
    close = np.array([0.3, 0.0, math.radians(12.0)])  # 2° off: within 3σ
    assert not doubts_heading(close, q, u_odom, q_odom, math.radians(10.0), CHECK)
    assert not doubts_heading(u, q, u_odom, q_odom, math.radians(10.5), HeadingCheckParams())
    u_w, q_w = doubted_increment(u, q, u_odom, q_odom, CHECK)
    np.testing.assert_array_equal(u_w, u)
    assert q_w[2, 2] == pytest.approx(q[2, 2] + math.radians(10.0) ** 2)
    np.testing.assert_array_equal(q_w[:2, :2], q[:2, :2])
    odo = HeadingCheckParams(disagreement_sigma=3.0, action="odometry")
    u_o, q_o = doubted_increment(u, q, u_odom, q_odom, odo)
    assert u_o[2] == u_odom[2] and q_o[2, 2] == q_odom[2, 2]
    np.testing.assert_array_equal(u_o[:2], u[:2])


def _scans(n: int) -> tuple[list[np.ndarray], list[ScanRecord]]:
    """A simulated drive through the default room: poses and their scans."""
    world = default_world()
    sensors = Sensors(world, SimConfig(range_sigma_m=0.01, seed=4), NoiseStreams.from_seed(4))
    pose = np.array([1.0, 0.0, 0.1])
    poses, scans = [], []
    for k in range(n):
        poses.append(pose)
        scans.append(sensors.scan(sensors.cast(pose), float(k)))
        pose = compose(pose, np.array([0.25, 0.0, math.radians(4.0 if k % 3 else -3.0)]))
    return poses, scans


def _run(
    check: HeadingCheckParams,
    fail_at: int | None,
    odometry_off_at: int | None = None,
    monkeypatch: pytest.MonkeyPatch | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], IcpMotion]:
    """The motion input over the drive, odometry exact (but ``odometry_off_at``, turned 10°);
    with ``fail_at`` every ICP run of that step returns its result turned 10° further."""
    motion = MotionConfig(model="icp", icp=IcpParams(local_map_m=5.0), heading_check=check)
    matcher = IcpMotion(motion, LineExtractionParams())
    poses, scans = _scans(12)
    calls = {"step": 0}
    if monkeypatch is not None:
        real = icp_module.icp

        def failing(*args, **kwargs):  # type: ignore[no-untyped-def]
            result = real(*args, **kwargs)
            if calls["step"] == fail_at and result.ok:
                delta = result.delta.copy()
                delta[2] += math.radians(10.0)
                result = replace(result, delta=delta)
            return result

        monkeypatch.setattr(icp_module, "icp", failing)
    matcher.keep_reference(scans[0])
    us, qs, truth = [], [], []
    for k in range(1, len(scans)):
        calls["step"] = k
        u_odom = between(poses[k - 1], poses[k])
        if k == odometry_off_at:
            u_odom = u_odom + np.array([0.0, 0.0, math.radians(10.0)])
        u, q, source = matcher.increment(scans[k], u_odom, motion.covariance(u_odom), True)
        assert source == "icp"
        us.append(u)
        qs.append(q)
        truth.append(between(poses[k - 1], poses[k]))
    return us, qs, truth, matcher


def test_an_injected_heading_failure_is_flagged_and_widened(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    plain_u, plain_q, truth, plain = _run(HeadingCheckParams(), fail_at=6, monkeypatch=monkeypatch)
    u, q, _, checked = _run(CHECK, fail_at=6, monkeypatch=monkeypatch)
    assert plain.heading_doubted == 0 and checked.heading_doubted == 1
    k = 5  # increment of step 6
    error = float(wrap_angle(u[k][2] - truth[k][2]))
    assert abs(error) > math.radians(8.0)
    assert error**2 / plain_q[k][2, 2] > 9.0  # the match's own σθ calls it a > 3σ error
    assert error**2 / q[k][2, 2] < 1.0  # the widened σθ covers it
    for j in range(len(u)):
        np.testing.assert_array_equal(u[j], plain_u[j])
        if j != k:
            np.testing.assert_array_equal(q[j], plain_q[j])
    odo = HeadingCheckParams(disagreement_sigma=3.0, action="odometry")
    u_o, _, _, _ = _run(odo, fail_at=6, monkeypatch=monkeypatch)
    assert abs(float(wrap_angle(u_o[k][2] - truth[k][2]))) < math.radians(0.5)


def test_a_normal_sequence_and_an_odometry_error_are_left_alone() -> None:
    plain_u, plain_q, truth, _ = _run(HeadingCheckParams(), fail_at=None)
    u, q, _, checked = _run(CHECK, fail_at=None)
    assert checked.heading_doubted == 0
    for j in range(len(u)):
        np.testing.assert_array_equal(u[j], plain_u[j])
        np.testing.assert_array_equal(q[j], plain_q[j])
        assert abs(float(wrap_angle(u[j][2] - truth[j][2]))) < math.radians(1.0)
    # The odometry 10° off at one step, ICP right: the lines side with ICP, nothing is doubted.
    u_off, q_off, _, off = _run(CHECK, fail_at=None, odometry_off_at=6)
    _, plain_off_q, _, _ = _run(HeadingCheckParams(), fail_at=None, odometry_off_at=6)
    assert off.heading_doubted == 0
    assert abs(float(wrap_angle(u_off[5][2] - truth[5][2]))) < math.radians(1.0)
    for j in range(len(u_off)):
        np.testing.assert_array_equal(q_off[j], plain_off_q[j])
