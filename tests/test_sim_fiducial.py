"""The fiducial scene in PyBullet: textured markers whose detected corners match the analytic
projection of the marker model, partial markers dropped, and recorded sequences (PNG, MP4) written
by the simulator measured by ``stereo6d measure``."""

import csv

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.cli import main
from stereo6d.measure import COLUMNS
from stereo6d.plants import CommandKind
from stereo6d.rig_file import write_opencv_rig
from stereo6d.visual_space import VisualSpace, visual_orientation

pytestmark = pytest.mark.sim


def _plant(command_kind=CommandKind.JOINT_TORQUE, supersampling=1, refinement="subpix", layout="square"):
    from sim.plant import PyBulletPlant, VisionSettings
    from sim.world import fiducial_settings

    return PyBulletPlant(command_kind, world=fiducial_settings(refinement=refinement, layout=layout),
                         vision=VisionSettings(supersampling=supersampling))


# measured (python -m sim.marker_accuracy, 100 poses): RMS / max 0.46 / 1.34 px (subpix, 1 sample),
# 0.22 / 0.40 (subpix, 4 x 4), 0.09 / 0.47 (ecc, 1), 0.03 / 0.09 (ecc, 4 x 4), 0.075 / 0.21 (discs, 1),
# 0.008 / 0.03 (discs, 4 x 4)
@pytest.mark.parametrize("supersampling, refinement, layout, tol_px", [
    (1, "subpix", "square", 1.0), (2, "subpix", "square", 0.5), (1, "ecc", "square", 0.6), (4, "ecc", "square", 0.15),
    (1, "subpix", "discs", 0.4), (4, "subpix", "discs", 0.05)])
def test_detected_corners_match_the_projection_of_the_model(supersampling, refinement, layout, tol_px):
    with _plant(supersampling=supersampling, refinement=refinement, layout=layout) as plant:
        obs, exact = plant.observe(), plant.features_at(plant.true_pose())
        for views, exact_views in ((obs.views, exact.views), (obs.target_views, exact.target_views)):
            for v, e in zip(views, exact_views):
                assert v.all_visible and np.abs(v.uv - e.uv).max() < tol_px


def test_the_end_effector_frame_is_the_corners_visual_frame():
    from sim.world import FiducialDesign

    ee, target = FiducialDesign(frame="visual"), FiducialDesign(frame="aruco")
    assert np.allclose(visual_orientation(ee.P_marker), np.eye(3), atol=1e-12)
    assert np.allclose(visual_orientation(target.P_marker), se3.exp_so3([0.0, np.pi, 0.0]), atol=1e-12)


@pytest.mark.parametrize("layout", ["square", "discs"])
def test_a_marker_with_a_corner_covered_is_not_visible(layout):
    with _plant(layout=layout) as plant:
        T = plant.true_pose()
        corner_b = se3.transform_points(T, plant.P_ee[2:3])[0]
        toward_rig = plant.T_b_cl[:3, 3] - corner_b
        centre = corner_b + 0.03 * toward_rig / np.linalg.norm(toward_rig)  # in front of the corner
        plant.world.add_box(se3.make_T(np.eye(3), centre), [0.006, 0.006, 0.006])
        obs = plant.observe()
        # dropped whole in the camera(s) it is covered in, never measured partially
        assert not all(v.visible.any() for v in obs.views) and all(v.visible.all() == v.visible.any() for v in obs.views)
        assert all(v.all_visible for v in obs.target_views)


def test_simulated_recordings_measure_as_the_exact_projections(tmp_path):
    from sim.recorded import stereo_frames, write_frames, write_video

    frames, W_exact = [], []
    with _plant(CommandKind.JOINT_VELOCITY, supersampling=2) as plant:
        space = VisualSpace(plant.rig)
        for _ in range(6):
            frames.append(stereo_frames(plant))
            exact = plant.features_at(plant.true_pose())
            W_exact.append(space.pose(exact.views[0].uv, exact.views[1].uv))
            plant.apply(np.array([0.3, 0.2, -0.2, 0.0, 0.4, 0.5]), 0.05)
        write_opencv_rig(tmp_path / "rig.xml", plant.rig)
    for side, k in (("left", 0), ("right", 1)):
        assert write_frames(tmp_path / side, [f[k] for f in frames]) == 6
        assert write_video(tmp_path / f"{side}.mp4", [f[k] for f in frames], fps=20.0) == 6
    for left, right in ((tmp_path / "left", tmp_path / "right"), (tmp_path / "left.mp4", tmp_path / "right.mp4")):
        out = tmp_path / f"{left.name}.csv"
        assert main(["measure", "--rig", str(tmp_path / "rig.xml"), "--left", str(left), "--right", str(right),
                     "--marker", "aruco:DICT_4X4_50:7:0.08", "--out", str(out)]) == 0
        with open(out) as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        assert len(rows) == 6
        for r, W in zip(rows, W_exact):
            dW = np.array([r[c] for c in COLUMNS[2:8]]) - W
            dW[3:] = np.pi - np.remainder(np.pi - dW[3:], 2.0 * np.pi)
            # measured: up to 2.4 px in x_s, y_s, 8.8 px in z_s, 0.06 rad (MP4 as PNG)
            assert r["visible"] == 1 and np.all(np.abs(dW[:2]) < 4.0) and abs(dW[2]) < 20.0, dW
            assert np.all(np.abs(dW[3:]) < 0.1), dW


def test_scene_settings_choose_the_marker():
    from stereo6d.errors import ConfigError
    from sim.world import FiducialDesign, MarkerDesign, fiducial_settings, scene_settings

    spheres, fiducial = scene_settings("spheres", 0.08), scene_settings("fiducial", 0.08)
    fitted = scene_settings("fiducial_ecc", 0.08)
    assert fitted.ee_marker.refinement == fitted.target_marker.refinement == "ecc" and fiducial.ee_marker.refinement == "subpix"
    assert fitted.ee_marker.P_marker.tolist() == fiducial.ee_marker.P_marker.tolist()
    assert isinstance(spheres.ee_marker, MarkerDesign) and spheres.target_marker.half_side_m == 0.08
    assert isinstance(fiducial.ee_marker, FiducialDesign) and fiducial.target_marker.side_m == 0.16
    # the same geometry: the fiducial's corners where the spheres' centres are, in both markers' frames
    assert np.allclose(fiducial.ee_marker.P_marker, spheres.ee_marker.P_marker)
    assert np.allclose(np.abs(fiducial.target_marker.P_marker), np.abs(spheres.target_marker.P_marker))
    with pytest.raises(ConfigError, match="scene.marker: expected one of"):
        scene_settings("checkerboard")
    discs = scene_settings("fiducial_discs", 0.08)
    assert discs.ee_marker.layout == discs.target_marker.layout == "discs" and fiducial.ee_marker.layout == "square"
    assert np.allclose(discs.ee_marker.P_marker, spheres.ee_marker.P_marker) and discs.target_marker.side_m == 0.16
    # the board's margin reaches past the discs' windows
    assert discs.ee_marker.reach_m == pytest.approx(0.02) and fiducial.ee_marker.reach_m == pytest.approx(0.08 / 6)
    with pytest.raises(ConfigError, match="expected fiducials of one corner refinement and layout, got 'ecc', 'square' and "
                                          "'subpix', 'square'"):
        fiducial_settings(ee=FiducialDesign(marker_id=7, refinement="ecc"))
    with pytest.raises(ConfigError, match="layout"):
        FiducialDesign(layout="dots")
    with pytest.raises(ConfigError, match="FiducialDesign.refinement: expected one of"):
        FiducialDesign(refinement="sharp")


def test_studies_run_with_the_fiducial(tmp_path):
    from sim.scene import tracking_plant
    from sim.target_motion import StaticTarget
    from sim.plant import default_T_b_target

    sets = ["loop.marker=fiducial", "loop.features=rendered", "regulation.duration_s=0.3", "regulation.steady_window_s=0.1",
            "tracking.duration_s=0.3", "tracking.rms_from_s=0.1", "tracking.blend_s=0.1"]
    out = tmp_path / "e3"
    assert main(["run", "experiments/configs/e3_smc.toml", "--quick", "--out", str(out), "--no-progress"]
                + [a for s in sets for a in ("--set", s)]) == 0
    trace = np.load(out / "traces" / "regulation.npz")
    assert trace["all_visible"].all() and np.isfinite(trace["W_s"]).all()
    # the tracking scene: both fiducials whole in both views, the target's 16 cm
    with tracking_plant({"marker": "fiducial", "target_half_side_m": 0.08, "supersampling": 1},
                        StaticTarget(default_T_b_target())) as plant:
        obs = plant.observe()
        assert obs.all_visible and all(v.all_visible for v in obs.target_views)
        assert plant.world.settings.target_marker.side_m == 0.16


def test_marker_accuracy_jitter_of_a_turned_marker():
    from sim.marker_accuracy import rest_jitter

    r = rest_jitter("fiducial_discs", 6, 1, np.random.default_rng(0), turn_rad=np.radians(30.0))
    assert len(r["std"]) == len(r["mean"]) == 6 and np.all(np.isfinite(r["std"])) and np.all(np.isfinite(r["mean"]))
    # one sample per pixel: the discs' z_s jitter is 1.7-2.6 px at every turn (python -m sim.marker_accuracy --turns)
    assert 0.0 < r["std"][2] < 6.0
