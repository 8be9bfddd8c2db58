"""The servo loop without a simulator: a kinematic xArm6 behind the driver protocol (joints follow
the commanded velocities until the command's deadline) and cameras drawing the marker at the pose
its joints give (tests/fiducial_images.py: an exact homography, area-sampled), with the real
detector, envelope and method. ``stereo6d servo`` converges; a robot error mid-run ends the run with
exit 2 and one line, the arm stopped and the session folder whole; the resolved rate solves
``J_R dq = u`` and keeps locked joints still; only velocity-level methods are taken."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from fiducial_images import render_marker

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import build_parser
from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialSpec
from stereo6d.plants import CommandKind, JointState
from stereo6d.robots.driver import JointLimits, RobotError, check_command, wait_until_at_rest
from stereo6d.runner import ControlOutput
from stereo6d.servo import ResolvedRate, joint_velocity_controller
from stereo6d.servo_cli import cmd_servo
from stereo6d.sources import StereoSource
from stereo6d.stereo import StereoRig
from stereo6d.teach import Goal, write_goal
from stereo6d.visual_space import VisualSpace

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
SPEC = FiducialSpec("DICT_4X4_50", 7, 0.08)
Q0 = np.array([0.0, -0.2137, -0.7542, -np.pi, 0.6029, 0.0])  # sim.plant.Q_HOME: the marker 0.45 m in front of the base
#: The marker frame in the flange frame: 5 cm out along the flange's z, its face along the flange's z.
T_FLANGE_MARKER = se3.make_T(np.eye(3), [0.0, 0.0, 0.05])
FAIL_AFTER: list[int | None] = [None]  # commands after which the kinematic arm raises (None: never)
ARMS: list = []


class KinematicArm:
    """A driver whose joints move at the commanded velocities until each command's deadline."""

    def __init__(self, address, T_flange_marker, urdf=None):
        self.name = f"kinematic:{address}"
        self.arm = load_arm(urdf or default_xarm6_urdf(), T_flange_marker)
        self.n_joints = self.arm.n_joints
        self.limits = JointLimits(self.arm.q_lower, self.arm.q_upper, self.arm.v_max)
        self._lock = threading.Lock()
        self.q, self.dq, self.until, self.t = Q0.copy(), np.zeros(6), 0.0, time.monotonic()
        self.commands, self.stops = 0, 0
        ARMS.append(self)

    def _advance(self):
        now = time.monotonic()
        moving_until = min(now, self.until)
        if moving_until > self.t:
            self.q = self.q + self.dq * (moving_until - self.t)
        self.t = now
        if now >= self.until:
            self.dq = np.zeros(6)

    def joint_state(self):
        with self._lock:
            self._advance()
            return JointState(self.q.copy(), self.dq.copy())

    def command_velocity(self, dq, deadline_s):
        dq = check_command(dq, 6, self.name)
        with self._lock:
            self._advance()
            self.commands += 1
            if FAIL_AFTER[0] is not None and self.commands > FAIL_AFTER[0]:
                raise RobotError(f"{self.name}: reflex: joint 3 velocity limit violated")
            self.dq, self.until = dq.copy(), time.monotonic() + deadline_s

    def stop(self, timeout_s=3.0):
        self.stops += 1
        with self._lock:
            self._advance()
            self.dq, self.until = np.zeros(6), time.monotonic()
        return wait_until_at_rest(self.joint_state, timeout_s, self.name)

    def close(self):
        pass


def connect(address, T_flange_marker, urdf=None):
    return KinematicArm(address, T_flange_marker, urdf)


class _DrawnPair:
    """Both cameras drawing the marker at the arm's current pose (left grabs, right hands over)."""

    def __init__(self, driver, T_b_cl, fps=30.0):
        self.driver, self.T_cl_b, self.period, self.images, self.last = driver, se3.inv(T_b_cl), 1.0 / fps, None, 0.0

    def render(self):
        time.sleep(max(0.0, self.last + self.period - time.monotonic()))
        self.last = time.monotonic()
        T_cl_m = self.T_cl_b @ self.driver.arm.marker_pose(self.driver.joint_state().q)
        self.images = (render_marker(RIG.left, T_cl_m, SPEC, supersampling=2),
                       render_marker(RIG.right, RIG.T_cr_cl @ T_cl_m, SPEC, supersampling=2))


class _View:
    frame_count = None

    def __init__(self, pair, side):
        self.pair, self.side, self.name = pair, side, f"drawn:{side}"

    def grab(self):
        if self.side == 0:
            self.pair.render()
        return True

    def retrieve(self):
        return self.pair.images[self.side]

    def close(self):
        pass


def _scene(tmp_path):
    """A rig 0.8 m in front of the marker at Q0 facing it; the goal 3 cm and 8 deg away, taught from
    its exact projections."""
    arm = load_arm(default_xarm6_urdf(), T_FLANGE_MARKER)
    T_b_m0 = arm.marker_pose(Q0)
    # the camera looks at the marker's face (the marker's +z points at it), image rows along its y
    T_b_cl = T_b_m0 @ se3.make_T(np.diag([1.0, -1.0, -1.0]), [0.06, 0.0, 0.8])
    T_b_goal = se3.make_T(T_b_m0[:3, :3] @ se3.exp_so3(np.radians(8.0) * np.array([0.6, 0.8, 0.0])),
                          T_b_m0[:3, 3] + np.array([0.0, 0.02, 0.02]))
    uv_l, uv_r = RIG.project(se3.transform_points(se3.inv(T_b_cl) @ T_b_goal, SPEC.P_marker))
    W = VisualSpace(RIG).pose(uv_l, uv_r)
    goal = tmp_path / "goal.json"
    write_goal(goal, Goal(str(SPEC), "rig.json", 2, uv_l, uv_r, np.zeros((2, 4, 2)), W, np.zeros(6), (640, 480)))
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": T_b_cl.tolist(),
                               "T_cl_cr": RIG.T_cl_cr.tolist()}))
    return rig, goal, T_b_cl, T_b_goal, arm


def _run(tmp_path, rig, goal, T_b_cl, *extra):
    x = ",".join(str(v) for v in [*T_FLANGE_MARKER[:3, 3], 0.0, 0.0, 0.0])
    args = build_parser().parse_args(["servo", "--rig", str(rig), "--left", "hil", "--right", "hil", "--marker", str(SPEC),
                                      "--goal", str(goal), "--robot", "kinematic:arm", "--gain", "2", "--flange-marker", x,
                                      "--tolerance-deg", "1", "--out", str(tmp_path / "session"), *extra])

    def cameras(driver, calibration, spec, T_flange_marker):
        pair = _DrawnPair(driver, T_b_cl)
        return StereoSource(_View(pair, 0), _View(pair, 1))

    return cmd_servo(args, drivers={"kinematic": "test_servo_loop:connect"}, hil_cameras=cameras)


def test_servo_converges_on_a_kinematic_arm(tmp_path):
    FAIL_AFTER[0] = None
    rig, goal, T_b_cl, T_b_goal, arm = _scene(tmp_path)
    record = tmp_path / "servo.rrd"
    # the first drawn frame may take over the default 1 s hold timeout on a loaded machine (it did
    # at load 8); this test is about convergence, not about the cameras' start-up
    assert _run(tmp_path, rig, goal, T_b_cl, "--duration", "20", "--record", str(record), "--hold-timeout", "5") == 0
    summary = json.loads((tmp_path / "session" / "summary.json").read_text())
    assert summary["status"] == "converged" and summary["rest_speed_rad_s"] == 0.0
    assert record.stat().st_size > 100_000 and not list(tmp_path.glob(".servo.rrd.*"))  # the images of every frame
    T = arm.marker_pose(ARMS[-1].q)
    # the goal 3 cm and 8 deg away; tolerance 3 px of z_s (rho = 6.7e3 px/m: 0.5 mm) and 1 deg
    assert np.linalg.norm(T[:3, 3] - T_b_goal[:3, 3]) < 2e-3
    assert np.degrees(np.linalg.norm(se3.log_so3(T[:3, :3] @ T_b_goal[:3, :3].T))) < 1.5
    assert ARMS[-1].stops == 1


def test_a_robot_error_mid_run_stops_the_arm_and_writes_the_whole_session(tmp_path, capsys):
    from stereo6d.rig_file import write_opencv_rig

    FAIL_AFTER[0] = 20
    arms_before = list(ARMS)
    try:
        _, goal, T_b_cl, _, _ = _scene(tmp_path)
        # an OpenCV calibration file, the camera's pose given on the command line
        rig = tmp_path / "rig.yml"
        write_opencv_rig(rig, RIG)
        with pytest.raises(ConfigError, match="--camera-pose, or T_b_cl in a JSON rig"):  # main() says it in one line, exit 2
            _run(tmp_path, rig, goal, T_b_cl, "--duration", "20")
        assert not (tmp_path / "session").exists() and ARMS == arms_before  # refused before the arm was connected
        pose = ",".join(str(v) for v in [*T_b_cl[:3, 3], *se3.log_so3(T_b_cl[:3, :3])])
        assert _run(tmp_path, rig, goal, T_b_cl, "--duration", "20", "--camera-pose", pose) == 2
    finally:
        FAIL_AFTER[0] = None
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("stereo6d servo: kinematic:arm: reflex: joint 3 velocity limit violated (arm stopped; session")
    session = tmp_path / "session"
    summary = json.loads((session / "summary.json").read_text())
    assert summary["status"] == "robot-error" and "reflex" in summary["error"]
    assert sorted(p.name for p in session.iterdir()) == ["provenance.json", "steps.csv", "summary.json"]
    assert len((session / "steps.csv").read_text().splitlines()) == 1 + 20  # header + the commanded steps
    assert ARMS[-1].stops == 1 and np.all(ARMS[-1].joint_state().dq == 0.0)


def test_sigterm_stops_the_run_and_the_arm(tmp_path):
    import os
    import signal

    FAIL_AFTER[0] = None
    rig, goal, T_b_cl, _, _ = _scene(tmp_path)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        code = _run(tmp_path, rig, goal, T_b_cl, "--duration", "20")
    finally:
        timer.cancel()
    assert code == 130
    summary = json.loads((tmp_path / "session" / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["duration_s"] < 2.0
    assert ARMS[-1].stops == 1 and np.all(ARMS[-1].joint_state().dq == 0.0)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is put back


def test_no_frame_at_all_is_held_too_long(tmp_path):
    FAIL_AFTER[0] = None
    rig, goal, T_b_cl, _, _ = _scene(tmp_path)
    T_away = T_b_cl @ se3.make_T(se3.exp_so3([0.0, np.pi, 0.0]), np.zeros(3))  # the cameras turned away: no frame shows it
    args = build_parser().parse_args(["servo", "--rig", str(rig), "--left", "hil", "--right", "hil", "--marker", str(SPEC),
                                      "--goal", str(goal), "--robot", "kinematic:arm", "--hold-timeout", "0.5",
                                      "--out", str(tmp_path / "session")])

    def cameras(driver, calibration, spec, T_flange_marker):
        pair = _DrawnPair(driver, T_away)
        return StereoSource(_View(pair, 0), _View(pair, 1))

    assert cmd_servo(args, drivers={"kinematic": "test_servo_loop:connect"}, hil_cameras=cameras) == 1
    summary = json.loads((tmp_path / "session" / "summary.json").read_text())
    assert summary["status"] == "held-too-long" and summary["safety"]["steps"] == {"HOLD_FEATURES_LOST": summary["steps"]}
    assert ARMS[-1].commands == summary["steps"] and np.all(ARMS[-1].joint_state().dq == 0.0)


def test_resolved_rate_solves_the_twist_and_keeps_locked_joints_still():
    arm = load_arm(default_xarm6_urdf(), T_FLANGE_MARKER)

    class Twist:
        command_kind = CommandKind.EE_TWIST
        u = np.array([0.02, -0.01, 0.03, 0.1, -0.05, 0.2])

        def initial_state(self, obs, joints):
            return None

        def step(self, state, obs, joints, t, dt):
            return ControlOutput(self.u, None, {})

    q = Q0 + 0.1
    J = arm.marker_jacobian(q)
    out = ResolvedRate(Twist(), arm.marker_jacobian, 6).step(None, None, JointState(q, np.zeros(6)), 0.0, 0.03)
    mu2 = 1e-3**2  # the normal equations of damped least squares, through numpy
    np.testing.assert_allclose(out.command, J.T @ np.linalg.solve(J @ J.T + mu2 * np.eye(6), Twist.u), rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(J @ out.command - Twist.u) < 1e-4 * np.linalg.norm(Twist.u)  # the damping's bias
    assert np.array_equal(out.log["twist"], Twist.u)
    with pytest.raises(ConfigError, match="a 6D task needs 6 free joints, 5 of 6 are left"):
        ResolvedRate(Twist(), arm.marker_jacobian, 6, locked=(5,))
    urdf = pytest.importorskip("franky_sim.urdf", reason="franky-sim is not installed: no 7-joint arm to lock a joint of")
    fr3 = load_arm(str(urdf.URDF_PATH), T_FLANGE_MARKER, flange_frame="link8")
    q7 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    out = ResolvedRate(Twist(), fr3.marker_jacobian, 7, locked=(6,)).step(None, None, JointState(q7, np.zeros(7)), 0.0, 0.03)
    J6 = fr3.marker_jacobian(q7)[:, :6]
    assert out.command[6] == 0.0
    np.testing.assert_allclose(out.command[:6], J6.T @ np.linalg.solve(J6 @ J6.T + mu2 * np.eye(6), Twist.u), rtol=1e-9,
                               atol=1e-12)


def test_only_velocity_level_controllers_are_taken():
    driver = KinematicArm("x", T_FLANGE_MARKER)

    class Kind:
        def __init__(self, kind):
            self.command_kind = kind

    assert joint_velocity_controller(Kind(CommandKind.JOINT_VELOCITY), driver).command_kind is CommandKind.JOINT_VELOCITY
    assert isinstance(joint_velocity_controller(Kind(CommandKind.EE_TWIST), driver), ResolvedRate)
    for kind in (CommandKind.CAMERA_TWIST, CommandKind.JOINT_TORQUE):
        with pytest.raises(ConfigError, match="expected a velocity-level controller"):
            joint_velocity_controller(Kind(kind), driver)
