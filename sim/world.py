"""The PyBullet scene: the simulated arm (gravity, time step) in a DIRECT client of its own, and the
rendered scene in another: a copy of the arm, the end-effector marker, the target with its marker,
and occluders.

Marker design: 4 coplanar spheres of radius ``sphere_radius_m`` on the corners of a square of half
side ``half_side_m``, one saturated colour each, in cyclic order, in front of a thin grey board. A
sphere looks the same from every direction; its image is an ellipse whose centre lies off the
projection of the sphere centre by about ``f tan(theta) sec^2(theta) (r/d)^2`` (off-axis angle
``theta``, distance ``d``): 0.03 px for r = 1 cm at 1 m, f = 800 px, 20 deg off axis, below the
0.1 px budget for the whole working volume (d > 0.7 m). :func:`sphere_centroid_bias_px` computes it.

No floor: the arm is bolted down and nothing else is dynamic, and a floor in the picture would add
about 0.15 ms per 1000 pixels to every rendered region (TinyRenderer scans each triangle's whole
clipped bounding box and culls no back faces; a body without a visual shape is drawn from its
collision shape). The background is white, hence unsaturated.

Fiducial design (:class:`FiducialDesign`): a printed ArUco / AprilTag marker, a textured square
(TinyRenderer samples the texture of a two-triangle mesh with texture coordinates, the nearest
texel: 64 texels per cell by default, finer than the 4 x 4 samples per pixel at 1 m) of the marker
with a white margin of ``margin_cells`` cells, detected with :class:`stereo6d.fiducial.FiducialDetector`
(its corners refined by ``refinement``: the scene ``"fiducial"`` takes OpenCV's sub-pixel corners,
``"fiducial_ecc"`` the same printed markers fitted whole, :func:`stereo6d.fiducial.refine_by_ecc`,
``"fiducial_contour"`` and ``"fiducial_apriltag"`` OpenCV's other refinements), its corners in
OpenCV's order the marker's points; or (``layout = "discs"``, the scene ``"fiducial_discs"``) the
disc board of :mod:`stereo6d.disc_marker`, its discs' centres the points. With ``frame = "visual"`` the frame carrying
it is the visual frame its corners define (method.md §2: its z into the printed face, which looks
along -z), as for the spheres; :func:`fiducial_settings` puts such a marker on the flange (the frame
turned by pi about y, so the face looks away from the flange like the spheres) and an
``frame = "aruco"`` one on the target (OpenCV's marker frame: the face looks along +z, towards the
rig, like the target's spheres). :func:`fiducial_settings` is the fiducial scene.

Both markers are kinematic, visual-only bodies (no mass, no collision): the end-effector marker is
moved onto the flange before each rendering, the target along its trajectory.

Two clients: ``physics`` simulates the arm alone, loaded without shapes (:class:`sim.robot.Arm`
``shapes=False``); ``client`` holds the scene that is rendered (a kinematic copy of the arm, posed
at the simulated joint positions before each rendering by :meth:`World.place_arm`, the markers and
the occluders) and is never stepped. A physics step then costs what the arm costs: every body of a
stepped world is a multibody integrated at every step (each marker about 2.8 us, each occluder
0.5 us), and the arm's links need no bounding boxes (30 -> 20 us a step in velocity control, bitwise
the same trajectories; tested). Posing the copy by its joint positions renders the simulated arm
pixel for pixel (tested).

Drawing order: TinyRenderer draws the bodies in the order they were made and tests each sample's
depth before shading it, so the markers are made before the arm: the arm's samples behind a marker's
board are then rejected unshaded instead of shaded and overwritten (measured over the frames of an
E2 trial and of E8 runs: 8-12 % less rendering time). The nearest surface wins in either order, so
the images are the same (tested).

Substeps: ``n`` steps of ``physics_dt`` can be one ``stepSimulation`` call of ``n`` internal
substeps (``numSubSteps``; :meth:`World.set_substeps`, :meth:`World.step`), about 5 us a step
cheaper with velocity motors. Commands are held over the substeps (torques; velocity targets with
the force bound of :meth:`sim.robot.Arm.set_velocity`), so the trajectory is bitwise that of ``n``
single steps (tested). It falls back to single steps where that would not hold: with joint damping
(PyBullet computes the damping torque once per call) or when ``n * physics_dt / n`` is not
``physics_dt`` exactly in floating point.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

from dataclasses import dataclass, field

import cv2
import numpy as np
import pinocchio as pin
import pybullet
from pybullet_utils.bullet_client import BulletClient

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.detection import EE_COLOURS_RGB, TARGET_COLOURS_RGB, check_palette
from stereo6d.errors import ConfigError
from stereo6d.disc_marker import ARUCO_SIDE, BOARD_HALF_EXTENT
from stereo6d.fiducial import DICTIONARIES, REFINEMENTS, FiducialSpec, disc_board_image, fiducial_points, marker_image

from sim.robot import Arm

BOARD_RGBA = (0.35, 0.35, 0.35, 1.0)
OCCLUDER_RGBA = (0.3, 0.3, 0.32, 1.0)


@dataclass(frozen=True)
class MarkerDesign:
    """A 4-sphere coplanar marker.

    Attributes
    ----------
    colours_rgb : (4, 3) in [0, 1], point order
    half_side_m : float, m
        Points at ``(+h, +h), (-h, +h), (-h, -h), (+h, -h)`` in the marker plane ``z = 0`` (cyclic;
        with method.md §2 the visual frame built from them is the marker frame itself).
    sphere_radius_m : float, m
    board_gap_m : float, m
        Board surface this far behind the sphere surfaces (0: no board).
    """

    colours_rgb: np.ndarray
    half_side_m: float = 0.04
    sphere_radius_m: float = 0.01
    board_gap_m: float = 0.003

    def __post_init__(self) -> None:
        object.__setattr__(self, "colours_rgb", as_array(self.colours_rgb, "colours_rgb", (4, 3)))
        check_palette(self.colours_rgb)
        if not (0 < self.sphere_radius_m < self.half_side_m):
            raise ConfigError(f"MarkerDesign: expected 0 < sphere_radius_m < half_side_m, got "
                              f"{self.sphere_radius_m}, {self.half_side_m}")

    @property
    def P_marker(self) -> np.ndarray:
        """Sphere centres (4, 3) [m] in the marker frame."""
        h = self.half_side_m
        return np.array([[h, h, 0.0], [-h, h, 0.0], [-h, -h, 0.0], [h, -h, 0.0]])

    @property
    def reach_m(self) -> float:
        """How far [m] the marker's image extends beyond its points (the sphere radius)."""
        return self.sphere_radius_m


#: Rotation from OpenCV's marker frame to the visual frame of its corners (pi about y).
R_ARUCO_VISUAL = np.diag([-1.0, 1.0, -1.0])
R_ARUCO_VISUAL.flags.writeable = False

#: Fiducial marker frames of :class:`FiducialDesign`.
FIDUCIAL_FRAMES = ("visual", "aruco")


@dataclass(frozen=True)
class FiducialDesign:
    """A printed square fiducial (module docstring).

    Attributes
    ----------
    dictionary : str
        A dictionary of :data:`stereo6d.fiducial.DICTIONARIES`.
    marker_id : int
    side_m : float, m
        Side of the black square.
    margin_cells : int
        White margin around it, in cells (the dictionary's bits plus its black border span
        ``markerSize + 2`` cells across the square).
    frame : {"visual", "aruco"}
        The carrying frame: the corners' visual frame (the face looks along -z) or OpenCV's marker
        frame (the face looks along +z).
    texture_px_per_cell : int
        Texture resolution (per cell of the ArUco marker).
    refinement : str
        How its detected corners are refined (:data:`stereo6d.fiducial.REFINEMENTS`).
    layout : {"square", "discs"}
        The ArUco marker whose corners are the points, or the disc board whose discs' centres are
        (:mod:`stereo6d.disc_marker`; ``side_m`` between the centres, the board's margin instead of
        ``margin_cells``).
    """

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 7
    side_m: float = 0.08
    margin_cells: int = 1
    frame: str = "visual"
    texture_px_per_cell: int = 64
    refinement: str = "subpix"
    layout: str = "square"

    def __post_init__(self) -> None:
        FiducialSpec(self.dictionary, self.marker_id, self.side_m, self.layout)
        if self.refinement not in REFINEMENTS:
            raise ConfigError(f"FiducialDesign.refinement: expected one of {list(REFINEMENTS)}, got {self.refinement!r}")
        if self.frame not in FIDUCIAL_FRAMES:
            raise ConfigError(f"FiducialDesign.frame: expected one of {list(FIDUCIAL_FRAMES)}, got {self.frame!r}")
        if not (isinstance(self.margin_cells, int) and self.margin_cells >= 1):
            raise ConfigError(f"FiducialDesign.margin_cells: expected an integer >= 1, got {self.margin_cells!r}")

    @property
    def cells(self) -> int:
        """Cells across the black square (bits and black border)."""
        return int(cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary]).markerSize) + 2

    @property
    def R_frame_aruco(self) -> np.ndarray:
        """Orientation (3, 3) of OpenCV's marker frame in the carrying frame."""
        return R_ARUCO_VISUAL.T if self.frame == "visual" else np.eye(3)

    @property
    def P_marker(self) -> np.ndarray:
        """Corners (4, 3) [m] in OpenCV's order, in the carrying frame."""
        return fiducial_points(self.side_m) @ self.R_frame_aruco.T

    @property
    def half_extent_m(self) -> float:
        """Half the side [m] of the printed image (:meth:`texture`)."""
        if self.layout == "discs":
            return BOARD_HALF_EXTENT * self.side_m
        return 0.5 * self.side_m * (self.cells + 2 * self.margin_cells) / self.cells

    @property
    def reach_m(self) -> float:
        """How far [m] the marker's image extends beyond its points (the white margin)."""
        return self.half_extent_m - 0.5 * self.side_m

    def texture(self) -> np.ndarray:
        """The printed image (n, n) uint8: the marker and its white margin, or the disc board."""
        k = self.texture_px_per_cell
        if self.layout == "discs":
            return disc_board_image(self.dictionary, self.marker_id, k * self.cells / ARUCO_SIDE)
        image = marker_image(self.dictionary, self.marker_id, k * self.cells)
        m = k * self.margin_cells
        return cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_CONSTANT, value=255)


def sphere_centroid_bias_px(f_px: float, radius_m: float, distance_m: float, off_axis_rad: float) -> float:
    """Distance [px] between the centre of a sphere's image (an ellipse) and the projection of the
    sphere's centre, for a camera of focal length ``f_px``: the ellipse spans
    ``f tan(theta -+ alpha)`` with ``sin(alpha) = r / d``, so the bias is
    ``f (tan(theta + alpha) + tan(theta - alpha)) / 2 - f tan(theta)``."""
    alpha = np.arcsin(radius_m / distance_m)
    th = off_axis_rad
    return float(f_px * (0.5 * (np.tan(th + alpha) + np.tan(th - alpha)) - np.tan(th)))


def create_quad(client, half_x: float, half_y: float, z: float, rgba) -> int:
    """A visual rectangle of two triangles in the plane ``z`` of its frame, ``|x| <= half_x``,
    ``|y| <= half_y`` [m]. TinyRenderer scans every triangle's clipped bounding box and culls no
    back faces, so a quad costs a sixth of a box's pixels."""
    vertices = [[-half_x, -half_y, z], [half_x, -half_y, z], [half_x, half_y, z], [-half_x, half_y, z]]
    return client.createVisualShape(pybullet.GEOM_MESH, vertices=vertices, indices=[0, 1, 2, 0, 2, 3],
                                    normals=[[0.0, 0.0, 1.0]] * 4, rgbaColor=list(rgba))


def create_fiducial_body(client, design: FiducialDesign) -> int:
    """A static visual-only body: the textured square of ``design`` in the plane ``z = 0`` of its
    frame."""
    # PyBullet loads textures from files only
    fd, path = tempfile.mkstemp(suffix=".png")
    os.close(fd)
    try:
        cv2.imwrite(path, design.texture())
        texture = client.loadTexture(path)
    finally:
        os.unlink(path)
    H = design.half_extent_m
    corners_aruco = np.array([[-H, -H, 0.0], [H, -H, 0.0], [H, H, 0.0], [-H, H, 0.0]])
    # TinyRenderer's texture rows run bottom-up: texture (s, t) = ((x + H), (y + H)) / 2H in the
    # marker frame puts the image's top-left corner at (-H, H) (tested against the analytic projection)
    uvs = ((corners_aruco[:, :2] + H) / (2 * H)).tolist()
    R = design.R_frame_aruco
    shape = client.createVisualShape(pybullet.GEOM_MESH, vertices=(corners_aruco @ R.T).tolist(), indices=[0, 1, 2, 0, 2, 3],
                                     uvs=uvs, normals=[R[:, 2].tolist()] * 4, rgbaColor=[1.0, 1.0, 1.0, 1.0])
    body = client.createMultiBody(0.0, -1, shape)
    client.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1.0, 1.0, 1.0, 1.0])
    return body


def fiducial_settings(ee: FiducialDesign | None = None, target: FiducialDesign | None = None, refinement: str = "subpix",
                      layout: str = "square", **kw) -> WorldSettings:
    """The fiducial scene (module docstring): ``ee`` on the flange (default ``DICT_4X4_50`` id 7,
    8 cm, ``frame = "visual"``), ``target`` on the target (default id 11, 8 cm, ``frame = "aruco"``),
    the default markers printed as ``layout`` with their corners refined by ``refinement``, the
    end-effector marker frame 35 mm off the flange turned by pi about y; ``kw``: the other
    :class:`WorldSettings` fields."""
    ee = ee or FiducialDesign(marker_id=7, frame="visual", refinement=refinement, layout=layout)
    target = target or FiducialDesign(marker_id=11, frame="aruco", refinement=refinement, layout=layout)
    T_flange_ee = kw.pop("T_flange_ee", se3.make_T(R_ARUCO_VISUAL, [0.0, 0.0, 0.035]))
    return WorldSettings(ee_marker=ee, target_marker=target, T_flange_ee=T_flange_ee, **kw)


#: The scenes' marker kinds (the config key ``scene.marker``; :func:`scene_settings`): the spheres,
#: and printed fiducials by ``(refinement, layout)`` (:class:`FiducialDesign`).
FIDUCIAL_MARKERS = {"fiducial": ("subpix", "square"), "fiducial_ecc": ("ecc", "square"), "fiducial_contour": ("contour", "square"),
                    "fiducial_apriltag": ("apriltag", "square"), "fiducial_discs": ("subpix", "discs")}
MARKERS = ("spheres", *FIDUCIAL_MARKERS)


def scene_settings(marker: str = "spheres", target_half_side_m: float = 0.04) -> WorldSettings:
    """The studies' world with ``marker`` (one of :data:`MARKERS`) markers: the colour spheres, or the
    fiducials of :func:`fiducial_settings` (``"fiducial_ecc"``: their corners fitted whole;
    ``"fiducial_discs"``: disc boards, :mod:`stereo6d.disc_marker`); the target's square of half side
    ``target_half_side_m`` [m] (the spheres' centres, or half the fiducial's side); the
    end-effector's the default."""
    if marker == "spheres":
        return WorldSettings(target_marker=MarkerDesign(TARGET_COLOURS_RGB, half_side_m=target_half_side_m))
    if marker in FIDUCIAL_MARKERS:
        refinement, layout = FIDUCIAL_MARKERS[marker]
        return fiducial_settings(target=FiducialDesign(marker_id=11, side_m=2.0 * target_half_side_m, frame="aruco",
                                                       refinement=refinement, layout=layout),
                                 refinement=refinement, layout=layout)
    raise ConfigError(f"scene.marker: expected one of {list(MARKERS)}, got {marker!r}")


def create_marker_body(client, design: MarkerDesign | FiducialDesign) -> int:
    """A static visual-only multibody: the board as its base, one sphere link per point (or the
    fiducial's textured square)."""
    if isinstance(design, FiducialDesign):
        return create_fiducial_body(client, design)
    r, h = design.sphere_radius_m, design.half_side_m
    board = -1
    if design.board_gap_m > 0:
        board = create_quad(client, h + 1.5 * r, h + 1.5 * r, -r - design.board_gap_m, BOARD_RGBA)
    spheres = [client.createVisualShape(pybullet.GEOM_SPHERE, radius=r, rgbaColor=[*c, 1.0]) for c in design.colours_rgb]
    n = len(spheres)
    return client.createMultiBody(
        baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=board,
        linkMasses=[0.0] * n, linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=spheres,
        linkPositions=design.P_marker.tolist(), linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
        linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n, linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
        linkParentIndices=[0] * n, linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[[0.0, 0.0, 1.0]] * n,
    )


def set_body_pose(client, body: int, T_w_body: np.ndarray) -> None:
    """Teleport a body's base frame to ``T_w_body`` (4, 4)."""
    # pinocchio's position and quaternion (x, y, z, w) in one call, ~3 us against scipy's ~30 us; not
    # pin.Quaternion(R): eigenpy 3.13 keeps the copy it makes of a C-ordered R, 72 bytes a call
    xyz_quat = pin.SE3ToXYZQUAT(pin.SE3(T_w_body)).tolist()
    client.resetBasePositionAndOrientation(body, xyz_quat[:3], xyz_quat[3:])


@contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence the process's stdout at the file-descriptor level: PyBullet's C core prints its
    command line (``argv[0]=``) on every connection, into the output of every study."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        # C stdio buffers a pipe or file: flush it into /dev/null before restoring, or it reaches the
        # real stdout at exit
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class WorldSettings:
    """Scene and physics settings.

    Attributes
    ----------
    physics_dt : float, s
        Physics time step (1 ms or finer).
    gravity : (3,) m/s^2, world frame
    ee_marker, target_marker : MarkerDesign or FiducialDesign
        Both of one kind; two fiducials of one dictionary with different ids.
    T_flange_ee : (4, 4)
        Pose of the end-effector marker frame in the flange frame.
    low_poly_visuals : bool
        Draw the arm with its collision meshes (see :mod:`sim.robot`).
    joint_damping : float, N m s/rad
    """

    physics_dt: float = 1e-3
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    ee_marker: MarkerDesign | FiducialDesign = field(default_factory=lambda: MarkerDesign(EE_COLOURS_RGB))
    target_marker: MarkerDesign | FiducialDesign = field(default_factory=lambda: MarkerDesign(TARGET_COLOURS_RGB))
    T_flange_ee: np.ndarray = field(default_factory=lambda: se3.make_T(np.eye(3), [0.0, 0.0, 0.035]))
    low_poly_visuals: bool = True
    joint_damping: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 < self.physics_dt <= 1e-3):
            raise ConfigError(f"physics_dt: expected a step in (0, 1e-3] s (1 kHz or finer), got {self.physics_dt}")
        object.__setattr__(self, "T_flange_ee", as_transform(self.T_flange_ee, "T_flange_ee"))
        ee, target = self.ee_marker, self.target_marker
        if type(ee) is not type(target):
            raise ConfigError(f"WorldSettings: expected markers of one kind, got {type(ee).__name__} and {type(target).__name__}")
        if isinstance(ee, FiducialDesign) and (ee.dictionary != target.dictionary or ee.marker_id == target.marker_id):
            raise ConfigError(f"WorldSettings: expected fiducials of one dictionary with different ids, got "
                              f"{ee.dictionary}:{ee.marker_id} and {target.dictionary}:{target.marker_id}")
        if isinstance(ee, FiducialDesign) and (ee.refinement, ee.layout) != (target.refinement, target.layout):
            # one detector finds both
            raise ConfigError(f"WorldSettings: expected fiducials of one corner refinement and layout, got "
                              f"{ee.refinement!r}, {ee.layout!r} and {target.refinement!r}, {target.layout!r}")


class World:
    """The simulated arm and the rendered scene, each in its own PyBullet DIRECT client (never the
    global one; see the module docstring).

    Parameters
    ----------
    settings : WorldSettings

    Attributes
    ----------
    physics : BulletClient
        Simulates the arm (gravity, ``physics_dt``); changes of dynamics go here.
    client : BulletClient
        The scene that is rendered (never stepped).
    arm : sim.robot.Arm
        The simulated arm (in ``physics``).
    scene_arm : sim.robot.Arm
        Its kinematic copy in ``client``, posed by :meth:`place_arm`.
    ee_body, target_body : int
        The markers' bodies (in ``client``).
    occluders : list of int
        Bodies added by :meth:`add_box`.
    occluder_boxes : list of (T_b_box (4, 4), half extents (3,) [m], rgba (4,))
        What :meth:`add_box` was given, in order (to build the same scene elsewhere).
    """

    def __init__(self, settings: WorldSettings = WorldSettings()):
        self.settings = settings
        with _quiet_stdout():
            self.physics = BulletClient(connection_mode=pybullet.DIRECT)
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self.physics.setGravity(*settings.gravity)
        self.physics.setTimeStep(settings.physics_dt)
        self.arm = Arm(self.physics, low_poly_visuals=settings.low_poly_visuals,
                       joint_damping=settings.joint_damping, shapes=False)
        c = self.client
        # the markers first: see the module docstring (drawing order)
        self.ee_body = create_marker_body(c, settings.ee_marker)
        self.target_body = create_marker_body(c, settings.target_marker)
        self.scene_arm = Arm(c, low_poly_visuals=settings.low_poly_visuals)
        self.occluders: list[int] = []
        self.occluder_boxes: list[tuple] = []
        self._substeps = 1
        self._substeps_of: dict[int, int] = {}
        self._placed: dict[int, np.ndarray] = {}  # marker body -> the read-only pose it was last placed at
        # the shapes that can be left out of a rendering: (body, link, colour) of the scene arm's visual
        # shapes (show_arm_links), of each sphere marker's spheres (show_marker_points) and board
        # (show_marker_board), and whether each is drawn
        self._visuals = {"arm": [(self.scene_arm.body, v[1], list(v[7])) for v in c.getVisualShapeData(self.scene_arm.body)]}
        for name, body, design in (("ee", self.ee_body, settings.ee_marker), ("target", self.target_body, settings.target_marker)):
            self._visuals[name] = (sorted((body, v[1], list(v[7])) for v in c.getVisualShapeData(body) if v[1] >= 0)
                                   if isinstance(design, MarkerDesign) else [])
            # a sphere marker's board: its base's visual shape (show_marker_board)
            self._visuals[f"{name}_board"] = [(body, v[1], list(v[7])) for v in c.getVisualShapeData(body)
                                              if v[1] == -1 and isinstance(design, MarkerDesign)]
        self._shown = {group: [True] * len(shapes) for group, shapes in self._visuals.items()}
        self._change_visual = c.changeVisualShape  # made once: the client makes the call anew at each attribute look-up
        self._step = self.physics.stepSimulation
        self._closed = False

    def set_substeps(self, k: int) -> None:
        """Make each :meth:`step` call ``k`` internal substeps of ``physics_dt`` (``k`` is 1 or a
        value of :meth:`substeps`). Set it before the velocity targets: PyBullet bounds a motor's
        impulse by its force times the time step current when the target is set."""
        if k != self._substeps:
            if k != 1 and self.substeps(k) != k:
                raise ConfigError(f"World.set_substeps: expected 1 or a count from World.substeps, got {k!r}")
            # back to 1: no substeps at all (numSubSteps 0), the state of a new world
            self.physics.setPhysicsEngineParameter(fixedTimeStep=k * self.settings.physics_dt, numSubSteps=k if k > 1 else 0)
            self._substeps = k

    def step(self) -> None:
        """One ``stepSimulation`` call: the substeps of :meth:`set_substeps` (1 by default). Torques
        last for one call."""
        self._step()

    def substeps(self, n: int) -> int:
        """Substeps ``k`` per :meth:`step` call to advance ``n`` physics steps in ``n / k`` calls:
        ``n``, or 1 where substeps would not give bitwise the trajectory of single steps (see the
        module docstring)."""
        k = self._substeps_of.get(n)
        if k is None:
            dt = self.settings.physics_dt
            exact = (n * dt) / n == dt and (n * dt) / dt == n
            k = self._substeps_of[n] = int(n) if n > 1 and exact and self.settings.joint_damping == 0.0 else 1
        return k

    def place_arm(self, q: np.ndarray) -> None:
        """Pose the scene's copy of the arm at joint positions ``q`` (n,) [rad], before rendering."""
        self.scene_arm.reset(q)

    def arm_link_boxes(self) -> np.ndarray:
        """World-frame bounding boxes (L, 2, 3) [m] (least then greatest corner) of the scene arm's
        links that have a visual shape, in the order of :meth:`show_arm_links`, at the pose of the
        last :meth:`place_arm` (each box holds its link's collision mesh, which is also its visual
        one with ``low_poly_visuals``, else a box around the collision shape only)."""
        aabb = self.client.getAABB
        return np.array([aabb(body, link) for body, link, _ in self._visuals["arm"]])

    def show_arm_links(self, shown: list[bool] | None = None) -> None:
        """Draw the scene arm's links where ``shown`` (L,) is True (default all) and leave the others
        out of the rendered images (TinyRenderer skips a shape of zero opacity); only the changes
        are sent."""
        self._show("arm", shown)

    def show_marker_points(self, name: str, shown: list[bool] | None = None) -> None:
        """Draw the spheres of marker ``name`` (``"ee"`` or ``"target"``) where ``shown`` (N,), in
        point order, is True (default all) and leave the others out, as :meth:`show_arm_links`; a
        fiducial marker has no spheres (its ``shown`` is empty)."""
        self._show(name, shown)

    def show_marker_board(self, name: str, shown: bool = True) -> None:
        """Draw the board of sphere marker ``name`` (``"ee"`` or ``"target"``) or leave it out, as
        :meth:`show_arm_links` (a marker without a board, or a fiducial, has none to show)."""
        self._show(f"{name}_board", [shown] * len(self._shown[f"{name}_board"]))

    def _show(self, group: str, shown: list[bool] | None) -> None:
        now = self._shown[group]
        for k, want in enumerate([True] * len(now) if shown is None else shown):
            if want != now[k]:
                body, link, rgba = self._visuals[group][k]
                self._change_visual(body, link, rgbaColor=rgba if want else [*rgba[:3], 0.0])
                now[k] = want

    def T_b_ee(self) -> np.ndarray:
        """Pose (4, 4) of the end-effector marker frame (origin at the marker centre)."""
        return self.arm.T_b_flange() @ self.settings.T_flange_ee

    def place_markers(self, T_b_ee: np.ndarray, T_b_target: np.ndarray) -> None:
        """Move the end-effector marker to ``T_b_ee`` (4, 4) (where :meth:`T_b_ee` says the flange
        carries it) and the target to ``T_b_target`` (4, 4), before rendering (a marker already at the
        same read-only pose array is left alone: move the markers through this method only)."""
        for body, T in ((self.ee_body, T_b_ee), (self.target_body, T_b_target)):
            if self._placed.get(body) is not T:
                set_body_pose(self.client, body, T)
                self._placed[body] = T if not T.flags.writeable else None

    def add_box(self, T_b_box: np.ndarray, half_extents_m, rgba=OCCLUDER_RGBA) -> int:
        """A static visual-only box (an occluder) at ``T_b_box`` (4, 4), half extents (3,) [m]."""
        T_b_box = as_transform(T_b_box, "T_b_box")
        half_extents_m, rgba = tuple(as_array(half_extents_m, "half_extents_m", (3,))), tuple(rgba)
        vs = self.client.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents_m), rgbaColor=list(rgba))
        body = self.client.createMultiBody(0.0, -1, vs)
        set_body_pose(self.client, body, T_b_box)
        self.occluders.append(body)
        self.occluder_boxes.append((T_b_box, half_extents_m, rgba))
        return body

    def remove_occluders(self) -> None:
        """Remove the bodies of :meth:`add_box` from the scene."""
        for body in self.occluders:
            self.client.removeBody(body)
        self.occluders.clear()
        self.occluder_boxes.clear()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Disconnect both clients (idempotent)."""
        if not self._closed:
            self._closed = True
            self.client.disconnect()
            self.physics.disconnect()
