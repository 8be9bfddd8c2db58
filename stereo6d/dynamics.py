"""Rigid-body dynamics and kinematics of the arm, behind one small wrapper of pinocchio.

The model is built from the same URDF as the simulated arm (by default the xArm6 of ``pybullet_data``,
``xarm/xarm6_robot.urdf``), so the controller's nominal model and the simulator agree up to the
payload and the parameter guess the experiment chooses.

Equations (method.md §3)::

    H(q) q_ddot + C(q, q_dot) q_dot + g(q) = tau = Y(q, q_dot, q_ddot) Theta

with ``Theta`` (10 n,) pinocchio's dynamic parameters, per link ``(m, m c_x, m c_y, m c_z, I_xx,
I_xy, I_yy, I_xz, I_yz, I_zz)`` in the joint frame (inertia about the joint origin), and the
Slotine-Li regressor ``Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta = H q_ddot_r + C(q, q_dot) q_dot_r + g``.

Frames: ``b`` the robot base (pinocchio's universe), ``flange`` the last link, ``ee`` the marker
frame rigidly attached to the flange at ``T_flange_marker``. Twists and geometric Jacobians are
``(v, omega)`` with ``v`` the velocity of the marker origin and ``omega`` the angular velocity, both
in the base frame (pinocchio's ``LOCAL_WORLD_ALIGNED``).

References: Slotine & Li, "On the adaptive control of robot manipulators", IJRR 1987; Carpentier et
al., "The Pinocchio C++ library", SII 2019.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError, DegenerateGeometryError

#: Number of inertial parameters per link in ``Theta``.
PARAMS_PER_LINK = 10

_MARKER_FRAME = "stereo6d_marker"


def default_xarm6_urdf() -> str:
    """Path of ``xarm/xarm6_robot.urdf`` inside the installed ``pybullet_data`` package.

    The package is located with :func:`importlib.util.find_spec`, so neither ``pybullet`` nor
    ``pybullet_data`` is imported.

    Returns
    -------
    str
        Absolute path of the URDF file.

    Raises
    ------
    ConfigError
        ``pybullet_data`` is not installed or holds no xArm6 URDF.
    """
    return package_file("pybullet_data", "xarm/xarm6_robot.urdf", "default_xarm6_urdf", "the pybullet_data package")


def package_file(package: str, relative: str, who: str, what: str) -> str:
    """Absolute path of the file ``relative`` inside the installed ``package``, found without
    importing it; :class:`ConfigError` naming ``who`` when ``what`` (the package, as the message
    names it) or the file is not there."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(f"{who}: expected {what} to be installed, found none")
    path = Path(next(iter(spec.submodule_search_locations))) / relative
    if not path.is_file():
        raise ConfigError(f"{who}: expected the file {path}, found none")
    return str(path)


@dataclass(frozen=True)
class Payload:
    """A rigid body bolted to the flange (a point mass when ``inertia_com`` is zero).

    Attributes
    ----------
    mass : float, kg
    p_flange_com : (3,) m
        Centre of mass in the flange frame.
    inertia_com : (3, 3) kg m^2
        Rotational inertia about the centre of mass, flange axes.
    """

    mass: float
    p_flange_com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia_com: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        if not (np.isfinite(self.mass) and self.mass >= 0.0):
            raise ConfigError(f"Payload.mass: expected a finite value >= 0 kg, got {self.mass}")
        object.__setattr__(self, "p_flange_com", as_array(self.p_flange_com, "Payload.p_flange_com", (3,)))
        inertia = as_array(self.inertia_com, "Payload.inertia_com", (3, 3))
        if not np.allclose(inertia, inertia.T) or np.linalg.eigvalsh(inertia).min() < -1e-12:
            raise ConfigError("Payload.inertia_com: expected a symmetric positive semi-definite matrix")
        object.__setattr__(self, "inertia_com", inertia)


class ArmDynamics:
    """Fixed-base serial arm: inverse/forward dynamics, regressors and marker-frame kinematics.

    Holds one pinocchio ``Model`` (never modified after construction) and its ``Data`` (scratch
    memory, overwritten by every call). Build it with :func:`load_arm`; derive a heavier "true" arm
    with :meth:`with_payload`.

    Attributes
    ----------
    model : pinocchio.Model
    n_joints : int
    joint_names : tuple of str
    q_lower, q_upper : (n,) rad
        Joint position limits from the URDF.
    v_max : (n,) rad/s
        Joint velocity limits from the URDF.
    tau_max : (n,) N m
        Joint torque limits (URDF ``effort``).
    T_flange_marker : (4, 4)
        Pose of the marker frame in the flange frame.
    """

    def __init__(self, model: pin.Model, flange_frame: str, T_flange_marker: np.ndarray) -> None:
        if model.nq != model.nv:
            raise ConfigError(f"ArmDynamics: expected a model with nq == nv (revolute/prismatic), got {model.nq}, {model.nv}")
        if not model.existFrame(flange_frame):
            raise ConfigError(f"ArmDynamics: expected a frame named {flange_frame!r} in the model, found none")
        self.T_flange_marker = as_transform(T_flange_marker, "T_flange_marker")
        self._urdf_model = pin.Model(model)
        model = pin.Model(model)
        if model.existFrame(_MARKER_FRAME):
            raise ConfigError(f"ArmDynamics: the model already has a frame named {_MARKER_FRAME!r}")
        flange = model.frames[model.getFrameId(flange_frame)]
        placement = flange.placement * pin.SE3(self.T_flange_marker)
        self._marker_id = model.addFrame(
            pin.Frame(_MARKER_FRAME, flange.parentJoint, model.getFrameId(flange_frame), placement, pin.FrameType.OP_FRAME)
        )
        self.model = model
        self._data = model.createData()
        self._model_2g = pin.Model(model)
        self._model_2g.gravity = pin.Motion(2.0 * model.gravity.vector)
        self._data_2g = self._model_2g.createData()
        self._flange_frame = flange_frame
        self.n_joints = model.nv
        self.joint_names = tuple(model.names[1:])
        self.q_lower = np.array(model.lowerPositionLimit)
        self.q_upper = np.array(model.upperPositionLimit)
        self.v_max = np.array(model.velocityLimit)
        self.tau_max = np.array(model.effortLimit)
        self._zeros = np.zeros(self.n_joints)

    # ----------------------------------------------------------------- parameters and variants
    @property
    def theta(self) -> np.ndarray:
        """Inertial parameter vector ``Theta`` (10 n,) of this model, link by link in joint order."""
        return np.concatenate(
            [self.model.inertias[j].toDynamicParameters() for j in range(1, self.model.njoints)]
        )

    @property
    def n_params(self) -> int:
        """Length of ``Theta``: ``10 * n_joints``."""
        return PARAMS_PER_LINK * self.n_joints

    def with_payload(self, payload: Payload) -> ArmDynamics:
        """A copy of this arm with ``payload`` rigidly added to the flange's link.

        Parameters
        ----------
        payload : Payload
            Mass, centre of mass and inertia in the flange frame.

        Returns
        -------
        ArmDynamics
            Same kinematics and marker frame, inertia of the last link increased.
        """
        model = pin.Model(self._urdf_model)
        flange = model.frames[model.getFrameId(self._flange_frame)]
        body = pin.Inertia(float(payload.mass), payload.p_flange_com, payload.inertia_com)
        model.inertias[flange.parentJoint] = model.inertias[flange.parentJoint] + flange.placement.act(body)
        return ArmDynamics(model, self._flange_frame, self.T_flange_marker)

    def with_marker_frame(self, T_flange_marker: np.ndarray) -> ArmDynamics:
        """A copy of this arm whose marker frame is ``T_flange_marker`` (4, 4), the pose of the new
        marker frame in the flange frame (same inertias, so the same regressor and ``Theta``)."""
        return ArmDynamics(pin.Model(self._urdf_model), self._flange_frame, T_flange_marker)

    # ----------------------------------------------------------------------------- dynamics
    def _q_v_a(self, q, q_dot=None, q_ddot=None):
        n = self.n_joints
        out = [as_array(q, "q", (n,))]
        if q_dot is not None:
            out.append(as_array(q_dot, "q_dot", (n,)))
        if q_ddot is not None:
            out.append(as_array(q_ddot, "q_ddot", (n,)))
        return out

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``H(q)`` (n, n) [kg m^2], symmetric (pinocchio ``crba``)."""
        (q,) = self._q_v_a(q)
        H = pin.crba(self.model, self._data, q)
        return np.triu(H) + np.triu(H, 1).T

    def mass_matrix_of(self, q: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Joint-space inertia (n, n) that the parameter vector ``theta`` (10 n,) implies at ``q`` (n,).

        Column ``i`` is ``[Y(q, 0, e_i) - Y(q, 0, 0)] theta``; ``theta`` need not be physically
        consistent (an estimate is not).
        """
        (q,) = self._q_v_a(q)
        theta = as_array(theta, "theta", (self.n_params,))
        gravity = self._regressor(q, self._zeros, self._zeros) @ theta
        eye = np.eye(self.n_joints)
        H = np.column_stack([self._regressor(q, self._zeros, eye[i]) @ theta - gravity for i in range(self.n_joints)])
        return 0.5 * (H + H.T)

    def coriolis_matrix(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal matrix ``C(q, q_dot)`` (n, n) with ``H_dot - 2 C`` skew-symmetric
        (pinocchio ``computeCoriolisMatrix``, the Christoffel-symbol factorisation)."""
        q, v = self._q_v_a(q, q_dot)
        return pin.computeCoriolisMatrix(self.model, self._data, q, v).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity ``g(q)`` (n,) [N m]."""
        (q,) = self._q_v_a(q)
        return pin.computeGeneralizedGravity(self.model, self._data, q).copy()

    def inverse_dynamics(self, q: np.ndarray, q_dot: np.ndarray, q_ddot: np.ndarray) -> np.ndarray:
        """``tau = H q_ddot + C q_dot + g`` (n,) [N m] (pinocchio ``rnea``)."""
        q, v, a = self._q_v_a(q, q_dot, q_ddot)
        return pin.rnea(self.model, self._data, q, v, a).copy()

    def forward_dynamics(self, q: np.ndarray, q_dot: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``q_ddot = H^-1 (tau - C q_dot - g)`` (n,) [rad/s^2] (pinocchio ``aba``).

        Parameters
        ----------
        q : (n,) rad
        q_dot : (n,) rad/s
        tau : (n,) N m
        """
        q, v = self._q_v_a(q, q_dot)
        tau = as_array(tau, "tau", (self.n_joints,))
        return pin.aba(self.model, self._data, q, v, tau).copy()

    def _regressor(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        # pinocchio returns a view of its Data buffer: copy before the next call overwrites it
        return pin.computeJointTorqueRegressor(self.model, self._data, q, v, a).copy()

    def regressor(self, q: np.ndarray, q_dot: np.ndarray, q_ddot: np.ndarray) -> np.ndarray:
        """Joint torque regressor ``Y(q, q_dot, q_ddot)`` (n, 10 n): ``Y Theta = rnea(q, q_dot, q_ddot)``.

        Parameters
        ----------
        q : (n,) rad
        q_dot : (n,) rad/s
        q_ddot : (n,) rad/s^2
        """
        q, v, a = self._q_v_a(q, q_dot, q_ddot)
        return self._regressor(q, v, a)

    def slotine_li_regressor(
        self, q: np.ndarray, q_dot: np.ndarray, q_dot_r: np.ndarray, q_ddot_r: np.ndarray
    ) -> np.ndarray:
        """Slotine-Li regressor ``Y_r`` (n, 10 n) with ``Y_r Theta = H q_ddot_r + C(q, q_dot) q_dot_r + g``.

        ``Y(q, v, 0) Theta - g = C(q, v) v`` is a quadratic form in ``v`` whose symmetric bilinear
        form is ``C(q, v) w`` (pinocchio's ``C`` is the Christoffel factorisation, so
        ``C(q, v) w = C(q, w) v``). Polarisation then gives::

            Y_r = Y(q, (q_dot + q_dot_r)/2, q_ddot_r) - Y(q, (q_dot - q_dot_r)/2, 0) + Y(q, 0, 0)

        computed with two regressor calls, the first on a copy of the model with doubled gravity
        (``Y`` is linear in the gravity vector) so that it also supplies ``Y(q, 0, 0)``.

        which equals method.md §3's four-call form
        ``1/2 [Y(q, q_dot + q_dot_r, 2 q_ddot_r) - Y(q, q_dot, 0) - Y(q, q_dot_r, 0)] + 1.5 Y(q, 0, 0)``
        (both checked against ``crba``, ``computeCoriolisMatrix`` and ``computeGeneralizedGravity``).

        Parameters
        ----------
        q : (n,) rad
        q_dot : (n,) rad/s, measured joint velocity.
        q_dot_r : (n,) rad/s, reference velocity.
        q_ddot_r : (n,) rad/s^2, reference acceleration.

        Returns
        -------
        (n, 10 n) array.
        """
        q, v, a = self._q_v_a(q, q_dot, q_ddot_r)
        w = as_array(q_dot_r, "q_dot_r", (self.n_joints,))
        return self._slotine_li_regressor(q, v, w, a)

    def _slotine_li_regressor(self, q, v, w, a):
        mean = 0.5 * (v + w)
        return self._slotine_li_regressor_halves(q, mean, v - mean, a)

    def _slotine_li_regressor_halves(self, q, mean, half_diff, a):
        # Y_r from (v + w) / 2 and (v - w) / 2, for a caller that has v - w at hand (one numpy call
        # less). Gravity enters rnea as a base acceleration, so the regressor is linear in it: the
        # doubled-gravity copy supplies Y(q, 0, 0) inside the first call (two calls instead of three)
        y_first = pin.computeJointTorqueRegressor(self._model_2g, self._data_2g, q, mean, a)
        return y_first - pin.computeJointTorqueRegressor(self.model, self._data, q, half_diff, self._zeros)

    # --------------------------------------------------------------------------- kinematics
    def marker_pose(self, q: np.ndarray) -> np.ndarray:
        """Forward kinematics ``T_b_marker(q)`` (4, 4): pose of the marker frame in the base frame."""
        (q,) = self._q_v_a(q)
        pin.framesForwardKinematics(self.model, self._data, q)
        return self._data.oMf[self._marker_id].homogeneous.copy()

    def joint_origin(self, q: np.ndarray, index: int) -> np.ndarray:
        """Position (3,) [m, base frame] of joint ``index``'s origin (0: the first joint) at ``q``."""
        if not (isinstance(index, int) and 0 <= index < self.n_joints):
            raise ConfigError(f"joint_origin: index: expected an integer in [0, {self.n_joints}), got {index!r}")
        (q,) = self._q_v_a(q)
        pin.forwardKinematics(self.model, self._data, q)
        return self._data.oMi[index + 1].translation.copy()

    def marker_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian ``J_R(q)`` (6, n) of the marker frame: ``(v, omega) = J_R q_dot`` with
        ``v`` the velocity of the marker origin and ``omega`` the angular velocity, both in the base
        frame [m/rad, 1] (pinocchio ``LOCAL_WORLD_ALIGNED``)."""
        (q,) = self._q_v_a(q)
        return pin.computeFrameJacobian(self.model, self._data, q, self._marker_id, pin.LOCAL_WORLD_ALIGNED).copy()

    def marker_jacobian_and_rate(self, q: np.ndarray, q_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``J_R(q)`` (6, n) and its time derivative ``J_R_dot(q, q_dot)`` (6, n), same frames as
        :meth:`marker_jacobian`, so that the marker's twist acceleration is ``J_R q_ddot + J_R_dot q_dot``."""
        q, v = self._q_v_a(q, q_dot)
        return self._marker_jacobian_and_rate(q, v)

    def inverse_kinematics(self, T_b_marker: np.ndarray, q0: np.ndarray, *, tol_m: float = 1e-6, tol_rad: float = 1e-6,
                           max_iter: int = 200, damping: float = 1e-3) -> np.ndarray:
        """Joint positions ``q`` (n,) [rad] inside the joint limits with ``marker_pose(q) = T_b_marker``,
        by damped Gauss-Newton from ``q0`` (n,): ``q <- clip(q + J^T (J J^T + mu^2 I)^-1 e)`` with
        ``e = (p* - p, log(R* R^T))`` (base frame, the :meth:`marker_jacobian` convention) and
        ``mu = damping``.

        Raises
        ------
        DegenerateGeometryError
            No solution within ``tol_m`` / ``tol_rad`` in ``max_iter`` iterations (unreachable, or a
            limit in the way from ``q0``).
        """
        T_goal = as_transform(T_b_marker, "T_b_marker")
        q = np.clip(np.asarray(q0, float).copy(), self.q_lower, self.q_upper)
        for _ in range(max_iter):
            T = self.marker_pose(q)
            e = np.concatenate([T_goal[:3, 3] - T[:3, 3], pin.log3(T_goal[:3, :3] @ T[:3, :3].T)])
            if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad:
                return q
            J = self.marker_jacobian(q)
            q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e), self.q_lower, self.q_upper)
        raise DegenerateGeometryError(f"inverse_kinematics: no joint positions within tolerance in {max_iter} iterations "
                                      f"(position error {np.linalg.norm(e[:3]):.3g} m, rotation {np.linalg.norm(e[3:]):.3g} rad)")

    def _marker_jacobian_and_rate(self, q, v):
        model, data = self.model, self._data
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        pin.updateFramePlacement(model, data, self._marker_id)
        J = pin.getFrameJacobian(model, data, self._marker_id, pin.LOCAL_WORLD_ALIGNED)
        J_dot = pin.getFrameJacobianTimeVariation(model, data, self._marker_id, pin.LOCAL_WORLD_ALIGNED)
        return J, J_dot


def load_arm(
    urdf_path: str,
    T_flange_marker: np.ndarray | None = None,
    *,
    flange_frame: str = "link6",
    payload: Payload | None = None,
) -> ArmDynamics:
    """Build the arm model from a URDF file.

    Parameters
    ----------
    urdf_path : str
        URDF of a fixed-base serial arm (the simulator's, e.g. :func:`default_xarm6_urdf`).
    T_flange_marker : (4, 4), optional
        Pose of the marker frame in the flange frame; identity by default.
    flange_frame : str
        Name of the last link (``link6`` on the xArm6).
    payload : Payload, optional
        Extra rigid body on the flange (builds a "true" arm heavier than the controller's model).

    Returns
    -------
    ArmDynamics

    Raises
    ------
    ConfigError
        Missing file or frame.
    """
    if not Path(urdf_path).is_file():
        raise ConfigError(f"load_arm: expected a URDF file at {urdf_path}, found none")
    arm = ArmDynamics(
        pin.buildModelFromUrdf(str(urdf_path)), flange_frame, np.eye(4) if T_flange_marker is None else T_flange_marker
    )
    return arm if payload is None else arm.with_payload(payload)
