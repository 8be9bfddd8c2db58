"""Tests of sim.world: the physics client holding the arm alone, the rendered scene posed from it,
and physics steps as substeps of one call, bitwise the same as single steps."""

import numpy as np
import pytest

from sim.plant import Q_HOME
from sim.world import World, WorldSettings
from stereo6d import se3
from stereo6d.errors import ConfigError

pytestmark = pytest.mark.sim


def velocity_targets(k: int) -> np.ndarray:
    # large steps: the motors saturate at the effort limits for several milliseconds
    return 1.5 * np.sin(np.arange(6) + 0.3 * k)


def run_steps(world: World, control: str, periods: list[int], substeps: bool) -> np.ndarray:
    """Joint states (len(periods), 12) after holding a command for each period [physics steps]."""
    arm = world.arm
    arm.reset(Q_HOME)
    if control == "velocity":
        arm.set_velocity(np.zeros(6))
    states = []
    for k, n in enumerate(periods):
        kk = world.substeps(n) if substeps else 1
        world.set_substeps(kk)
        if control == "velocity":
            arm.set_velocity(velocity_targets(k), kk)
        tau = 0.7 * np.sin(np.arange(6) - 0.2 * k) * arm.tau_max / 10.0
        for _ in range(n // kk):
            if control == "torque":
                arm.set_torque(tau)
            world.step()
        states.append(np.concatenate(arm.joint_state()))
    return np.array(states)


@pytest.fixture(scope="module")
def worlds():
    a, b = World(), World()
    yield a, b
    a.close()
    b.close()


def test_the_physics_client_holds_the_arm_alone(worlds):
    world, _ = worlds
    assert world.physics.getNumBodies() == 1
    n_scene = world.client.getNumBodies()  # the arm's copy and two markers
    assert n_scene == 3
    world.add_box(se3.make_T(np.eye(3), [0.0, 0.5, 2.0]), [0.01, 0.01, 0.01])
    assert world.physics.getNumBodies() == 1 and world.client.getNumBodies() == n_scene + 1


@pytest.mark.parametrize("control", ["torque", "velocity"])
def test_substeps_give_bitwise_the_single_step_trajectory(worlds, control):
    """Control periods of 4, 2, 3 and 1 ms (switching the substeps of the client back and forth),
    gravity, torques, saturating velocity motors: the joint states are bitwise equal."""
    single, sub = worlds
    periods = [4, 4, 2, 3, 4, 1, 4, 2] * 25
    assert sub.substeps(4) == 4 and sub.substeps(3) == 3
    a = run_steps(single, control, periods, substeps=False)
    b = run_steps(sub, control, periods, substeps=True)
    assert np.max(np.abs(a[:, 6:])) > 0.2  # the arm moves
    np.testing.assert_array_equal(a, b)


def test_substeps_fall_back_to_single_steps():
    damped, odd = World(WorldSettings(joint_damping=0.1)), World(WorldSettings(physics_dt=1.0 / 1500.0))
    try:
        assert damped.substeps(4) == 1  # PyBullet applies the damping torque once a call
        # 7 steps of 1/1500 s: 7 dt / 7 is not dt in floating point
        assert odd.substeps(7) == 1 and odd.substeps(4) == 4 and odd.substeps(1) == 1
        with pytest.raises(ConfigError):
            odd.set_substeps(7)
    finally:
        damped.close()
        odd.close()


def test_the_scene_arm_is_posed_where_the_simulated_arm_is(worlds):
    world, _ = worlds
    world.arm.reset(Q_HOME + 0.3)
    world.set_substeps(1)
    for _ in range(20):
        world.arm.set_torque(np.full(6, 2.0))
        world.step()
    world.place_arm(world.arm.joint_state()[0])
    np.testing.assert_array_equal(world.scene_arm.T_b_flange(), world.arm.T_b_flange())


def test_markers_are_placed_and_a_read_only_pose_is_not_placed_twice(worlds):
    world, _ = worlds
    T1 = se3.make_T(se3.exp_so3([0.1, 0.2, 0.3]), [0.3, 0.1, 0.2])
    T1.flags.writeable = False
    T2 = se3.make_T(np.eye(3), [0.5, -0.1, 0.4])
    world.place_markers(T2, T1)
    p, _ = world.client.getBasePositionAndOrientation(world.target_body)
    np.testing.assert_allclose(p, T1[:3, 3])
    world.client.resetBasePositionAndOrientation(world.target_body, [0.0, 0.0, 9.0], [0.0, 0.0, 0.0, 1.0])
    world.place_markers(T2, T1)  # the same read-only array: left alone
    assert world.client.getBasePositionAndOrientation(world.target_body)[0][2] == 9.0
    world.place_markers(T2, np.array(T1))  # another array: placed
    np.testing.assert_allclose(world.client.getBasePositionAndOrientation(world.target_body)[0], T1[:3, 3])
    np.testing.assert_allclose(world.client.getBasePositionAndOrientation(world.ee_body)[0], T2[:3, 3])
