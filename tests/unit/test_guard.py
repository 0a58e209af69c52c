"""Safety guard: rejection, clamping (exact limits, property-tested), trip latch and the seal."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hw.commands import require_approved
from hw.errors import NotApprovedError
from hw.interfaces import ServoCommand
from hw.types import ArmLimits, ArmState, GripperCommand, GripperState, RobotMode, SafetyMode, Waypoint
from vista_rt.config import SafetyConfig
from vista_rt.safety.guard import SafetyGuard

REPO = Path(__file__).resolve().parents[2]
CFG = SafetyConfig()
LO = np.array(CFG.workspace.min)
HI = np.array(CFG.workspace.max)
V_MAX = CFG.max_tcp_speed
A_MAX = CFG.max_tcp_accel
W_MAX = CFG.max_tcp_angular_speed
G_RANGE = (0.0, 0.085)
TOL = 1e-9
HOME = np.array([0.0, -0.3, 0.2, math.pi, 0.0, 0.0])


def make_guard(cfg: SafetyConfig = CFG) -> SafetyGuard:
    return SafetyGuard(cfg, ArmLimits(), G_RANGE, gripper_max_speed=0.1, gripper_max_force=40.0)


def arm_state(pose: np.ndarray, t: float = 0.0) -> ArmState:
    return ArmState(
        t_controller=t,
        t_host=t,
        tcp_pose=np.asarray(pose, dtype=np.float64),
        joints=np.zeros(6),
        tcp_speed=np.zeros(6),
        tcp_force=np.zeros(6),
        safety_mode=SafetyMode.NORMAL,
        robot_mode=RobotMode.RUNNING,
        program_running=True,
        connected=True,
    )


def gripper_state(width: float) -> GripperState:
    return GripperState(t_host=0.0, t_device=0.0, width=width, speed=0.0, force=0.0, moving=False)


def wp(t: float, pose: np.ndarray) -> Waypoint:
    return Waypoint(t=t, pose=np.asarray(pose, dtype=np.float64))


def poses_of(cmd: ServoCommand) -> tuple[np.ndarray, np.ndarray]:
    return np.array([w.t for w in cmd.waypoints]), np.stack([w.pose for w in cmd.waypoints])


def check_limits(start: np.ndarray, now: float, cmd: ServoCommand, *, inside: bool = True) -> None:
    """Every limit the guard promises, recomputed from the approved poses."""
    ts, poses = poses_of(cmd)
    all_t = np.concatenate([[now], ts])
    all_p = np.vstack([start, poses])
    dts = np.diff(all_t)
    assert np.all(dts > 0)
    if inside:
        assert np.all(poses[:, :3] >= LO - 1e-12) and np.all(poses[:, :3] <= HI + 1e-12)
    vel = np.diff(all_p[:, :3], axis=0) / dts[:, None]
    speed = np.linalg.norm(vel, axis=1)
    assert np.all(speed <= V_MAX * (1 + TOL)), speed.max()
    for k in range(1, len(dts)):
        h = 0.5 * (dts[k - 1] + dts[k])
        acc = np.linalg.norm(vel[k] - vel[k - 1]) / h
        assert acc <= A_MAX * (1 + TOL), (k, acc)
    rots = Rotation.from_rotvec(all_p[:, 3:])
    for k in range(len(dts)):
        angle = (rots[k + 1] * rots[k].inv()).magnitude()
        assert angle / dts[k] <= W_MAX * (1 + TOL), (k, angle / dts[k])


# --------------------------------------------------------------------------- the seal


def test_only_guard_claims_key() -> None:
    allowed = {Path("hw/commands.py"), Path("vista_rt/safety/guard.py")}
    offenders = []
    pattern = re.compile(r"claim_guard_key\(")
    for top in ("hw", "vista_rt", "tools"):
        for path in (REPO / top).rglob("*.py"):
            rel = path.relative_to(REPO)
            if pattern.search(path.read_text(encoding="utf-8")) and rel not in allowed:
                offenders.append(str(rel))
    assert offenders == []
    assert pattern.search((REPO / "vista_rt/safety/guard.py").read_text(encoding="utf-8"))


def test_approved_command_reaches_device_until_trip() -> None:
    g = make_guard()
    v = g.approve_arm([wp(0.1, HOME)], arm_state(HOME), now=0.0)
    assert v.approved is not None and v.reject is None
    assert isinstance(require_approved(v.approved, ServoCommand, "arm"), ServoCommand)
    with pytest.raises(NotApprovedError):
        require_approved(v.approved, GripperCommand, "gripper")
    g.trip("test")
    with pytest.raises(NotApprovedError, match="tripped"):
        require_approved(v.approved, ServoCommand, "arm")


# --------------------------------------------------------------------------- arm rejections


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_arm_rejects_non_finite_pose(bad: float) -> None:
    pose = HOME.copy()
    pose[2] = bad
    v = make_guard().approve_arm([wp(0.1, HOME), wp(0.2, pose)], arm_state(HOME), now=0.0)
    assert v.approved is None and v.reject is not None and "non-finite" in v.reject


def test_arm_rejects_non_finite_time_and_measured() -> None:
    g = make_guard()
    assert g.approve_arm([wp(math.nan, HOME)], arm_state(HOME), 0.0).reject
    bad = HOME.copy()
    bad[0] = math.nan
    assert g.approve_arm([wp(0.1, HOME)], arm_state(bad), 0.0).reject
    assert g.approve_arm([wp(0.1, HOME)], arm_state(HOME), math.nan).reject


def test_arm_rejects_empty_and_all_late() -> None:
    g = make_guard()
    assert g.approve_arm([], arm_state(HOME), 0.0).reject == "empty waypoint list"
    v = g.approve_arm([wp(0.5, HOME), wp(1.0, HOME)], arm_state(HOME), now=1.0)
    assert v.approved is None and v.reject is not None


def test_arm_rejects_non_increasing_times() -> None:
    v = make_guard().approve_arm([wp(0.2, HOME), wp(0.1, HOME)], arm_state(HOME), 0.0)
    assert v.approved is None and "increase" in (v.reject or "")


def test_arm_drops_late_waypoints() -> None:
    v = make_guard().approve_arm([wp(0.9, HOME), wp(1.0, HOME), wp(1.1, HOME)], arm_state(HOME), now=1.0)
    assert v.command is not None
    assert [w.t for w in v.command.waypoints] == [1.1]
    assert "late" in v.clamps


def test_small_motion_passes_unchanged() -> None:
    target = HOME + np.array([0.005, 0.0, -0.003, 0.0, 0.0, 0.0])
    v = make_guard().approve_arm([wp(0.1, target)], arm_state(HOME), 0.0)
    assert v.command is not None and v.clamps == ()
    got = v.command.waypoints[0].pose
    np.testing.assert_allclose(got[:3], target[:3], atol=1e-12)
    assert (Rotation.from_rotvec(got[3:]) * Rotation.from_rotvec(target[3:]).inv()).magnitude() < 1e-9


# --------------------------------------------------------------------------- arm clamps


def test_workspace_clamp() -> None:
    # far outside in x and z, at a slow pace so only the box is active
    target = HOME.copy()
    target[0] = 5.0
    target[2] = -1.0
    v = make_guard().approve_arm([wp(100.0, target)], arm_state(HOME), 0.0)
    assert v.command is not None and v.clamps == ("workspace",)
    p = v.command.waypoints[0].pose
    assert p[0] == pytest.approx(HI[0]) and p[2] == pytest.approx(LO[2])


def test_speed_clamp_from_measured_pose() -> None:
    target = HOME + np.array([0.1, 0.0, 0.0, 0, 0, 0])  # 0.1 m in 0.1 s = 1 m/s
    v = make_guard().approve_arm([wp(0.1, target)], arm_state(HOME), 0.0)
    assert v.command is not None and "speed" in v.clamps
    p = v.command.waypoints[0].pose
    assert p[0] - HOME[0] == pytest.approx(V_MAX * 0.1, rel=1e-6)
    assert p[1] == pytest.approx(HOME[1]) and p[2] == pytest.approx(HOME[2])  # direction kept
    check_limits(HOME, 0.0, v.command)


def test_angular_speed_clamp() -> None:
    target = HOME.copy()
    r = Rotation.from_rotvec(HOME[3:]) * Rotation.from_euler("z", 0.5)
    target[3:] = r.as_rotvec()
    v = make_guard().approve_arm([wp(0.1, target)], arm_state(HOME), 0.0)
    assert v.command is not None and "angular_speed" in v.clamps
    got = Rotation.from_rotvec(v.command.waypoints[0].pose[3:])
    assert (got * Rotation.from_rotvec(HOME[3:]).inv()).magnitude() == pytest.approx(W_MAX * 0.1, rel=1e-6)
    check_limits(HOME, 0.0, v.command)


def test_accel_clamp_on_reversal() -> None:
    # full speed forward, then straight back: the velocity change must be rate limited
    p1 = HOME + np.array([0.02, 0, 0, 0, 0, 0])
    v = make_guard().approve_arm([wp(0.1, p1), wp(0.2, HOME), wp(0.3, HOME)], arm_state(HOME), 0.0)
    assert v.command is not None and "accel" in v.clamps
    check_limits(HOME, 0.0, v.command)


def test_truncates_when_accel_and_box_conflict() -> None:
    # heading into the +x wall at full speed with no room to brake within the limits
    start = HOME.copy()
    start[0] = HI[0] - 0.03
    mid = start.copy()
    mid[0] = HI[0] - 0.0001
    beyond = start.copy()
    beyond[0] = HI[0] + 0.5
    dt = 0.12
    v = make_guard().approve_arm([wp(dt, mid), wp(2 * dt, beyond), wp(3 * dt, beyond)], arm_state(start), 0.0)
    assert v.command is not None
    assert "truncated" in v.clamps and len(v.command.waypoints) < 3
    check_limits(start, 0.0, v.command)


def test_outside_workspace_recovers_monotonically() -> None:
    start = HOME.copy()
    start[2] = HI[2] + 0.1  # above the box
    v = make_guard().approve_arm([wp(0.1 * k, HOME) for k in range(1, 11)], arm_state(start), 0.0)
    assert v.command is not None and "outside_workspace" in v.clamps
    _, poses = poses_of(v.command)
    z = np.concatenate([[start[2]], poses[:, 2]])
    assert np.all(np.diff(z) <= 1e-12)
    check_limits(start, 0.0, v.command, inside=False)


finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def arm_cases(draw: st.DrawFn, inside: bool = True) -> tuple[np.ndarray, float, list[Waypoint]]:
    if inside:
        start_pos = np.array([draw(st.floats(float(lo), float(hi))) for lo, hi in zip(LO, HI, strict=True)])
    else:
        start_pos = np.array([draw(st.floats(float(lo) - 0.3, float(hi) + 0.3)) for lo, hi in zip(LO, HI, strict=True)])
    start_rot = np.array([draw(st.floats(-2.0, 2.0)) for _ in range(3)])
    now = draw(st.floats(0.0, 100.0))
    n = draw(st.integers(1, 8))
    t = now - draw(st.floats(0.0, 0.05))  # the first waypoint may be late
    wps = []
    for _ in range(n):
        t += draw(st.floats(0.002, 0.25))
        pos = np.array([draw(st.floats(float(lo) - 0.4, float(hi) + 0.4)) for lo, hi in zip(LO, HI, strict=True)])
        rot = np.array([draw(st.floats(-3.0, 3.0)) for _ in range(3)])
        wps.append(wp(t, np.concatenate([pos, rot])))
    return np.concatenate([start_pos, start_rot]), now, wps


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arm_cases())
def test_property_arm_limits_hold_exactly(case: tuple[np.ndarray, float, list[Waypoint]]) -> None:
    start, now, wps = case
    v = make_guard().approve_arm(wps, arm_state(start, now), now)
    if all(w.t <= now for w in wps):
        assert v.approved is None
        return
    assert v.command is not None, v.reject
    assert len(v.command.waypoints) >= 1
    in_times = {w.t for w in wps if w.t > now}
    assert {w.t for w in v.command.waypoints} <= in_times
    check_limits(start, now, v.command)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arm_cases(inside=False))
def test_property_outside_start_never_moves_farther_out(case: tuple[np.ndarray, float, list[Waypoint]]) -> None:
    start, now, wps = case
    v = make_guard().approve_arm(wps, arm_state(start, now), now)
    if v.command is None:
        return
    _, poses = poses_of(v.command)
    pts = np.vstack([start[:3], poses[:, :3]])
    excess = np.maximum(pts - HI, 0.0) + np.maximum(LO - pts, 0.0)
    assert np.all(np.diff(excess, axis=0) <= 1e-12)
    check_limits(start, now, v.command, inside=False)


# --------------------------------------------------------------------------- gripper


def test_gripper_clamps_range_and_increment() -> None:
    g = make_guard()
    v = g.approve_gripper(0.2, gripper_state(0.083), energy=0.0)
    assert v.command is not None
    assert v.command.width == pytest.approx(G_RANGE[1]) and "width_range" in v.clamps
    v = g.approve_gripper(0.0, gripper_state(0.05), energy=0.0)
    assert v.command is not None and "increment" in v.clamps
    assert v.command.width == pytest.approx(0.05 - CFG.max_gripper_increment)
    v = g.approve_gripper(0.049, gripper_state(0.05), energy=0.0)
    assert v.command is not None and v.clamps == () and v.command.width == 0.049


def test_gripper_force_and_speed_limits() -> None:
    g = make_guard()
    v = g.approve_gripper(0.05, gripper_state(0.05), energy=0.0)
    assert v.command is not None
    assert v.command.force == CFG.max_gripper_force and v.command.speed == 0.1  # defaults: the limits
    v = g.approve_gripper(0.05, gripper_state(0.05), energy=0.0, speed=5.0, force=500.0)
    assert v.command is not None and set(v.clamps) == {"speed", "force"}
    assert v.command.force == CFG.max_gripper_force and v.command.speed == 0.1
    small = SafetyGuard(CFG, ArmLimits(), G_RANGE, gripper_max_speed=0.1, gripper_max_force=10.0)
    v = small.approve_gripper(0.05, gripper_state(0.05), energy=0.0, force=20.0)
    assert v.command is not None and v.command.force == 10.0


def test_gripper_energy_refuses_closing_allows_opening() -> None:
    g = make_guard()
    high = CFG.max_deformation_energy * 1.01
    v = g.approve_gripper(0.048, gripper_state(0.05), energy=high)
    assert v.command is not None and v.command.width == 0.05 and "energy" in v.clamps
    v = g.approve_gripper(0.052, gripper_state(0.05), energy=high)
    assert v.command is not None and v.command.width == 0.052 and "energy" not in v.clamps
    v = g.approve_gripper(0.048, gripper_state(0.05), energy=math.nan)  # unknown energy
    assert v.command is not None and v.command.width == 0.05 and "energy" in v.clamps
    v = g.approve_gripper(0.048, gripper_state(0.05), energy=CFG.max_deformation_energy)
    assert v.command is not None and v.command.width == 0.048


@pytest.mark.parametrize("target", [math.nan, math.inf])
def test_gripper_rejects_non_finite(target: float) -> None:
    g = make_guard()
    assert g.approve_gripper(target, gripper_state(0.05), energy=0.0).reject
    assert g.approve_gripper(0.05, gripper_state(target), energy=0.0).reject
    assert g.approve_gripper(0.05, gripper_state(0.05), energy=0.0, speed=target).reject


@settings(max_examples=200, deadline=None)
@given(
    target=st.floats(-1.0, 1.0),
    width=st.floats(*G_RANGE),
    energy=st.floats(0.0, 0.05),
)
def test_property_gripper(target: float, width: float, energy: float) -> None:
    v = make_guard().approve_gripper(target, gripper_state(width), energy)
    assert v.command is not None
    w = v.command.width
    assert G_RANGE[0] <= w <= G_RANGE[1]
    assert abs(w - width) <= CFG.max_gripper_increment + 1e-15
    if energy > CFG.max_deformation_energy:
        assert w >= width


# --------------------------------------------------------------------------- trip latch


def test_trip_latches_and_clear_needs_operator() -> None:
    g = make_guard()
    epoch = g.epoch
    g.trip("arm disconnected")
    g.trip("second reason")
    assert g.tripped and g.trip_reason == "arm disconnected" and g.epoch == epoch + 1
    v = g.approve_arm([wp(0.1, HOME)], arm_state(HOME), 0.0)
    assert v.approved is None and v.reject == "guard tripped: arm disconnected"
    vg = g.approve_gripper(0.05, gripper_state(0.05), 0.0)
    assert vg.approved is None and vg.reject == "guard tripped: arm disconnected"
    with pytest.raises(ValueError, match="operator"):
        g.clear("  ")
    assert g.tripped
    g.clear("alice")
    assert not g.tripped and g.trip_reason is None
    v = g.approve_arm([wp(0.1, HOME)], arm_state(HOME), 0.0)
    assert v.approved is not None and v.approved.current


def test_constructor_validates() -> None:
    with pytest.raises(ValueError, match="gripper_range"):
        SafetyGuard(CFG, ArmLimits(), (0.1, 0.05), 0.1, 10.0)
    with pytest.raises(ValueError, match="gripper_max_force"):
        SafetyGuard(CFG, ArmLimits(), G_RANGE, 0.1, math.nan)


def test_arm_limits_tighter_than_config_win() -> None:
    slow = SafetyGuard(CFG, ArmLimits(max_tcp_speed=0.1), G_RANGE, 0.1, 10.0)
    target = HOME + np.array([0.1, 0, 0, 0, 0, 0])
    v = slow.approve_arm([wp(0.1, target)], arm_state(HOME), 0.0)
    assert v.command is not None
    assert v.command.waypoints[0].pose[0] - HOME[0] == pytest.approx(0.01, rel=1e-6)


def test_first_segment_is_timed_from_the_measurement() -> None:
    """The state is up to a tick old: the arm has from the measurement, not from now, to cover
    the first segment, so an old state allows the matching (not a larger) speed."""
    g = make_guard()
    v_max = g.cfg.max_tcp_speed
    far = HOME.copy()
    far[0] += 0.5
    fresh = g.approve_arm([wp(1.1, far)], arm_state(HOME, 1.0), now=1.0)
    old = g.approve_arm([wp(1.1, far)], arm_state(HOME, 0.97), now=1.0)
    assert fresh.command is not None and old.command is not None
    d_fresh = float(np.linalg.norm(fresh.command.waypoints[0].pose[:3] - HOME[:3]))
    d_old = float(np.linalg.norm(old.command.waypoints[0].pose[:3] - HOME[:3]))
    assert d_fresh == pytest.approx(v_max * 0.1, rel=1e-6)
    assert d_old == pytest.approx(v_max * 0.13, rel=1e-6)
