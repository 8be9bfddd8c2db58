"""The safety envelope: vision timeout, holds, singularity slow-down/stop on cond(J_R), joint-limit
margins, velocity and torque limits, resume policy — on the ideal eye-to-hand plant and on small
kinematic / dynamic xArm6 plants built on pinocchio (stereo6d.dynamics)."""

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.ibvs import IBVS, DepthMode
from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.faults import FaultyPlant, LoseAllPoints
from stereo6d.plants import CommandKind, FreeFlyingEndEffector, JointState, Observation, View
from stereo6d.runner import ControlOutput, LoopSettings, Status, run
from stereo6d.safety import (
    SafetyEnvelope,
    SafetyLimits,
    SafetyStatus,
    cond_number,
    safety_events,
    safety_summary,
    scale_to_limit,
    singularity_scale,
)
from stereo6d.stereo import StereoRig

ARM = load_arm(default_xarm6_urdf())
CAMERA = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
RIG = StereoRig.rectified(CAMERA, 0.1)
P_MARKER = np.array([[0.03, 0.03, 0.0], [-0.03, 0.03, 0.0], [-0.03, -0.03, 0.0], [0.03, -0.03, 0.0]])  # centred: J_R's point
Q0 = np.array([0.0, -0.5, -0.5, 0.0, 0.6, 0.0])
DT, VISION = 0.004, 0.032


class ArmPlant:
    """xArm6 kinematics (pinocchio) watched by a stereo rig: joint-velocity commands integrated
    exactly, or joint torques through forward dynamics at 1 ms (semi-implicit Euler)."""

    def __init__(self, q0, command_kind=CommandKind.JOINT_VELOCITY):
        self.command_kind = command_kind
        self.q, self.dq = np.array(q0, float), np.zeros(6)
        p = ARM.marker_pose(self.q)[:3, 3]
        self.camera_model = FreeFlyingEndEffector(RIG, se3.look_at(p + [0.0, 0.0, 0.7], p, up=[1.0, 0.0, 0.0]), P_MARKER, np.eye(4))
        self.time = 0.0

    def observe(self):
        self.camera_model.time = self.time
        return self.camera_model.features_at(ARM.marker_pose(self.q))

    def features_at(self, T):
        return self.camera_model.features_at(T)

    def joint_state(self):
        return JointState(self.q.copy(), self.dq.copy())

    def true_pose(self):
        return ARM.marker_pose(self.q)

    def log(self):
        return {"q": self.q.copy()}

    def apply(self, command, dt):
        if self.command_kind is CommandKind.JOINT_VELOCITY:
            self.dq = np.asarray(command, float)
            self.q = self.q + self.dq * dt
        else:
            for _ in range(round(dt / 0.001)):
                self.dq = self.dq + ARM.forward_dynamics(self.q, self.dq, command) * 0.001
                self.q = self.q + self.dq * 0.001
        self.time += dt


class ResolvedRate:
    """A twist law turned into joint velocities, ``q_dot = J_R(q)^+ u`` (no damping on purpose: the
    envelope is what keeps it away from singularities)."""

    command_kind = CommandKind.JOINT_VELOCITY

    def __init__(self, twist_controller):
        self.twist = twist_controller

    def initial_state(self, obs, joints):
        return self.twist.initial_state(obs, joints)

    def step(self, state, obs, joints, t, dt):
        out = self.twist.step(state, obs, joints, t, dt)
        return ControlOutput(np.linalg.pinv(ARM.marker_jacobian(joints.q)) @ out.command, out.state, out.log)


class GravityCompensatedVelocity:
    """Torque law tracking ResolvedRate's joint velocity: ``tau = g(q) + H(q) k (q_dot_ref - q_dot)``."""

    command_kind = CommandKind.JOINT_TORQUE

    def __init__(self, velocity_controller, gain=20.0):
        self.velocity, self.gain = velocity_controller, gain

    def initial_state(self, obs, joints):
        return self.velocity.initial_state(obs, joints)

    def step(self, state, obs, joints, t, dt):
        out = self.velocity.step(state, obs, joints, t, dt)
        tau = ARM.gravity(joints.q) + ARM.mass_matrix(joints.q) @ (self.gain * (out.command - joints.dq))
        return ControlOutput(tau, out.state, out.log)


def arm_ibvs(plant, q_desired, gain=2.0):
    desired = plant.features_at(ARM.marker_pose(q_desired))
    T_b_cl = plant.camera_model.T_b_cl
    ibvs = IBVS.eye_to_hand_stereo(RIG, T_b_cl, desired.views[0].uv, desired.views[1].uv, gain=gain, depth=DepthMode.ESTIMATED)
    return ResolvedRate(ibvs), desired


def settings(steps):
    return LoopSettings(DT, steps, VISION, feature_tolerance_px=None, on_features_lost="continue")


# ------------------------------------------------------------------------------------ pieces
def test_singularity_scale_is_linear_between_thresholds():
    assert singularity_scale(10.0, 50.0, 150.0) == 1.0
    assert singularity_scale(100.0, 50.0, 150.0) == pytest.approx(0.5)
    assert singularity_scale(150.0, 50.0, 150.0) == 0.0 and singularity_scale(1e9, 50.0, 150.0) == 0.0
    assert cond_number(np.diag([1.0, 2.0, 4.0])) == pytest.approx(4.0)
    assert cond_number(np.diag([1.0, 0.0])) == np.inf


def test_scale_to_limit_keeps_direction_and_gravity():
    u = np.array([3.0, -1.0, 0.5])
    limited, s = scale_to_limit(u, 1.0)
    np.testing.assert_allclose(limited, u / 3.0)
    assert s == pytest.approx(1 / 3)
    g = np.array([0.5, 0.0, 0.0])
    tau, s = scale_to_limit(np.array([2.0, 1.0, 0.0]), 1.0, g)
    assert np.max(np.abs(tau)) <= 1.0 + 1e-12
    np.testing.assert_allclose(tau - g, s * (np.array([2.0, 1.0, 0.0]) - g))  # only the part beyond gravity scaled
    same, s = scale_to_limit(np.array([0.2, -0.3]), np.array([1.0, 1.0]))
    assert s == 1.0 and np.array_equal(same, [0.2, -0.3])


class Constant:
    """A controller that always commands ``u`` and counts its initialisations."""

    command_kind = CommandKind.EE_TWIST

    def __init__(self, u):
        self.u, self.inits = np.asarray(u, float), 0

    def initial_state(self, obs, joints):
        self.inits += 1
        return 0

    def step(self, state, obs, joints, t, dt):
        return ControlOutput(self.u.copy(), state + 1, {"steps_inner": state + 1})


def obs_at(t, *, lost=False, nan=False):
    uv = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]])
    visible = np.ones(4, bool)
    if lost:
        uv[1], visible[1] = np.nan, False
    if nan:
        uv[2] = np.nan
    return Observation(t, (View(uv, visible), View(uv + [-80.0, 0.0], visible)))


def test_vision_timeout_holds_then_resumes():
    ctrl = Constant([0.1, 0, 0, 0, 0, 0])
    env = SafetyEnvelope(ctrl, SafetyLimits(vision_timeout=0.1))
    state = env.initial_state(obs_at(0.0), None)
    out = env.step(state, obs_at(0.0), None, 0.05, DT)
    assert out.log["safety_status"] == SafetyStatus.OK and out.command[0] == 0.1
    out = env.step(out.state, obs_at(0.0), None, 0.15, DT)
    assert out.log["safety_status"] == SafetyStatus.HOLD_VISION_TIMEOUT and np.all(out.command == 0.0)
    out = env.step(out.state, obs_at(0.15), None, 0.16, DT)
    assert out.log["safety_status"] == SafetyStatus.OK and ctrl.inits == 2  # re-initialised after the hold


@pytest.mark.parametrize("resume, inits, inner_steps", [("reinitialise", 2, 1), ("continue", 1, 2)])
def test_resume_policy(resume, inits, inner_steps):
    ctrl = Constant([0.1, 0, 0, 0, 0, 0])
    env = SafetyEnvelope(ctrl, SafetyLimits(resume=resume))
    out = env.step(env.initial_state(obs_at(0.0), None), obs_at(0.0), None, 0.0, DT)
    out = env.step(out.state, obs_at(0.01, lost=True), None, 0.01, DT)
    assert out.log["safety_status"] == SafetyStatus.HOLD_FEATURES_LOST and "steps_inner" not in out.log
    out = env.step(out.state, obs_at(0.02), None, 0.02, DT)
    assert ctrl.inits == inits and out.log["steps_inner"] == inner_steps


def test_nonfinite_measurement_and_command_are_held():
    env = SafetyEnvelope(Constant([np.nan, 0, 0, 0, 0, 0]), SafetyLimits())
    out = env.step(env.initial_state(obs_at(0.0), None), obs_at(0.0), None, 0.0, DT)
    assert out.log["safety_status"] == SafetyStatus.HOLD_NONFINITE_COMMAND and np.all(out.command == 0.0)
    env = SafetyEnvelope(Constant(np.ones(6)), SafetyLimits())
    out = env.step(env.initial_state(obs_at(0.0), None), obs_at(0.0, nan=True), None, 0.0, DT)
    assert out.log["safety_status"] == SafetyStatus.HOLD_NONFINITE_MEASUREMENT and np.all(out.command == 0.0)


def test_velocity_limit_scales_the_whole_twist():
    u = np.array([0.3, -0.1, 0.0, 0.0, 0.0, 2.0])
    env = SafetyEnvelope(Constant(u), SafetyLimits(velocity_limit=0.1))
    out = env.step(env.initial_state(obs_at(0.0), None), obs_at(0.0), None, 0.0, DT)
    np.testing.assert_allclose(out.command, u * 0.05)  # the angular 2 rad/s sets the scale
    assert out.log["safety_status"] == SafetyStatus.VELOCITY_LIMITED and out.log["safety_scale"] == pytest.approx(0.05)


def test_torque_controller_needs_gravity():
    ctrl = GravityCompensatedVelocity(None)
    with pytest.raises(ConfigError, match="gravity"):
        SafetyEnvelope(ctrl, SafetyLimits())


# ------------------------------------------------------------------------------------ closed loops
def _singular_q5():
    """q5 [rad] where J_R of Q0 (q5 varied) is singular: the wrist singularity (minimum of sigma_min)."""
    sigma_min = lambda q5: np.linalg.svd(ARM.marker_jacobian(np.r_[Q0[:4], q5, Q0[5]]), compute_uv=False)[-1]  # noqa: E731
    return minimize_scalar(sigma_min, bounds=(-0.6, 0.0), method="bounded").x


def test_singularity_slowdown_and_stop():
    q5_singular = _singular_q5()
    q_desired = np.r_[Q0[:4], q5_singular, Q0[5]]
    limits = SafetyLimits(cond_low=40.0, cond_high=120.0, q_lower=ARM.q_lower, q_upper=ARM.q_upper)
    plant = ArmPlant(Q0)
    ctrl, desired = arm_ibvs(plant, q_desired)
    result = run(plant, SafetyEnvelope(ctrl, limits, jacobian=ARM.marker_jacobian), settings(1000), desired=desired)
    cond, status = result.trace["cond_J_R"], result.trace["safety_status"]
    assert result.status is Status.COMPLETED and np.all(np.isfinite(result.trace["command"]))
    assert np.any(status == SafetyStatus.SLOWDOWN_SINGULARITY)
    # the linear deceleration makes the approach asymptotic: into the band, never past cond_high
    assert 40.0 < cond[-1] < np.max(cond) + 1e-9 < 120.0
    assert np.linalg.norm(result.trace["command"][-1]) < 0.1 * np.linalg.norm(result.trace["command"][100])
    # the bare law goes straight into the singularity
    plant = ArmPlant(Q0)
    ctrl, desired = arm_ibvs(plant, q_desired)
    run(plant, ctrl, settings(1000), desired=desired)
    assert cond_number(ARM.marker_jacobian(plant.q)) > 120.0


class JointConstant(Constant):
    command_kind = CommandKind.JOINT_VELOCITY


@pytest.mark.parametrize("direction, expected", [(1.0, SafetyStatus.STOP_SINGULARITY), (-1.0, SafetyStatus.OK)])
def test_past_cond_high_deeper_motion_stops_and_escape_is_free(direction, expected):
    q5_singular = _singular_q5()
    q = np.r_[Q0[:4], q5_singular + 0.01, Q0[5]]
    assert cond_number(ARM.marker_jacobian(q)) > 120.0
    u = np.zeros(6)
    u[4] = -0.2 * direction  # towards q5_singular for direction +1
    env = SafetyEnvelope(JointConstant(u), SafetyLimits(cond_low=40.0, cond_high=120.0), jacobian=ARM.marker_jacobian)
    joints = JointState(q, np.zeros(6))
    out = env.step(env.initial_state(obs_at(0.0), joints), obs_at(0.0), joints, 0.0, DT)
    assert out.log["safety_status"] == expected
    np.testing.assert_array_equal(out.command, np.zeros(6) if direction > 0 else u)


def test_joint_limit_margin():
    margin = 0.05
    q_desired = Q0.copy()
    q_desired[2] = ARM.q_upper[2] + 0.15  # beyond the elbow limit
    limits = SafetyLimits(joint_margin=margin, q_lower=ARM.q_lower, q_upper=ARM.q_upper)
    plant = ArmPlant(Q0)
    ctrl, desired = arm_ibvs(plant, q_desired)
    result = run(plant, SafetyEnvelope(ctrl, limits, jacobian=ARM.marker_jacobian), settings(1000), desired=desired)
    assert result.status is Status.COMPLETED
    assert np.any(result.trace["safety_status"] == SafetyStatus.JOINT_LIMIT)
    assert plant.q[2] <= ARM.q_upper[2]
    assert plant.q[2] >= ARM.q_upper[2] - margin - 0.02  # it got to the margin and stopped there
    assert "JOINT_LIMIT" in safety_summary(result.trace)["steps"]


def test_torque_hold_is_gravity_compensated_and_recovers():
    q_desired = Q0 + np.array([0.1, 0.05, -0.05, 0.1, -0.1, 0.1])
    # damping per joint, 20/s on each joint's own inertia: one scalar would be unstable on the wrist
    limits = SafetyLimits(vision_timeout=0.1, torque_limit=ARM.tau_max, hold_damping=20.0 * np.diag(ARM.mass_matrix(Q0)))

    def loop(gravity):
        plant = ArmPlant(Q0, CommandKind.JOINT_TORQUE)
        vel, desired = arm_ibvs(plant, q_desired)
        faulty = FaultyPlant(plant, [LoseAllPoints.starting(1.0, 0.5)], np.random.default_rng(0))
        env = SafetyEnvelope(GravityCompensatedVelocity(vel), limits, gravity=gravity)
        return run(faulty, env, settings(1000), desired=desired), plant

    result, plant = loop(ARM.gravity)
    t, status = result.trace["t"], result.trace["safety_status"]
    hold = (t >= 1.0 + VISION) & (t < 1.5)
    assert np.all(status[hold] == SafetyStatus.HOLD_FEATURES_LOST)
    tau = result.trace["command"]
    assert np.all(np.abs(tau) <= ARM.tau_max + 1e-9) and np.all(np.isfinite(tau))
    assert result.final("feature_error_px") < 0.5
    np.testing.assert_allclose(plant.q, q_desired, atol=2e-3)
    # once the damping has stopped it (1/20 s), the held arm stays put; zero torque would let it fall
    settled = (t >= 1.25) & (t < 1.5)
    assert np.ptp(_q_during(result, settled), axis=0).max() < 1e-3
    falling, _ = loop(lambda q: np.zeros(6))
    assert np.ptp(_q_during(falling, hold), axis=0).max() > 0.05
    assert [e["safety_status"] for e in safety_events(result.trace)][:3] == ["OK", "HOLD_FEATURES_LOST", "OK"]


def _q_during(result, mask):
    return result.trace["q"][mask]


# ------------------------------------------------------------------------------ the torque limiter
Q_TORQUE_GOAL = Q0 + np.array([0.1, 0.05, -0.05, 0.1, -0.1, 0.1])
HOLD_DAMPING = 20.0 * np.diag(ARM.mass_matrix(Q0))  # 20/s on each joint's own inertia
# headroom over gravity at Q0 of 0.1 N m plus half of gravity: the law's torques beyond gravity
# (0.8 N m on the base at the start, 0.05 on the wrist) are cut, gravity compensation fits
TIGHT_TORQUE = 1.5 * np.abs(ARM.gravity(Q0)) + 0.1


class RecordsTorque:
    """A torque law whose log carries its own (unlimited) torque, ``tau_law``."""

    def __init__(self, law):
        self.law, self.command_kind = law, law.command_kind

    def initial_state(self, obs, joints):
        return self.law.initial_state(obs, joints)

    def step(self, state, obs, joints, t, dt):
        out = self.law.step(state, obs, joints, t, dt)
        return ControlOutput(out.command, out.state, {**out.log, "tau_law": out.command})


def _torque_run(limits, faults=(), steps=1000, q_goal=Q_TORQUE_GOAL, jacobian=None):
    plant = ArmPlant(Q0, CommandKind.JOINT_TORQUE)
    vel, desired = arm_ibvs(plant, q_goal)
    env = SafetyEnvelope(RecordsTorque(GravityCompensatedVelocity(vel)), limits, gravity=ARM.gravity, jacobian=jacobian)
    return run(FaultyPlant(plant, list(faults), np.random.default_rng(0)), env, settings(steps), desired=desired), plant


def _flagged(result, status):
    return (result.trace["safety_flags"].astype(np.int64) & (1 << status)) != 0


def test_torque_limit_cuts_the_part_beyond_gravity_and_the_arm_still_converges():
    result, plant = _torque_run(SafetyLimits(vision_timeout=0.1, torque_limit=TIGHT_TORQUE, hold_damping=HOLD_DAMPING))
    tr = result.trace
    limited = _flagged(result, SafetyStatus.TORQUE_LIMITED)
    assert limited.sum() > 20  # measured 72 steps
    assert np.all(tr["safety_status"][limited] == SafetyStatus.TORQUE_LIMITED)
    tau, tau_law = tr["command"], tr["tau_law"]
    assert np.all(np.abs(tau) <= TIGHT_TORQUE + 1e-9)
    # a limited step has a joint at its limit, and only the part beyond gravity was scaled, all of it
    # by the logged factor
    g = np.array([ARM.gravity(q) for q in tr["q"]])
    s = tr["safety_scale"]
    assert np.all(s[limited] < 1.0) and np.all(s[~limited] == 1.0)
    np.testing.assert_allclose(np.max(np.abs(tau[limited]) / TIGHT_TORQUE, axis=1), 1.0, rtol=1e-9)
    np.testing.assert_allclose(tau - g, s[:, None] * (tau_law - g), atol=1e-9)
    assert result.final("feature_error_px") < 0.5
    np.testing.assert_allclose(plant.q, Q_TORQUE_GOAL, atol=1e-4)


def test_torque_hold_goes_through_the_torque_limit():
    # points lost while the arm moves: the damping of the hold, D q_dot, would exceed the limit
    limits = SafetyLimits(vision_timeout=0.1, torque_limit=TIGHT_TORQUE, hold_damping=HOLD_DAMPING)
    result, plant = _torque_run(limits, [LoseAllPoints.starting(0.3, 0.3)])
    tr = result.trace
    holding = tr["safety_status"] == SafetyStatus.HOLD_FEATURES_LOST
    assert holding.sum() > 60
    assert np.all(np.abs(tr["command"]) <= TIGHT_TORQUE + 1e-9)  # the unlimited hold reached 6.8x the limit
    assert np.any(holding & _flagged(result, SafetyStatus.TORQUE_LIMITED))
    assert result.final("feature_error_px") < 0.5
    np.testing.assert_allclose(plant.q, Q_TORQUE_GOAL, atol=1e-4)


def test_torque_joint_limit_stops_the_arm_inside_the_margin():
    margin = 0.05
    q_goal = Q0.copy()
    q_goal[2] = ARM.q_upper[2] + 0.15  # beyond the elbow limit
    limits = SafetyLimits(joint_margin=margin, q_lower=ARM.q_lower, q_upper=ARM.q_upper, hold_damping=HOLD_DAMPING,
                          torque_limit=ARM.tau_max)
    result, plant = _torque_run(limits, q_goal=q_goal, jacobian=ARM.marker_jacobian)
    q2 = result.trace["q"][:, 2]
    assert _flagged(result, SafetyStatus.JOINT_LIMIT).sum() > 100
    # never past the limit, stopped in the margin (measured 12.5 mm short of it); before, the law
    # slowing the joint towards q_dot_ref counted as no push and the arm reached the goal, 0.15 rad
    # beyond the limit
    assert np.max(q2) < ARM.q_upper[2]
    assert q2[-1] > ARM.q_upper[2] - margin
    assert np.ptp(q2[-100:]) < 1e-6
    bare, _ = _torque_run(SafetyLimits(vision_timeout=None, torque_limit=ARM.tau_max, hold_damping=HOLD_DAMPING), q_goal=q_goal)
    assert np.max(bare.trace["q"][:, 2]) > ARM.q_upper[2] + 0.1  # the scene does drive the joint past it


class DegenerateBetween:
    """Wraps a controller; its step raises DegenerateGeometryError for frames captured in [t0, t1)."""

    def __init__(self, inner, t0, t1):
        self.inner, self.t0, self.t1, self.command_kind = inner, t0, t1, inner.command_kind

    def initial_state(self, obs, joints):
        return self.inner.initial_state(obs, joints)

    def step(self, state, obs, joints, t, dt):
        if self.t0 <= obs.t < self.t1:
            raise DegenerateGeometryError("degenerate frame")
        return self.inner.step(state, obs, joints, t, dt)


def test_degenerate_geometry_is_held_and_the_arm_keeps_still():
    plant = ArmPlant(Q0)
    ctrl, desired = arm_ibvs(plant, Q_TORQUE_GOAL)
    result = run(plant, SafetyEnvelope(DegenerateBetween(ctrl, 0.5, 0.8), SafetyLimits()), settings(1000), desired=desired)
    tr = result.trace
    during = (tr["t"] >= 0.5 + VISION) & (tr["t"] < 0.8)
    degenerate = tr["safety_status"] == SafetyStatus.HOLD_DEGENERATE
    assert np.all(degenerate[during]) and np.all(tr["command"][degenerate] == 0.0)
    assert np.ptp(tr["q"][degenerate], axis=0).max() < 1e-12  # the arm does not move while held
    assert np.ptp(tr["q"][during], axis=0).max() < 1e-12
    assert result.final("feature_error_px") < 0.5
    np.testing.assert_allclose(plant.q, Q_TORQUE_GOAL, atol=1e-4)


def test_depth_gate_settings_and_the_workspace_range():
    from stereo6d.safety import workspace_depth_range

    with pytest.raises(ConfigError, match="min_depth_m"):
        SafetyLimits(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ConfigError, match="rig"):
        SafetyEnvelope(Constant(np.zeros(6)), SafetyLimits(max_depth_m=2.0))
    with pytest.raises(ConfigError, match=r"safety\.max_depth_m"):
        SafetyLimits.from_config({"min_depth_m": 2.0, "max_depth_m": 1.0})
    assert SafetyLimits.from_config({"min_depth_m": 0.3}).max_depth_m is None
    # a ball of 0.7 m radius 1.5 m from the camera: 0.8-2.2 m, widened by the margin; the near bound
    # of the rig (fx B / width = 800 x 0.1 / 640 = 0.125 m) takes over for a ball around the camera
    T_b_cl = se3.make_T(np.eye(3), [0.0, 0.0, 1.5])
    assert workspace_depth_range(RIG, T_b_cl, [0.0, 0.0, 0.0], 0.7, 0.1) == pytest.approx((0.7, 2.3))
    assert workspace_depth_range(RIG, T_b_cl, [0.0, 0.0, 1.4], 0.7) == pytest.approx((0.125, 0.8))
    with pytest.raises(ConfigError, match="radius_m"):
        workspace_depth_range(RIG, T_b_cl, [0.0, 0.0, 0.0], 0.0)
    # a frame whose disparity is zero, or which triangulates outside the range, is held
    env = SafetyEnvelope(Constant(np.ones(6)), SafetyLimits(min_depth_m=0.5, max_depth_m=1.5), rig=RIG)
    near = obs_at(0.0)  # disparity 80 px: 1 m
    out = env.step(env.initial_state(near, None), near, None, 0.0, DT)
    assert out.log["safety_status"] == SafetyStatus.OK
    left = near.views[0]
    for disparity in (0.0, 40.0, 200.0):  # infinity, 2 m, 0.4 m
        obs = Observation(0.1, (left, View(left.uv - [disparity, 0.0], left.visible)))
        out = env.step(out.state, obs, None, 0.1, DT)
        assert out.log["safety_status"] == SafetyStatus.HOLD_IMPLAUSIBLE_DEPTH and np.all(out.command == 0.0), disparity
