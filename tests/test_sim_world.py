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


def _heap_in_use() -> int | None:
    """Bytes glibc's malloc has handed out and not had back (``mallinfo2().uordblks``; None
    without glibc 2.33 or later)."""
    import ctypes

    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None

    class Mallinfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

    mallinfo2.restype = Mallinfo2
    return mallinfo2().uordblks


def test_a_body_is_posed_without_keeping_memory(worlds):
    """set_body_pose places a body at the pose (its quaternion against scipy's) and keeps nothing
    on the native heap: 20,000 placements (several hundred runs' worth of marker moves) leave the
    bytes in use where they were; pinocchio's quaternion from a C-ordered rotation matrix kept
    72 bytes a call (1.6 MB here)."""
    from scipy.spatial.transform import Rotation

    from sim.world import set_body_pose

    world, _ = worlds
    body = world.ee_body
    T = se3.make_T(se3.exp_so3([0.4, -0.7, 1.9]), [0.3, -0.2, 0.5])
    set_body_pose(world.client, body, T)
    p, quat = world.client.getBasePositionAndOrientation(body)
    np.testing.assert_allclose(p, T[:3, 3], atol=1e-12)
    q_ref = Rotation.from_matrix(T[:3, :3]).as_quat()
    np.testing.assert_allclose(np.sign(q_ref @ quat) * np.array(quat), q_ref, atol=1e-12)
    if _heap_in_use() is None:
        pytest.skip("mallinfo2 needs glibc 2.33 or later")
    poses = [se3.make_T(se3.exp_so3([0.01 * k, 0.3, -0.2]), [0.3, -0.2, 0.5]) for k in range(100)]
    for T in poses:  # whatever the first calls set up once
        set_body_pose(world.client, body, T)
    before = _heap_in_use()
    for _ in range(200):
        for T in poses:
            set_body_pose(world.client, body, T)
    assert _heap_in_use() - before < 64 * 1024


def test_the_markers_drawn_before_the_arm_give_the_images_of_the_arm_drawn_first():
    """The scene's markers are made before its arm (module docstring: drawing order). Oracle: the same
    scene made arm first, in a client of its own; over arm poses about home, with the links across
    the markers' lines of sight, and both sample counts, every region's bytes are the same."""
    from pybullet_utils.bullet_client import BulletClient
    import pybullet

    from sim.plant import default_rig, default_T_b_cl, default_T_b_target
    from sim.render import Lighting, render_view, roi_around, view_from_T_w_c
    from sim.robot import Arm
    from sim.world import create_marker_body, set_body_pose

    world = World()
    other = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        assert world.ee_body < world.target_body < world.scene_arm.body
        arm = Arm(other, low_poly_visuals=True)
        ee, target = create_marker_body(other, world.settings.ee_marker), create_marker_body(other, world.settings.target_marker)
        assert arm.body < ee < target
        cam = default_rig().left
        view = view_from_T_w_c(default_T_b_cl())
        rng = np.random.default_rng(2)
        compared = 0
        for _ in range(12):
            q = Q_HOME + rng.uniform(-0.5, 0.5, 6)
            world.arm.reset(q)
            T_b_ee = world.T_b_ee()
            world.place_arm(q)
            world.place_markers(T_b_ee, default_T_b_target())
            arm.reset(q)
            set_body_pose(other, ee, T_b_ee)
            set_body_pose(other, target, default_T_b_target())
            uv = cam.project(se3.transform_points(se3.inv(default_T_b_cl()) @ T_b_ee, world.settings.ee_marker.P_marker))
            roi = roi_around(cam, uv, 14.0)
            for s in (1, 2):
                a, b = (render_view(c, cam, view, roi, Lighting(), supersampling=s) for c in (world.client, other))
                assert a.tobytes() == b.tobytes()
                compared += 1
        assert compared == 24
    finally:
        world.close()
        other.disconnect()


def test_marker_points_are_left_out_and_drawn_again(worlds):
    from sim.plant import default_rig, default_T_b_cl, default_T_b_target
    from sim.render import Lighting, render_view, view_from_T_w_c

    world = worlds[0]
    world.arm.reset(Q_HOME)
    world.place_arm(Q_HOME)
    world.place_markers(world.T_b_ee(), default_T_b_target())
    cam, view = default_rig().left, view_from_T_w_c(default_T_b_cl())

    def saturated() -> int:
        image = render_view(world.client, cam, view, None, Lighting()).astype(int)
        return int(np.sum(image.max(axis=2) - image.min(axis=2) > 100))

    both = saturated()
    world.show_marker_points("target", [False] * 4)
    ee = saturated()
    world.show_marker_points("ee", [False, True, False, True])
    two = saturated()
    world.show_marker_points("ee", [False] * 4)
    assert saturated() == 0 and 0.3 * both < ee < 0.7 * both and 0.3 * ee < two < 0.7 * ee
    world.show_marker_points("ee")
    world.show_marker_points("target")
    assert saturated() == both
