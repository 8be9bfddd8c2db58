"""Tests of sim.robot: the simulated xArm6 against the pinocchio model of the same URDF, torque and
velocity control, joint limits."""

import numpy as np
import pinocchio as pin
import pybullet
import pytest
from pybullet_utils.bullet_client import BulletClient

from sim.robot import Arm, realisable_inertia, simulation_urdf
from stereo6d.dynamics import default_xarm6_urdf, load_arm

pytestmark = pytest.mark.sim

DT = 1e-3


@pytest.fixture(scope="module")
def sim():
    client = BulletClient(connection_mode=pybullet.DIRECT)
    client.setGravity(0.0, 0.0, -9.81)
    client.setTimeStep(DT)
    arm = Arm(client)
    yield client, arm, load_arm(arm.urdf_path)
    client.disconnect()


def test_realisable_inertia_lifts_only_impossible_tensors():
    ok = np.diag([1.0, 2.0, 2.5])
    assert realisable_inertia(ok) is ok
    bad = np.diag([0.1, 0.2, 1.0])  # 0.1 + 0.2 < 1.0
    fixed = realisable_inertia(bad)
    e = np.linalg.eigvalsh(fixed)
    assert e[0] + e[1] >= e[2]
    np.testing.assert_allclose(fixed - bad, (0.7 + 1e-5) * np.eye(3))


def test_simulation_urdf_changes_only_the_impossible_links():
    original = load_arm(default_xarm6_urdf())
    sim_model = load_arm(simulation_urdf(default_xarm6_urdf(), True))
    changed = []
    for j in range(1, original.model.njoints):
        a, b = original.model.inertias[j], sim_model.model.inertias[j]
        assert a.mass == b.mass
        np.testing.assert_allclose(a.lever, b.lever)
        if not np.allclose(a.inertia, b.inertia):
            changed.append(original.model.names[j])
    assert changed == ["joint2", "joint3"]  # link2 and link3


def test_forward_dynamics_matches_pinocchio(sim):
    """One semi-implicit Euler step from random states: (dq1 - dq0)/dt == aba(q0, dq0, tau)."""
    client, arm, dyn = sim
    rng = np.random.default_rng(0)
    data = dyn.model.createData()
    for _ in range(10):
        q = rng.uniform(-1.0, 1.0, 6) * [3, 1.5, 1.5, 3, 1.5, 3]
        q[2] = rng.uniform(-2.5, -0.2)  # inside joint 3's limits
        dq = rng.uniform(-1.0, 1.0, 6)
        # small torques: PyBullet caps joint speeds at 100 rad/s, which the light wrist reaches in one
        # step under a large torque
        tau = rng.uniform(-0.01, 0.01, 6) * arm.tau_max
        arm.reset(q, dq)
        arm.set_torque(tau)
        client.stepSimulation()
        _, dq1 = arm.joint_state()
        qdd = pin.aba(dyn.model, data, q, dq, tau)
        np.testing.assert_allclose((dq1 - dq) / DT, qdd, rtol=1e-4, atol=1e-3)


def test_torques_are_clipped_to_effort_limits(sim):
    client, arm, _ = sim
    q0 = np.array([0.0, -0.3, -0.9, 0.0, 1.2, 0.0])
    states = []
    for tau in (100.0 * arm.tau_max, arm.tau_max):
        arm.reset(q0)
        arm.set_torque(tau)
        client.stepSimulation()
        states.append(arm.joint_state()[1])
    np.testing.assert_array_equal(states[0], states[1])


def test_velocity_servo_tracks_and_respects_joint_limits(sim):
    client, arm, _ = sim
    q0 = np.array([0.0, -0.3, -0.9, 0.0, 1.2, 0.0])
    arm.reset(q0)
    dq_cmd = np.array([0.2, -0.1, 0.3, 0.2, -0.2, 0.5])
    arm.set_velocity(dq_cmd)
    for _ in range(200):
        client.stepSimulation()
    q, dq = arm.joint_state()
    np.testing.assert_allclose(dq, dq_cmd, atol=1e-3)
    # joint 3 driven into its upper limit stays there
    arm.set_velocity(np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]))
    for _ in range(1500):
        client.stepSimulation()
    q, _ = arm.joint_state()
    assert q[2] <= arm.q_upper[2] + 0.01
    assert q[2] > arm.q_upper[2] - 0.05
    arm.torque_mode()


def test_flange_pose_matches_pinocchio(sim):
    client, arm, dyn = sim
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-1.0, 1.0, 6)
        arm.reset(q)
        np.testing.assert_allclose(arm.T_b_flange(), dyn.marker_pose(q), atol=1e-6)


@pytest.mark.parametrize("control", ["torque", "velocity"])
def test_an_arm_without_shapes_has_bitwise_the_same_dynamics(control):
    clients, arms = [], []
    for shapes in (True, False):
        c = BulletClient(connection_mode=pybullet.DIRECT)
        c.setGravity(0.0, 0.0, -9.81)
        c.setTimeStep(DT)
        clients.append(c)
        arms.append(Arm(c, shapes=shapes))
    try:
        assert arms[0].urdf_path == arms[1].urdf_path  # the model to build is the file with shapes
        assert clients[1].getVisualShapeData(arms[1].body) == ()
        states = []
        for c, arm in zip(clients, arms):
            arm.reset(np.array([0.0, -0.3, -0.9, 0.0, 1.2, 0.0]))
            trajectory = []
            for k in range(300):
                u = np.sin(np.arange(6) + 0.05 * k)
                arm.set_torque(0.2 * u * arm.tau_max) if control == "torque" else arm.set_velocity(u)
                c.stepSimulation()
                trajectory.append(np.concatenate([*arm.joint_state(), arm.T_b_flange().ravel()]))
            states.append(np.array(trajectory))
        assert np.ptp(states[0][:, :6], axis=0).max() > 0.03  # the arm moves
        np.testing.assert_array_equal(states[0], states[1])
    finally:
        for c in clients:
            c.disconnect()
