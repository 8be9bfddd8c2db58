"""The simulated arm: the xArm6 of ``pybullet_data`` (standing in for the paper's Stäubli TX90) with
its URDF inertias, under torque or joint-velocity control.

* Torque mode: PyBullet's default joint motors (velocity servos) are switched off (VELOCITY_CONTROL
  with force 0), so the commanded torque, clipped to the URDF ``effort``, is all that drives a joint.
* Velocity mode: PyBullet's joint velocity servo, its force bounded by the URDF ``effort``.
* Joint limits: PyBullet enforces the URDF position limits as unilateral constraints.
* Link and joint damping are zero by default, so the simulated dynamics are exactly the URDF's
  (the pinocchio model of :mod:`stereo6d.dynamics` built from the same file; tested).
* The URDF is loaded through :func:`simulation_urdf`: the xArm6 file's ``link2`` and ``link3``
  inertias are not physically realisable (principal moments break the triangle inequality) and
  PyBullet would zero them; the copy lifts them minimally. ``Arm.urdf_path`` names that copy.
* ``low_poly_visuals``: the arm is drawn with its own convex collision meshes (about 2.8k triangles
  instead of 50k), which makes CPU rendering several times cheaper; physics is unchanged.
* ``shapes=False``: the arm without visual and collision shapes, for a client that only simulates
  it: with the inertias read from the file the dynamics are bitwise those of the arm with shapes
  (tested), and a physics step skips the links' bounding boxes.
* Substeps: with ``stepSimulation`` calls of ``n`` internal substeps (``numSubSteps``, time step
  ``n dt``) set first, ``set_velocity(dq, substeps=n)`` bounds each motor's force by ``tau_max`` in
  every substep: PyBullet limits a motor's impulse per substep by its force times the time step
  current when the target is set, so the force is passed as ``tau_max / n`` (bitwise the trajectory
  of ``n`` single steps; tested). Torques hold over all the substeps of a call.
"""

from __future__ import annotations

import functools
import os
import tempfile
from xml.etree import ElementTree

import numpy as np
import pybullet

from stereo6d.checks import as_array
from stereo6d.dynamics import default_xarm6_urdf
from stereo6d.errors import ConfigError

#: Unsaturated link colours (RGBA), so that no arm pixel can pass for a marker colour.
ARM_GREYS = ((0.55, 0.55, 0.55, 1.0), (0.75, 0.75, 0.75, 1.0))


#: Added to the principal moments of a link whose URDF inertia breaks the triangle inequality, beyond
#: the least amount that restores it [kg m^2].
INERTIA_MARGIN = 1e-5


def realisable_inertia(I_com: np.ndarray) -> np.ndarray:
    """The nearest physically realisable inertia tensor (3, 3) [kg m^2] of ``I_com`` (3, 3): when its
    principal moments ``e0 <= e1 <= e2`` break the triangle inequality ``e0 + e1 >= e2``, add
    ``delta I`` with ``delta = e2 - e0 - e1 + INERTIA_MARGIN`` (principal axes unchanged); else return
    it unchanged. PyBullet silently zeroes such tensors (the xArm6 URDF's ``link2`` and ``link3``)."""
    e = np.linalg.eigvalsh(I_com)
    excess = e[2] - e[0] - e[1]
    return I_com if excess <= 0 else I_com + (excess + INERTIA_MARGIN) * np.eye(3)


_INERTIA_KEYS = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


@functools.lru_cache(maxsize=None)
def simulation_urdf(urdf_path: str, low_poly_visuals: bool, shapes: bool = True) -> str:
    """The URDF the simulator loads, derived from ``urdf_path`` and written once per process to a
    temporary directory: every inertia made realisable (:func:`realisable_inertia`), mesh paths made
    absolute, and with ``low_poly_visuals`` the visual meshes replaced by the collision meshes;
    without ``shapes``, no visual and no collision elements at all (same kinematics and inertias).
    Build the controller's dynamics model from this file to match the simulated arm exactly.

    Returns
    -------
    str, the path of the copy.
    """
    root = os.path.dirname(urdf_path)
    tree = ElementTree.parse(urdf_path)
    for inertia in tree.getroot().iter("inertia"):
        xx, xy, xz, yy, yz, zz = (float(inertia.get(k)) for k in _INERTIA_KEYS)
        I = realisable_inertia(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
        for k, v in zip(_INERTIA_KEYS, (I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2])):
            inertia.set(k, repr(float(v)))
    collision = {link.get("name"): link.find("collision/geometry/mesh") for link in tree.getroot().iter("link")}
    for link in tree.getroot().iter("link"):
        mesh = link.find("visual/geometry/mesh")
        if low_poly_visuals and mesh is not None and collision.get(link.get("name")) is not None:
            mesh.set("filename", collision[link.get("name")].get("filename"))
    for mesh in tree.getroot().iter("mesh"):
        mesh.set("filename", mesh.get("filename").replace("package://", root + "/"))
    if not shapes:
        for link in tree.getroot().iter("link"):
            for element in link.findall("visual") + link.findall("collision"):
                link.remove(element)
    suffix = "_low_poly" if low_poly_visuals else "_sim"
    name = os.path.basename(urdf_path).replace(".urdf", suffix + ("" if shapes else "_no_shapes") + ".urdf")
    path = os.path.join(tempfile.mkdtemp(prefix="stereo6d_urdf_"), name)
    tree.write(path)
    return path


def _clip(x: np.ndarray, bound: np.ndarray) -> list[float]:
    """``x`` (n,) clipped to ``[-bound, bound]`` (``bound`` (2, n): its negation, then itself), as a
    list (``np.minimum`` of ``np.maximum``: half the cost of ``np.clip`` for a handful of joints; NaN
    stays NaN)."""
    return np.minimum(np.maximum(x, bound[0]), bound[1]).tolist()


class Arm:
    """A fixed-base serial arm in a PyBullet world (base frame ``b`` = world).

    Parameters
    ----------
    client : pybullet_utils.bullet_client.BulletClient
    urdf_path : str, optional
        Defaults to ``xarm/xarm6_robot.urdf`` of ``pybullet_data``.
    flange_link : str
        Name of the last link.
    low_poly_visuals : bool
        Draw the arm with its collision meshes (see module docstring).
    joint_damping : float, N m s/rad
        Viscous joint damping (0: the URDF rigid-body dynamics only).
    shapes : bool
        Load the visual and collision shapes (False: an arm for simulation only, never rendered).

    Attributes
    ----------
    urdf_path : str
        The file with shapes (:func:`simulation_urdf`), same kinematics and inertias as the one
        loaded; build dynamics models from it.
    flange_link : str
    n_joints : int
    q_lower, q_upper : (n,) rad
    tau_max : (n,) N m
    v_max : (n,) rad/s
    """

    def __init__(self, client, urdf_path: str | None = None, *, flange_link: str = "link6",
                 low_poly_visuals: bool = True, joint_damping: float = 0.0, shapes: bool = True):
        self.client = client
        path = urdf_path or default_xarm6_urdf()
        self.urdf_path = simulation_urdf(path, low_poly_visuals)
        self.body = client.loadURDF(simulation_urdf(path, low_poly_visuals, shapes), useFixedBase=True,
                                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        infos = [client.getJointInfo(self.body, j) for j in range(client.getNumJoints(self.body))]
        self.joints = [i[0] for i in infos if i[2] == pybullet.JOINT_REVOLUTE]
        links = {i[12].decode(): i[0] for i in infos}
        if flange_link not in links:
            raise ConfigError(f"Arm: expected a link named {flange_link!r}, found {sorted(links)}")
        self.flange, self.flange_link = links[flange_link], flange_link
        self.n_joints = len(self.joints)
        self.q_lower = np.array([infos[j][8] for j in self.joints])
        self.q_upper = np.array([infos[j][9] for j in self.joints])
        self.tau_max = np.array([infos[j][10] for j in self.joints])
        self.v_max = np.array([infos[j][11] for j in self.joints])
        self._tau_bounds, self._v_bounds = np.stack([-self.tau_max, self.tau_max]), np.stack([-self.v_max, self.v_max])
        self._motor_forces = {1: self.tau_max.tolist()}  # substeps -> force bounds
        self._at_rest = [[0.0]] * self.n_joints  # joint velocities of reset() (PyBullet only reads them)
        for k, link in enumerate([-1, *range(len(infos))]):
            client.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=joint_damping)
            if shapes:
                client.changeVisualShape(self.body, link, rgbaColor=ARM_GREYS[k % 2])
        # bound once: BulletClient builds a new partial at every attribute access (~2 us a call)
        self._motor_control = client.setJointMotorControlArray
        self._reset_joints = client.resetJointStatesMultiDof
        self._joint_states = client.getJointStates
        self._link_state = client.getLinkState
        self._matrix = client.getMatrixFromQuaternion
        self.torque_mode()

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Teleport the joints to ``q`` (n,) [rad] with velocities ``dq`` (n,) [rad/s] (default 0)."""
        q = as_array(q, "q", (self.n_joints,)).tolist()
        dq = self._at_rest if dq is None else [[x] for x in as_array(dq, "dq", (self.n_joints,)).tolist()]
        self._reset_joints(self.body, self.joints, [[x] for x in q], dq)

    def torque_mode(self) -> None:
        """Switch PyBullet's default velocity motors off (force 0): torques drive the joints alone."""
        self.client.setJointMotorControlArray(self.body, self.joints, pybullet.VELOCITY_CONTROL,
                                              targetVelocities=[0.0] * self.n_joints, forces=[0.0] * self.n_joints)

    def set_torque(self, tau: np.ndarray) -> None:
        """Torques ``tau`` (n,) [N m], clipped to ``±tau_max``, for the next physics step."""
        forces = _clip(tau, self._tau_bounds)
        self._motor_control(self.body, self.joints, pybullet.TORQUE_CONTROL, forces=forces)

    def set_velocity(self, dq: np.ndarray, substeps: int = 1) -> None:
        """Joint velocity servo targets ``dq`` (n,) [rad/s], clipped to ``±v_max``; motor force bounded
        by ``tau_max`` in each substep when the client's ``stepSimulation`` calls are already set to
        ``substeps`` internal substeps (see the module docstring). Holds until changed."""
        forces = self._motor_forces.get(substeps)
        if forces is None:
            forces = self._motor_forces[substeps] = (self.tau_max / substeps).tolist()
        self._motor_control(self.body, self.joints, pybullet.VELOCITY_CONTROL,
                            targetVelocities=_clip(dq, self._v_bounds), forces=forces)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions ``q`` (n,) [rad] and velocities ``dq`` (n,) [rad/s]."""
        states = self._joint_states(self.body, self.joints)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def T_b_flange(self) -> np.ndarray:
        """Pose (4, 4) of the flange link frame (the URDF link frame, not its centre of mass)."""
        state = self._link_state(self.body, self.flange, computeForwardKinematics=True)
        (x, y, z), m = state[4], self._matrix(state[5])
        # one array from a nested list: a quarter of the cost of filling a 4x4 block by block
        return np.array([[m[0], m[1], m[2], x], [m[3], m[4], m[5], y], [m[6], m[7], m[8], z],
                         [0.0, 0.0, 0.0, 1.0]])
