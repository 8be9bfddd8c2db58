"""Measured accuracy of the rendered markers: corner (or centroid) errors against the analytic
projection over random marker poses, and the jitter of ``W_s`` over sub-millimetre poses around the
home pose, for the sphere and the fiducial scenes.

``python -m sim.marker_accuracy [--poses N] [--seed S] [--turns DEG ...] [--point-regions]`` prints
both as one JSON object (the figures README cites); ``--turns`` adds the jitter with the marker
turned about its normal by each angle (at the home pose a marker's sides run along the image axes,
where straight sides sampled by the pixel grid move in whole steps: :mod:`stereo6d.disc_marker`);
``--point-regions``: the spheres rendered in their boxes only (:class:`sim.plant.VisionSettings`
``point_regions``; sphere scenes only).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from stereo6d import se3
from stereo6d.detection import DetectorSettings
from stereo6d.visual_space import VisualSpace

from sim.camera_process import detect_in_regions
from sim.plant import PyBulletPlant, VisionSettings
from sim.render import box_within, roi_around, sphere_image_bounds
from sim.world import FIDUCIAL_MARKERS, WorldSettings, fiducial_settings

SCENES = ("spheres", *FIDUCIAL_MARKERS)


def scene_plant(scene: str, supersampling: int, point_regions: bool = False) -> PyBulletPlant:
    """The default plant of ``scene`` (one of :data:`SCENES`: ``"fiducial_ecc"`` is ``"fiducial"``
    with its corners fitted whole, :func:`stereo6d.fiducial.refine_by_ecc`; ``"fiducial_discs"`` the
    disc boards, :mod:`stereo6d.disc_marker`) rendering ``supersampling`` samples per pixel side
    (the spheres' centroids coverage-weighted when supersampled), the spheres' boxes only with
    ``point_regions``."""
    if scene == "spheres":
        world = WorldSettings()
    else:
        refinement, layout = FIDUCIAL_MARKERS[scene]
        world = fiducial_settings(refinement=refinement, layout=layout)
    detector = DetectorSettings(centroid="coverage" if supersampling > 1 else "moments")
    return PyBulletPlant(world=world, vision=VisionSettings(supersampling=supersampling, detector=detector,
                                                            point_regions=point_regions))


def random_view_pose(plant: PyBulletPlant, rng: np.random.Generator, distance_m=(0.6, 1.2), tilt_deg: float = 45.0,
                     lateral: float = 0.2) -> np.ndarray:
    """A pose ``T_b_ee`` (4, 4) of the end-effector marker in front of the left camera, seen from its
    front: at ``distance_m`` [m], up to ``lateral`` times the distance off the axis, its normal
    tilted up to ``tilt_deg`` from the viewing axis, turned freely about it."""
    z = rng.uniform(*distance_m)
    p_cl = np.r_[rng.uniform(-lateral, lateral, 2) * z, z]
    axis = rng.normal(size=2)
    tilt = np.radians(tilt_deg) * np.sqrt(rng.uniform())
    # the marker's visual frame looks away from the camera: R_cl_ee near Rz(spin), its face towards it
    R_cl_ee = se3.exp_so3(tilt * np.r_[axis / np.linalg.norm(axis), 0.0]) @ se3.exp_so3([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    # spheres are seen from their +z side, a fiducial carried by its visual frame from its -z side
    seen_from_minus_z = getattr(plant.world.settings.ee_marker, "frame", None) == "visual"
    front = np.eye(3) if seen_from_minus_z else np.diag([1.0, -1.0, -1.0])
    return plant.T_b_cl @ se3.make_T(R_cl_ee @ front, p_cl)


def corner_errors(scene: str, n: int, supersampling: int, rng: np.random.Generator,
                  point_regions: bool = False) -> dict[str, float]:
    """Distances [px] between the detected points and the analytic projections of the marker's
    points, left camera, over ``n`` random poses (:func:`random_view_pose`; the arm kept out of the
    way): ``rms_px``, ``max_px``, ``detected`` (poses with the marker found whole)."""
    plant = scene_plant(scene, supersampling, point_regions)
    try:
        plant.world.place_arm(np.r_[np.pi, 0.0, 0.0, 0.0, 0.0, 0.0])  # turned away from the rig
        errors, detected = [], 0
        T_far = se3.make_T(np.eye(3), [10.0, 10.0, 10.0])
        for _ in range(n):
            T_b_ee = random_view_pose(plant, rng)
            plant.world.place_markers(T_b_ee, T_far)
            view = _detect_ee(plant, 0, T_b_ee)
            exact = plant.rig.left.project(se3.transform_points(se3.inv(plant.T_b_cl) @ T_b_ee, plant.P_ee))
            if view.all_visible:
                detected += 1
                errors.append(np.linalg.norm(view.uv - exact, axis=1))
        e = np.concatenate(errors)
        return {"rms_px": float(np.sqrt(np.mean(e**2))), "max_px": float(e.max()), "detected": detected, "poses": n}
    finally:
        plant.close()


def _detect_ee(plant: PyBulletPlant, k: int, T_b_ee: np.ndarray):
    """The end-effector marker as camera ``k`` (0 left, 1 right) detects it at ``T_b_ee`` (placed
    there already), rendered in the region around its exact projection as the plant renders it."""
    cam = (plant.rig.left, plant.rig.right)[k]
    T_b_c = plant.T_b_cl if k == 0 else plant.T_b_cl @ plant.rig.T_cl_cr
    P_c = se3.transform_points(se3.inv(T_b_c) @ T_b_ee, plant.P_ee)
    reach_m, margin = plant.world.settings.ee_marker.reach_m, plant.vision.roi_margin_px
    roi = roi_around(cam, cam.project(P_c), cam.fx * reach_m / P_c[:, 2].min() + margin)
    parts = None
    if plant.vision.point_regions:  # as the plant renders them: the target is out of the way
        parts = [[box for box in (box_within(b, margin, roi) for b in sphere_image_bounds(cam, P_c, reach_m).tolist())
                  if box is not None]]
    found, _, _ = detect_in_regions(plant.world.client, plant.detector, cam, T_b_c, [(roi, ["ee"])],
                                    plant.vision.lighting, supersampling=plant.vision.supersampling, parts=parts)
    return found["ee"]


def rest_jitter(scene: str, n: int, supersampling: int, rng: np.random.Generator, step_m: float = 5e-4,
                step_rad: float = 1e-3, turn_rad: float = 0.0, point_regions: bool = False) -> dict[str, list[float]]:
    """Standard deviation over ``n`` frames of ``W_s`` measured minus ``W_s`` of the exact
    projections, the end-effector marker at the home pose (turned by ``turn_rad`` [rad] about its
    normal, the z axis of its frame) moved by up to ``step_m`` [m] and ``step_rad`` [rad] (uniform)
    between frames: the detection noise a marker at rest shows once sensor-level motion breaks the
    renderer's determinism. Returns ``std`` (6,) [px, rad] and ``mean`` (6,) (the bias)."""
    plant = scene_plant(scene, supersampling, point_regions)
    try:
        space = VisualSpace(plant.rig)
        T0, T_target = plant.true_pose(), plant.true_target_pose()
        T0 = se3.make_T(T0[:3, :3] @ se3.exp_so3([0.0, 0.0, turn_rad]), T0[:3, 3])
        plant.world.place_arm(plant.joint_state().q)
        dW = []
        for _ in range(n):
            T = se3.make_T(se3.exp_so3(rng.uniform(-step_rad, step_rad, 3)) @ T0[:3, :3], T0[:3, 3] + rng.uniform(-step_m, step_m, 3))
            plant.world.place_markers(T, T_target)
            found = [_detect_ee(plant, k, T) for k in (0, 1)]
            exact = plant.features_at(T)
            dW.append(space.pose(found[0].uv, found[1].uv) - space.pose(exact.views[0].uv, exact.views[1].uv))
        dW = np.array(dW)
        dW[:, 3:] = np.pi - np.remainder(np.pi - dW[:, 3:], 2.0 * np.pi)
        return {"std": dW.std(axis=0).tolist(), "mean": dW.mean(axis=0).tolist()}
    finally:
        plant.close()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m sim.marker_accuracy", description=__doc__.split("\n\n")[0])
    p.add_argument("--poses", type=int, default=100, help="random poses for the corner errors (default 100)")
    p.add_argument("--frames", type=int, default=50, help="frames for the jitter at rest (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES), help="default: all")
    p.add_argument("--point-regions", action="store_true", help="render only the spheres' boxes (sphere scenes)")
    p.add_argument("--turns", nargs="+", type=float, default=[], metavar="DEG",
                   help="also the jitter with the marker turned about its normal by these angles [deg]")
    args = p.parse_args(argv)
    if args.point_regions and set(args.scenes) - {"spheres"}:
        p.error("--point-regions: expected --scenes spheres (a fiducial is detected whole)")
    out = {}
    for scene in args.scenes:
        for s in (1, 4):
            out[f"{scene}.supersampling_{s}.points"] = corner_errors(scene, args.poses, s, np.random.default_rng(args.seed),
                                                                     args.point_regions)
            out[f"{scene}.supersampling_{s}.W_s_jitter"] = rest_jitter(scene, args.frames, s, np.random.default_rng(args.seed),
                                                                       point_regions=args.point_regions)
            for deg in args.turns:
                out[f"{scene}.supersampling_{s}.W_s_jitter_turned_{deg:g}_deg"] = rest_jitter(
                    scene, args.frames, s, np.random.default_rng(args.seed), turn_rad=np.radians(deg),
                    point_regions=args.point_regions)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
