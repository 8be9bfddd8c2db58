"""Tests of sim.plant: the PyBullet plant behind the plant protocol, rendered observations against
exact projections, regions of interest, camera processes, occlusion, gravity-compensated hold, rig
and target motion, and a closed loop of the 6D velocity-level controller on rendered images."""

import gc
from dataclasses import replace

import numpy as np
import pytest

from sim.plant import PyBulletPlant, VisionSettings, dls_solve, rendered_loop_timing, union_length
from sim.rig_motion import PairSchedule, RigMove, RigSchedule, Zoom
from sim.target_motion import LineTarget
from sim.plant import default_rig, default_T_b_cl, default_T_b_target
from stereo6d import se3
from stereo6d.control.sixd import SixDController, SixDLaw
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.plants import CommandKind, JointState, Observation
from stereo6d.runner import LoopSettings, Status, run
from stereo6d.visual_space import VisualSpace

pytestmark = pytest.mark.sim

#: Rendered centroids against exact projections of the sphere centres [px].
RENDER_TOL_PX = 0.3


@pytest.fixture(scope="module")
def plant():
    p = PyBulletPlant(CommandKind.JOINT_TORQUE)
    yield p
    p.close()


def assert_views_match(obs: Observation, exact: Observation, tol=RENDER_TOL_PX, require_all=True):
    for got, want in zip(obs.views + obs.target_views, exact.views + exact.target_views):
        assert got.uv.shape == (4, 2) and got.visible.shape == (4,)
        if require_all:
            assert got.visible.all()
        err = np.linalg.norm(got.uv[got.visible] - want.uv[got.visible], axis=1)
        assert np.all(err < tol), err


def test_observation_matches_exact_projection(plant):
    obs = plant.observe()
    assert len(obs.views) == 2 and len(obs.target_views) == 2
    assert obs.t == plant.time
    assert_views_match(obs, plant.features_at(plant.true_pose()))


def test_regions_of_interest_give_the_full_frame_detections(plant):
    with_roi = plant.observe()
    plant.vision = replace(plant.vision, use_roi=False)
    try:
        full = plant.observe()
    finally:
        plant.vision = replace(plant.vision, use_roi=True)
    for a, b in zip(with_roi.views + with_roi.target_views, full.views + full.target_views):
        np.testing.assert_array_equal(a.visible, b.visible)
        np.testing.assert_allclose(a.uv, b.uv, atol=1e-9)
    rois = [roi for cam in plant.render_stereo() for roi, _ in cam]
    assert sum(r.area for r in rois) < 0.25 * 2 * 640 * 480


def test_camera_processes_detect_the_full_frame_pixels():
    """Regions rendered and detected in the camera processes (their own copies of the scene, an
    occluder added after the start, the arm moved) give exactly the full frames' detections; the
    processes end with the plant."""
    commands = [np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2])] * 10
    with PyBulletPlant(CommandKind.JOINT_VELOCITY, vision=VisionSettings(camera_processes=True)) as split, \
            PyBulletPlant(CommandKind.JOINT_VELOCITY, vision=VisionSettings(use_roi=False)) as full:
        processes = split.camera_processes
        assert len(processes) == 2 and all(p.alive for p in processes)
        for p in (split, full):
            for u in commands:
                p.apply(u, 0.004)
            P_b = se3.transform_points(p.true_pose(), p.P_ee)
            c_b = p.T_b_cl[:3, 3]
            p.world.add_box(se3.make_T(p.T_b_cl[:3, :3], P_b[1] + 0.3 * (c_b - P_b[1])), [0.012, 0.012, 0.004])
        a, b = split.observe(), full.observe()
        assert not a.views[0].visible[1] and a.views[1].visible.all()
        for got, want in zip(a.views + a.target_views, b.views + b.target_views):
            np.testing.assert_array_equal(got.visible, want.visible)
            np.testing.assert_allclose(got.uv, want.uv, atol=1e-9)
        assert split.timing.frames == 1 and split.timing.camera_processes_cpu_s > 0
        assert 0 < split.timing.render_s <= split.timing.render_calls_s
    assert not any(p.alive for p in processes) and split.camera_processes == ()
    split.close()  # idempotent


def test_camera_processes_report_errors_and_stop_when_the_plant_is_dropped():
    plant = PyBulletPlant(vision=VisionSettings(camera_processes=True))
    left = plant.camera_processes[0]
    left.request(("not a frame",))
    with pytest.raises(RuntimeError, match="failed"):
        left.reply()
    assert plant.observe().all_visible  # still serving
    processes = [c.process for c in plant.camera_processes]
    del plant, left
    gc.collect()
    assert all(p.wait(5.0) == 0 for p in processes)


def test_rendered_loop_timing_puts_the_time_where_it_is_spent(monkeypatch):
    # known delays in the controller's step and in the plant's log (which only the runner calls): each
    # lands in its own part, and neither in the other (runner_s is what the other parts leave)
    # the controller's delay dwarfs the runner's bookkeeping, so a loaded machine stays inside the bounds
    import time

    from stereo6d.control.sixd import SixDController

    calls = {"step": 0, "log": 0}

    def delayed(name, seconds, f):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            time.sleep(seconds)
            return f(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(SixDController, "step", delayed("step", 0.06, SixDController.step))
    monkeypatch.setattr(PyBulletPlant, "log", delayed("log", 0.003, PyBulletPlant.log))
    r = rendered_loop_timing(0.3, camera_processes=False)
    assert r["sim_s"] == pytest.approx(0.3) and r["frames"] == 10
    assert all(r[k] > 0 for k in ("render_s", "observe_other_s", "physics_s", "apply_other_s", "controller_s", "runner_s"))
    in_controller, in_runner = 0.06 * calls["step"], 0.003 * calls["log"]
    assert calls["step"] >= 10 and calls["log"] == 75
    assert in_controller <= r["controller_s"] < in_controller + in_runner
    assert in_runner <= r["runner_s"] < in_runner + in_controller
    assert r["render_s"] <= r["render_calls_s"] and r["physics_s"] < r["wall_s"] - in_controller - in_runner


def test_a_rendered_workers_imports_leave_out_the_filter_and_e8s_module_imports_it_for_its_workers():
    # what a spawned worker of E2's rendered trials imports: scipy.stats and filterpy cost it
    # ~0.5 s and serve no run of its. E8's modules import the filter, so that its process
    # pays once and the workers it forks inherit it (stereo6d.sweep.worker_start_method)
    import subprocess
    import sys

    heavy = "('scipy.stats', 'filterpy')"
    e2 = ("import sys, experiments.monte_carlo, sim.plant, sim.scene, stereo6d.control.sliding_mode, "
          f"stereo6d.control.pbvs, stereo6d.sweep; sys.exit(sum(m in sys.modules for m in {heavy}))")
    e8 = "import sys, experiments.e8_robustness; sys.exit(('filterpy.kalman' in sys.modules) + ('scipy.stats' in sys.modules))"
    assert subprocess.run([sys.executable, "-c", e2], capture_output=True).returncode == 0
    assert subprocess.run([sys.executable, "-c", e8], capture_output=True).returncode == 2


def test_a_forked_process_builds_its_own_plants():
    import os

    import sim.plant
    from sim.plant import release_plants, reused_plant

    release_plants()
    try:
        reused_plant()
        assert len(sim.plant._REUSED) == 1
        pid = os.fork()
        if pid == 0:  # the child: the parent's plant is not one of its own
            os._exit(len(sim.plant._REUSED))
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0 and len(sim.plant._REUSED) == 1
    finally:
        release_plants()


def test_dls_solve_matches_the_normal_equations():
    rng = np.random.default_rng(3)
    for J in (rng.normal(size=(6, 6)), np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0]), rng.normal(size=(3, 6))):  # singular, wide
        u = rng.normal(size=J.shape[0])
        want = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(J.shape[0]), u)
        np.testing.assert_allclose(dls_solve(J, u, 1e-3), want, rtol=1e-9, atol=1e-12)
    with pytest.raises(ConfigError):
        dls_solve(np.eye(6), np.ones(6), 0.0)


def test_true_pose_and_resolved_rate_jacobian_are_the_simulated_arms():
    """The ground truth (forward kinematics of the simulated joint positions) against PyBullet's link
    state and the pinocchio model of the same file, and the resolved rate's Jacobian against the
    model's, along a resolved-rate motion."""
    rng = np.random.default_rng(5)
    with PyBulletPlant(CommandKind.EE_TWIST) as p:
        for _ in range(5):
            T_b_ee, q = p.true_pose(), p.joint_state().q
            # PyBullet reports link poses to about 1e-7 (its quaternions are unit to that precision)
            np.testing.assert_allclose(T_b_ee, p.world.T_b_ee(), atol=1e-6)
            np.testing.assert_allclose(T_b_ee, p.dynamics.marker_pose(q), atol=1e-12)
            np.testing.assert_allclose(p._kinematics.jacobian(), p.dynamics.marker_jacobian(q), atol=1e-12)
            u = np.concatenate([rng.normal(0.0, 0.05, 3), rng.normal(0.0, 0.2, 3)])
            p.apply(u, 0.004)
            J = p.dynamics.marker_jacobian(q)
            np.testing.assert_allclose(p.arm.joint_state()[1], dls_solve(J, u, 1e-3), atol=1e-3)  # the servo's target
            assert not np.array_equal(p.true_pose(), T_b_ee)


def test_log_is_shared_while_the_scene_is_static(plant):
    a, b = plant.log(), plant.log()
    assert a is b
    np.testing.assert_array_equal(a["T_b_cl"], plant.T_b_cl)
    np.testing.assert_array_equal(a["T_b_target"], plant.true_target_pose())
    moving = PyBulletPlant(target_motion=lambda t: np.array(default_T_b_target()))  # a fresh array each call
    with moving:
        assert moving.log() is not moving.log()


def test_cached_static_scene_gives_the_uncached_observations():
    """A static target and rig (read-only poses: projections, regions and view matrices kept from
    frame to frame) against the same scene whose poses are fresh arrays at every call."""
    def fresh_target(t):
        return np.array(default_T_b_target())

    def fresh_rig(t):
        return np.array(default_T_b_cl())

    u = np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2])
    kind = CommandKind.JOINT_VELOCITY
    with PyBulletPlant(kind) as cached, PyBulletPlant(kind, rig_motion=fresh_rig, target_motion=fresh_target) as fresh:
        assert not cached.true_target_pose().flags.writeable and not cached.T_b_cl.flags.writeable
        for _ in range(3):
            for p in (cached, fresh):
                for _ in range(8):
                    p.apply(u, 0.004)
            a, b = cached.observe(), fresh.observe()
            for got, want in zip(a.views + a.target_views, b.views + b.target_views):
                np.testing.assert_array_equal(got.visible, want.visible)
                np.testing.assert_array_equal(got.uv, want.uv)
        assert cached._projection_cache and not fresh._projection_cache
        # a vision setting changed later is taken into account
        cached.vision = replace(cached.vision, roi_margin_px=12.0)
        wide = [roi for cam in cached.render_stereo() for roi, _ in cam]
        fresh.vision = replace(fresh.vision, roi_margin_px=12.0)
        assert wide == [roi for cam in fresh.render_stereo() for roi, _ in cam]


def test_detections_of_unchanged_regions_are_kept_and_renewed_when_their_pixels_change():
    u = np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2])
    with PyBulletPlant(CommandKind.JOINT_VELOCITY) as p, \
            PyBulletPlant(CommandKind.JOINT_VELOCITY, vision=VisionSettings(use_roi=False)) as full:
        looked_for = []
        detect = p.detector.detect
        def counted(image, offset, names):
            looked_for.extend(names)
            return detect(image, offset, names)

        p.detector.detect = counted
        first = p.observe()
        for q in (p, full):
            for _ in range(8):
                q.apply(u, 0.004)
        del looked_for[:]
        moved = p.observe()
        assert looked_for == ["ee", "ee"]  # the static target's regions rendered as before
        for got, want in zip(moved.target_views, first.target_views):
            np.testing.assert_array_equal(got.uv, want.uv)
        # a box hiding target sphere 0 from the left camera: the target's regions are detected again
        P_b = se3.transform_points(p.true_target_pose(), p.P_target)
        for q in (p, full):
            T_b_box = se3.make_T(q.T_b_cl[:3, :3], P_b[0] + 0.3 * (q.T_b_cl[:3, 3] - P_b[0]))
            q.world.add_box(T_b_box, [0.015, 0.015, 0.004])
        del looked_for[:]
        hidden, want = p.observe(), full.observe()
        assert "target" in looked_for and "ee" not in looked_for  # the arm has not moved since
        assert not hidden.target_views[0].visible[0]
        for got, ref in zip(hidden.views + hidden.target_views, want.views + want.target_views):
            np.testing.assert_array_equal(got.visible, ref.visible)
            np.testing.assert_allclose(got.uv, ref.uv, atol=1e-9)


def test_union_length():
    assert union_length([]) == 0.0
    assert union_length([(0.0, 1.0), (0.5, 2.0), (3.0, 4.0), (3.2, 3.5)]) == pytest.approx(3.0)


def test_occluders_cost_points_never_correspondences():
    p = PyBulletPlant(CommandKind.JOINT_TORQUE)
    try:
        T_b_cl = p.T_b_cl
        c_b = T_b_cl[:3, 3]
        P_b = se3.transform_points(p.true_pose(), p.P_ee)
        x_b = T_b_cl[:3, 0]
        # a box hiding sphere 0 completely from the left camera
        p.world.add_box(se3.make_T(T_b_cl[:3, :3], P_b[0] + 0.3 * (c_b - P_b[0])), [0.012, 0.012, 0.004])
        # a box whose edge runs through the left camera's ray to sphere 2: half of it hidden
        h = 0.02
        p.world.add_box(se3.make_T(T_b_cl[:3, :3], P_b[2] + 0.3 * (c_b - P_b[2]) + h * x_b), [h, h, 0.004])
        obs = p.observe()
        left = obs.views[0]
        np.testing.assert_array_equal(left.visible, [False, True, False, True])
        assert np.all(np.isnan(left.uv[~left.visible]))
        assert_views_match(obs, p.features_at(p.true_pose()), require_all=False)
    finally:
        p.close()


def test_gravity_compensated_torque_hold_does_not_drift():
    p = PyBulletPlant(CommandKind.JOINT_TORQUE)
    try:
        q0 = p.joint_state().q
        T0 = p.true_pose()
        for _ in range(500):  # 2 s, gravity from pinocchio at the 4 ms control rate
            p.apply(p.dynamics.gravity(p.joint_state().q), 0.004)
        assert p.time == pytest.approx(2.0)
        js = p.joint_state()
        assert isinstance(js, JointState)
        assert np.max(np.abs(js.q - q0)) < 1e-5
        assert np.max(np.abs(js.dq)) < 1e-5
        assert se3.pose_error(p.true_pose(), T0)[0] < 1e-5
        for _ in range(50):  # and without it, it falls
            p.apply(np.zeros(6), 0.004)
        assert np.max(np.abs(p.joint_state().q - q0)) > 0.01
    finally:
        p.close()


def test_apply_checks_its_inputs(plant):
    with pytest.raises(ConfigError):
        plant.apply(np.zeros(6), 0.0045)
    for bad in (np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]), np.zeros(5), np.zeros((6, 1)), ["a"] * 6):
        with pytest.raises(ShapeError):
            plant.apply(bad, 0.001)
    with pytest.raises(ConfigError):
        PyBulletPlant(CommandKind.CAMERA_TWIST)


def test_rig_schedule_moves_the_cameras_and_the_images():
    T0 = default_T_b_cl()
    schedule = RigSchedule(T0, [RigMove(0.02, 0.1, rotvec_b=[0.0, 0.0, np.radians(5.0)], translation_b=[0.0, 0.05, 0.0])],
                           p_cl_pivot=[0.06, 0.0, 0.0])
    target = LineTarget(default_T_b_target(), default_T_b_target()[:3, 3] + [0.0, -0.03, 0.02], t_start=0.0, duration=0.1)
    p = PyBulletPlant(CommandKind.JOINT_VELOCITY, rig_motion=schedule, target_motion=target)
    try:
        before = p.observe()
        for _ in range(40):
            p.apply(np.zeros(6), 0.004)
        np.testing.assert_allclose(p.T_b_cl, schedule(0.16), atol=1e-12)
        np.testing.assert_allclose(p.log()["T_b_cl"], schedule(0.16))
        np.testing.assert_allclose(p.log()["T_b_target"], target(0.16))
        assert se3.pose_error(p.T_b_cl, T0)[0] > 0.04
        after = p.observe()
        assert np.min(np.abs(after.views[0].uv - before.views[0].uv)) > 1.0
        assert_views_match(after, p.features_at(p.true_pose()))
    finally:
        p.close()


def test_zoom_and_a_camera_moved_alone_change_the_rendered_images():
    # the left camera zooms in 25 %, the right one turns 3 deg about a point 1 m ahead of it
    rig0 = default_rig()
    pair = PairSchedule(rig0, [RigMove(0.02, 0.1, rotvec_b=np.radians(3.0) * np.array([0.0, 0.6, 0.8]))],
                        p_cr_pivot=[0.0, 0.0, 1.0], zooms=[Zoom("left", 0.02, 0.1, 1.25)])
    with PyBulletPlant(CommandKind.JOINT_VELOCITY, rig=pair) as p:
        assert p.rig is rig0
        before = p.observe()
        for _ in range(40):
            p.apply(np.zeros(6), 0.004)
        assert p.rig is pair(p.time) and p.rig.left.fx == pytest.approx(1.25 * rig0.left.fx)
        np.testing.assert_allclose(p.rig.T_cl_cr, pair.T_cl_cr(0.16), atol=0)
        after = p.observe()
        # the rendered images follow the new intrinsics and extrinsics: detections match the exact
        # projections through the changed pair ...
        assert_views_match(after, p.features_at(p.true_pose()))
        # ... the zoom scales the left image about the principal point (the arm held still) ...
        c = np.array([rig0.left.cx, rig0.left.cy])
        for got, was in ((after.views[0], before.views[0]), (after.target_views[0], before.target_views[0])):
            np.testing.assert_allclose(got.uv - c, 1.25 * (was.uv - c), atol=2 * RENDER_TOL_PX)
        # ... and the right image turned about the workspace (5-9 px here) while nothing moved in the scene
        assert np.min(np.linalg.norm(after.views[1].uv - before.views[1].uv, axis=1)) > 4.0
    with pytest.raises(ConfigError, match="camera_processes"):
        PyBulletPlant(rig=pair, vision=VisionSettings(camera_processes=True))


@pytest.mark.parametrize("law", [SixDLaw.PROPORTIONAL, SixDLaw.SLIDING_MODE])
def test_closed_loop_6d_velocity_controller_on_rendered_images(law):
    """Resolved-rate arm, 4 ms control, 30 ms vision with one frame of latency, the rig orientation
    guessed 20 deg wrong: the 6D law converges on rendered, detected images."""
    p = PyBulletPlant(CommandKind.EE_TWIST)
    try:
        T0 = p.true_pose()
        T_des = se3.make_T(se3.exp_so3([0.2, -0.15, 0.25]) @ T0[:3, :3], T0[:3, 3] + [-0.05, -0.08, 0.06])
        R_assumed = se3.exp_so3([0.0, 0.0, np.radians(20.0)]) @ p.T_b_cl[:3, :3]
        desired = p.features_at(T_des)
        ctrl = SixDController.teach_by_showing(VisualSpace(p.rig), R_assumed, desired, gain=3.0, law=law)
        settings = LoopSettings(control_period=0.004, vision_period=0.03, latency_frames=1, max_steps=1000,
                                feature_tolerance_px=0.5)
        result = run(p, ctrl, settings, desired=desired, T_desired=T_des)
        assert result.status is Status.CONVERGED, result.message
        assert result.final("position_error_m") < 2e-3
        assert result.final("rotation_error_deg") < 0.5
        assert result.trace["T_b_cl"].shape == (result.steps, 4, 4)
    finally:
        p.close()


def _servo_trace(plant, T_des_offset=(-0.05, -0.08, 0.06), steps=100):
    """A short resolved-rate 6D run on rendered images (latency, substeps): its whole trace."""
    T0 = plant.true_pose()
    T_des = se3.make_T(se3.exp_so3([0.2, -0.15, 0.25]) @ T0[:3, :3], T0[:3, 3] + T_des_offset)
    desired = plant.features_at(T_des)
    ctrl = SixDController.teach_by_showing(VisualSpace(plant.rig), plant.T_b_cl[:3, :3], desired, gain=3.0)
    settings = LoopSettings(control_period=0.004, vision_period=0.03, latency_frames=1, max_steps=steps,
                            feature_tolerance_px=None)
    return run(plant, ctrl, settings, desired=desired, T_desired=T_des).trace


def _assert_traces_identical(a, b):
    assert a.keys() == b.keys()
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.shape == y.shape and x.dtype == y.dtype, k
        # bit for bit, NaN where NaN
        assert x.tobytes() == y.tobytes(), k


def test_a_reset_plant_runs_bit_for_bit_as_a_fresh_one():
    """A plant that ran torques, velocity substeps and a moved rig, with an occluder, then reset: the
    run from its reset state is the fresh plant's, every trace column bit for bit; the reset plant
    reports the fresh one's state and timing."""
    from sim.plant import Q_HOME

    q0 = Q_HOME + np.array([0.05, -0.03, 0.04, 0.0, -0.05, 0.02])
    with PyBulletPlant(CommandKind.EE_TWIST, q0=q0) as fresh:
        start = fresh.joint_state(), fresh.true_pose().copy(), fresh.T_b_cl.copy()
        want = _servo_trace(fresh)
    moved = RigSchedule(default_T_b_cl(), [RigMove(0.0, 0.2, rotvec_b=[0.0, 0.0, 0.1], translation_b=[0.0, 0.05, 0.0])])
    with PyBulletPlant(CommandKind.JOINT_TORQUE, rig_motion=moved) as plant:
        plant.world.add_box(se3.make_T(np.eye(3), [0.6, 0.0, 0.3]), [0.02, 0.02, 0.02])
        for _ in range(30):
            plant.apply(np.full(6, 2.0), 0.004)
        plant.observe()
        plant.reset(CommandKind.EE_TWIST, q0=Q_HOME)
        _servo_trace(plant, steps=40)  # velocity substeps, caches full
        plant.reset(CommandKind.EE_TWIST, q0=q0)
        assert plant.time == 0.0 and plant.timing == type(plant.timing)() and not plant.world.occluders
        state = plant.joint_state()
        assert (state.q.tobytes(), state.dq.tobytes()) == (start[0].q.tobytes(), start[0].dq.tobytes())
        assert plant.true_pose().tobytes() == start[1].tobytes() and plant.T_b_cl.tobytes() == start[2].tobytes()
        got = _servo_trace(plant)
    _assert_traces_identical(got, want)


def test_reused_plants_are_kept_per_scene_and_refuse_camera_processes():
    from sim.plant import release_plants, reused_plant
    from sim.world import WorldSettings

    release_plants()
    try:
        a = reused_plant(CommandKind.EE_TWIST)
        assert reused_plant(CommandKind.JOINT_TORQUE) is a and a.command_kind is CommandKind.JOINT_TORQUE
        b = reused_plant(world=WorldSettings(physics_dt=5e-4))
        assert b is not a and reused_plant() is a
        a.close()
        assert reused_plant() is not a  # a closed plant is replaced
        with pytest.raises(ConfigError, match="camera_processes"):
            reused_plant(vision=VisionSettings(camera_processes=True))
    finally:
        release_plants()
    assert a.world.closed and b.world.closed


@pytest.mark.parametrize("supersampling", [1, 2])
def test_culling_the_arm_links_keeps_every_detection(supersampling):
    """Over arm poses about home, some with the arm's links across the markers' lines of sight: the
    detections with the links that cannot change them left out are those of the whole scene (bit
    for bit with one sample per pixel; with 2 x 2 samples, the edge pixels against the arm may mix
    with white instead of grey, within 0.01 px), and links were left out."""
    from sim.plant import Q_HOME
    from stereo6d.detection import DetectorSettings

    rng = np.random.default_rng(5)
    vision = dict(supersampling=supersampling, detector=DetectorSettings(centroid="coverage" if supersampling > 1 else "moments"))
    culled, whole = (PyBulletPlant(vision=VisionSettings(cull_arm_links=c, **vision)) for c in (True, False))
    hidden = target_occluded = 0
    try:
        for _ in range(40):
            q = Q_HOME + rng.uniform(-0.5, 0.5, 6)
            for p in (culled, whole):
                p.reset(q0=q)
            a, b = culled.observe(), whole.observe()
            hidden += culled.world._shown["arm"].count(False)
            # the target, static and in view, loses points only behind the arm
            target_occluded += sum(v.visible.sum() < 4 for v in b.target_views)
            for got, want in zip(a.views + a.target_views, b.views + b.target_views):
                np.testing.assert_array_equal(got.visible, want.visible)
                if supersampling == 1:
                    assert got.uv.tobytes() == want.uv.tobytes()
                else:
                    np.testing.assert_allclose(got.uv, want.uv, atol=0.01)
        assert hidden > 0 and target_occluded > 0 and not whole.world._shown["arm"].count(False)
    finally:
        culled.close()
        whole.close()


@pytest.mark.parametrize("point_regions", [False, True])
def test_leaving_out_the_boards_that_hide_no_sphere_keeps_every_detection(point_regions):
    """One sample per pixel, arm poses about home, half of them with the wrist turned so that a
    camera sees the end-effector marker's back: with the boards left out where they can hide no
    sphere, the detections are those with every board drawn, bit for bit; boards were left out, and
    a board seen from behind was kept (it hides the spheres there)."""
    from sim.plant import Q_HOME

    rng = np.random.default_rng(7)
    free, kept = (PyBulletPlant(vision=VisionSettings(cull_boards=c, point_regions=point_regions)) for c in (True, False))
    left_out = seen_from_behind = 0
    try:
        for k in range(24):
            q = Q_HOME + rng.uniform(-0.5, 0.5, 6)
            q[4] += 2.2 * (k % 2)
            for p in (free, kept):
                p.reset(q0=q)
            a, b = free.observe(), kept.observe()
            boards = free._free_boards()
            left_out += sum(f for cam in boards for f in cam.values())
            T_ee_b = np.linalg.inv(free.true_pose())
            seen_from_behind += sum((T_ee_b @ np.append(T_b_c[:3, 3], 1.0))[2] < 0 and not boards[i]["ee"]
                                    for i, T_b_c in enumerate(free._camera_poses()))
            assert not any(f for cam in kept._free_boards() for f in cam.values())
            for got, want in zip(a.views + a.target_views, b.views + b.target_views):
                assert got.visible.tobytes() == want.visible.tobytes() and got.uv.tobytes() == want.uv.tobytes()
        assert left_out > 0 and seen_from_behind > 0
    finally:
        free.close()
        kept.close()


def test_boards_are_kept_with_more_samples_per_pixel():
    """With 2 x 2 samples a board's grey mixes into the spheres' edge pixels: it is never left out."""
    plant = PyBulletPlant(vision=VisionSettings(supersampling=2))
    try:
        plant.observe()
        assert plant._free_boards() == [{"ee": False, "target": False}] * 2
    finally:
        plant.close()


@pytest.mark.parametrize("supersampling", [1, 2])
def test_point_regions_keep_the_detections_and_render_a_fraction_of_the_pixels(supersampling):
    """Over arm poses about home, some with the links across the markers' lines of sight: rendering
    only the boxes around the spheres gives the detections of whole regions (same visibility; the
    centroids within the renderer's rounding: a coloured edge pixel more or less moves a binary
    centroid by a few hundredths of a pixel, a grey level a coverage centroid by ~1e-4 px; with
    2 x 2 samples a link behind a sphere, left out of its box, changes the grey its edge pixels mix
    with, as culling does: measured up to 0.0095 px over 100 poses), on a third of the pixels or
    fewer, with the spheres outside each box left out of it."""
    from sim.plant import Q_HOME
    from stereo6d.detection import DetectorSettings

    rng = np.random.default_rng(5)
    vision = dict(supersampling=supersampling, detector=DetectorSettings(centroid="coverage" if supersampling > 1 else "moments"))
    points, whole = (PyBulletPlant(vision=VisionSettings(point_regions=c, **vision)) for c in (True, False))
    tol = 0.05 if supersampling == 1 else 0.02
    try:
        sphere_hidden = rendered = regions = 0
        for _ in range(30):
            q = Q_HOME + rng.uniform(-0.5, 0.5, 6)
            for p in (points, whole):
                p.reset(q0=q)
            a, b = points.observe(), whole.observe()
            sphere_hidden += points.world._shown["ee"].count(False) + points.world._shown["target"].count(False)
            for got, want in zip(a.views + a.target_views, b.views + b.target_views):
                np.testing.assert_array_equal(got.visible, want.visible)
                np.testing.assert_allclose(got.uv, want.uv, atol=tol)
            for rois, parts in points._prepare(False):
                regions += sum(roi.area for roi, _ in rois)
                rendered += sum(part.area for region_parts in parts for part in region_parts)
        assert sphere_hidden > 0 and rendered < regions / 3
        image = points.render_stereo()[0][0][1]
        assert np.mean(image.min(axis=2) == 255) > 0.5  # the background between the boxes
    finally:
        points.close()
        whole.close()


def test_point_regions_need_sphere_markers():
    from sim.world import fiducial_settings

    with pytest.raises(ConfigError, match="point_regions"):
        PyBulletPlant(world=fiducial_settings(), vision=VisionSettings(point_regions=True))
