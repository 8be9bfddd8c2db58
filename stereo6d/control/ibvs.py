"""Classical image-based visual servoing (IBVS) of point features: monocular eye-in-hand and stacked
stereo eye-to-hand.

The law (Chaumette & Hutchinson, "Visual servo control, Part I", IEEE RAM 2006, Eq. 4-6; Corke,
*Robotics, Vision and Control*, §15.2; the lecture's ``nu = lambda J^+ (p_d - p)``)::

    u = -lambda L_hat^+ (s - s*)

``s`` stacks the pixels ``u1, v1, u2, v2, ...`` of every view, ``L_hat`` (2N x 6 per view) is the
interaction matrix evaluated at the CURRENT features, the DESIRED ones, or the MEAN of both matrices
(``L_hat = (L(s, Z) + L(s*, Z*)) / 2``, Chaumette & Hutchinson §IV-A), with depths that are the TRUE
ones (from a ground-truth provider, not possible in practice; Corke's default), a CONSTANT guess,
the DESIRED depths ``Z*``, or ESTIMATED by triangulating with the nominal stereo rig (stereo only).
The inverse is the Moore-Penrose pseudo-inverse or damped least squares
``L^T (L L^T + mu^2 I)^-1`` (Nakamura & Hanafusa 1986), both through one SVD.

Eye-in-hand (one camera): ``u = (v_c, w_c)`` is the camera twist in its own frame and
``ds/dt = L u`` with :func:`stereo6d.features.point_interaction_matrix`. Its sampled form with
``dt = 1`` is Corke's ``T_c <- T_c exp(-lambda L^+ e)``.

Eye-to-hand (stereo rig, method.md §0 and Eq. 4 of Cai et al., IROS 2014): ``u = (v_ctrl, w)`` is
the end-effector command of :class:`stereo6d.plants.CommandKind` ``EE_TWIST``: the velocity of the
marker centroid and the angular velocity, both in the robot base frame ``b``. For camera ``k`` the
body twist about the camera origin, in the camera frame, is ``M_k u`` with::

    M_k = [[R_k_b, [c_k]x R_k_b],
           [0,     R_k_b      ]]

(``c_k``: the centroid in camera k; ``R_k_b``: the camera's orientation w.r.t. the base), and the
stacked Jacobian is ``J_x = [L_l M_l; L_r M_r]`` (16 x 6 for 4 points), the paper's ``J_x = L_x M``.
The controller is uncalibrated in the paper's sense: it knows only the *nominal* rig (intrinsics,
``T_cl_cr``) and an *assumed* ``R_b_cl``. The centroid ``c_k`` comes from the same depths as
``L_hat``: the points back-projected at those depths with the nominal intrinsics (for ESTIMATED:
the points triangulated with the nominal rig).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from statistics import fmean

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.features import interaction_matrices, point_interaction_matrix
from stereo6d.linalg import cross3
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput
from stereo6d.stereo import StereoRig

#: Singular values below this fraction of the largest count as zero in the pseudo-inverse
#: (the default cut of ``numpy.linalg.pinv``).
PINV_RCOND = 1e-15


class InteractionMatrix(Enum):
    """Where the interaction matrix ``L_hat`` is evaluated."""

    CURRENT = "current"  # L(s, Z): Corke's default
    DESIRED = "desired"  # L(s*, Z*), constant
    MEAN = "mean"  # (L(s, Z) + L(s*, Z*)) / 2


class DepthMode(Enum):
    """Which point depths enter ``L_hat``."""

    TRUE = "true"  # ground truth from the plant (simulation only)
    CONSTANT = "constant"  # one guessed depth for every point
    DESIRED = "desired"  # the depths at the goal, Z*
    ESTIMATED = "estimated"  # triangulated with the nominal stereo rig (stereo only)


class Solver(Enum):
    """How ``L_hat`` is inverted."""

    PSEUDO_INVERSE = "pseudo_inverse"
    DAMPED_LEAST_SQUARES = "damped_least_squares"


def ibvs_velocity(J: np.ndarray, e: np.ndarray, gain: float, solver: Solver, damping: float = 0.0) -> tuple[np.ndarray, float]:
    """The classical IBVS command ``u = -gain J^+ e`` and the condition number of ``J``.

    Parameters
    ----------
    J : (M, 6)
        Interaction matrix (or ``J_x = L M``), px per unit twist.
    e : (M,) px
        Feature error ``s - s*``.
    gain : float, 1/s
        ``lambda``.
    solver : Solver
        ``PSEUDO_INVERSE``: ``J^+ = V diag(1/sigma) U^T`` (singular values below
        :data:`PINV_RCOND` ``* sigma_max`` dropped). ``DAMPED_LEAST_SQUARES``:
        ``J^T (J J^T + mu^2 I)^-1 = V diag(sigma / (sigma^2 + mu^2)) U^T``.
    damping : float
        ``mu`` (same units as ``J``), for damped least squares.

    Returns
    -------
    u : (6,)
        Command twist.
    cond : float
        ``sigma_max / sigma_min`` of ``J`` (inf when rank-deficient).
    """
    u, cond = ibvs_velocity_batch(np.asarray(J, float)[None], np.asarray(e, float)[None], np.array([gain]), solver, np.array([damping]))
    return u[0], float(cond[0])


def ibvs_velocity_batch(J: np.ndarray, e: np.ndarray, gain: np.ndarray, solver: Solver, damping: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ibvs_velocity` of a batch through one batched SVD: ``J`` (n, M, 6), ``e`` (n, M) px,
    ``gain`` (n,) 1/s, ``damping`` (n,); returns ``u`` (n, 6) and ``cond`` (n,)."""
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    s_max, s_min = S[:, 0], S[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(s_min > 0, s_max / s_min, np.inf)
        if solver is Solver.DAMPED_LEAST_SQUARES:
            S_inv = S / (S * S + (damping * damping)[:, None])
        else:
            S_inv = np.where(S > PINV_RCOND * s_max[:, None], 1.0 / np.maximum(S, np.finfo(float).tiny), 0.0)
    # u = -gain V diag(S_inv) U^T e, as row-vector products (e U) and (.) Vt
    eU = np.einsum("nm,nmk->nk", e, U)
    return np.einsum("nk,nkj->nj", eU * (-gain[:, None] * S_inv), Vt), cond


def stereo_twist_map(R_c_b: np.ndarray, c_c: np.ndarray) -> np.ndarray:
    """``M`` (6, 6): the end-effector command (centroid velocity, angular velocity; base frame) to the
    body twist about the camera origin, in the camera frame (the input of the eye-to-hand ``L``).

    ``v_c = R_c_b v + [c_c]x R_c_b w``, ``w_c = R_c_b w``, since a body point ``P`` moves with
    ``v + w x (P - c)``.

    Parameters
    ----------
    R_c_b : (3, 3)
        Orientation of the base frame in the camera frame (the nominal one in the controller).
    c_c : (3,) m
        The control point (marker centroid) in the camera frame.
    """
    return stereo_twist_maps(np.asarray(R_c_b, float), np.asarray(c_c, float))


def stereo_twist_maps(R_c_b: np.ndarray, c_c: np.ndarray) -> np.ndarray:
    """:func:`stereo_twist_map` over leading batch axes: ``M`` (..., 6, 6) of ``R_c_b`` (..., 3, 3) and
    ``c_c`` (..., 3) [m]."""
    shape = np.broadcast_shapes(R_c_b.shape[:-2], c_c.shape[:-1])
    M = np.zeros(shape + (6, 6))
    M[..., :3, :3] = R_c_b
    M[..., :3, 3:] = np.swapaxes(cross3(c_c[..., None, :], np.swapaxes(R_c_b, -1, -2)), -1, -2)  # [c]x R, column by column
    M[..., 3:, 3:] = R_c_b
    return M


def stereo_interaction_matrix(uv: np.ndarray, Z: np.ndarray, P: np.ndarray, intrinsics: np.ndarray, R_c_b: np.ndarray) -> np.ndarray:
    """The stacked eye-to-hand ``J_x = [L_l M_l; L_r M_r]`` (..., V 2N, 6) over leading batch axes.

    Parameters
    ----------
    uv : (..., V, N, 2) px
        Pixels per view.
    Z : (..., V, N) m
        Their depths (positive).
    P : (..., V, N, 3) m
        The points in each camera (the centroid of the twist map: :func:`stereo_twist_map`).
    intrinsics : (..., V, 4) px
        Nominal ``(fx, fy, cx, cy)`` per view.
    R_c_b : (..., V, 3, 3)
        Nominal orientation of the base frame in each camera.
    """
    L = interaction_matrices(uv, Z, intrinsics, eye_to_hand=True)  # (..., V, 2N, 6)
    M = stereo_twist_maps(R_c_b, P.mean(axis=-2))  # (..., V, 6, 6)
    J = np.matmul(L, M)
    return J.reshape(*J.shape[:-3], J.shape[-3] * J.shape[-2], 6)


@dataclass(frozen=True)
class IBVS:
    """Classical IBVS as a controller (state in, state out; stateless here).

    Build it with :meth:`eye_in_hand` or :meth:`eye_to_hand_stereo`.

    Attributes
    ----------
    cameras : tuple of PinholeCamera
        Nominal intrinsics, one per view (``(camera,)`` or ``(left, right)``).
    uv_desired : tuple of (N, 2) px
        Desired pixels ``s*`` per view.
    gain : float, 1/s
        ``lambda`` (> 0).
    interaction : InteractionMatrix
    depth : DepthMode
    solver : Solver
    damping : float
        ``mu`` for damped least squares [px/m, px/rad].
    Z_constant : float or None, m
        The guess for ``DepthMode.CONSTANT``.
    Z_desired : (n_views, N) m or None
        Depths at the goal, for ``DepthMode.DESIRED`` and, with ``DepthMode.TRUE``, for the
        DESIRED/MEAN matrix.
    depth_provider : callable or None
        ``() -> (n_views, N)`` true current depths [m] (e.g. ``plant.depths``), for ``DepthMode.TRUE``.
    nominal_rig : StereoRig or None
        Eye-to-hand only: the rig the controller believes (triangulation, ``R_cr_cl``).
    T_b_cl_nominal : (4, 4) or None
        Eye-to-hand only: the assumed left-camera pose in the base frame (only its rotation is used).
    """

    cameras: tuple[PinholeCamera, ...]
    uv_desired: tuple[np.ndarray, ...]
    gain: float = 0.1
    interaction: InteractionMatrix = InteractionMatrix.CURRENT
    depth: DepthMode = DepthMode.TRUE
    solver: Solver = Solver.PSEUDO_INVERSE
    damping: float = 0.0
    Z_constant: float | None = None
    Z_desired: np.ndarray | None = None
    depth_provider: Callable[[], np.ndarray] | None = None
    nominal_rig: StereoRig | None = None
    T_b_cl_nominal: np.ndarray | None = None
    _R_c_b: tuple[np.ndarray, ...] = field(init=False, repr=False)
    _R_c_b_stack: np.ndarray | None = field(init=False, repr=False, default=None)
    _intrinsics: np.ndarray | None = field(init=False, repr=False, default=None)
    _L_desired: np.ndarray | None = field(init=False, repr=False)
    _s_desired: np.ndarray = field(init=False, repr=False)

    @classmethod
    def eye_in_hand(cls, camera: PinholeCamera, uv_desired: np.ndarray, **params) -> "IBVS":
        """Monocular eye-in-hand IBVS; command: the camera twist (``CommandKind.CAMERA_TWIST``).

        Parameters
        ----------
        camera : PinholeCamera
            Nominal intrinsics.
        uv_desired : (N, 2) px
        **params
            The other attributes; ``Z_desired`` may be (N,), ``depth_provider`` may return (N,).
        """
        if params.get("Z_desired") is not None:
            params["Z_desired"] = np.reshape(np.asarray(params["Z_desired"], float), (1, -1))
        provider = params.get("depth_provider")
        if provider is not None:
            params["depth_provider"] = lambda: np.asarray(provider(), dtype=float).reshape(1, -1)
        return cls((camera,), (uv_desired,), **params)

    @classmethod
    def eye_to_hand_stereo(
        cls, nominal_rig: StereoRig, T_b_cl_nominal: np.ndarray, uv_desired_l: np.ndarray, uv_desired_r: np.ndarray, **params
    ) -> "IBVS":
        """Stacked stereo eye-to-hand IBVS; command: ``CommandKind.EE_TWIST`` in the base frame.

        Parameters
        ----------
        nominal_rig : StereoRig
        T_b_cl_nominal : (4, 4)
            Assumed left-camera pose in the base frame.
        uv_desired_l, uv_desired_r : (N, 2) px
        **params
            The other attributes; ``Z_desired`` (2, N), ``depth_provider`` returning (2, N).
        """
        return cls(
            (nominal_rig.left, nominal_rig.right),
            (uv_desired_l, uv_desired_r),
            nominal_rig=nominal_rig,
            T_b_cl_nominal=T_b_cl_nominal,
            **params,
        )

    def __post_init__(self) -> None:
        n_views = len(self.cameras)
        if n_views not in (1, 2) or len(self.uv_desired) != n_views:
            raise ConfigError(f"IBVS: expected 1 or 2 cameras and as many desired views, got {n_views} and {len(self.uv_desired)}")
        uv_d = tuple(as_array(uv, f"uv_desired[{k}]", (None, 2)) for k, uv in enumerate(self.uv_desired))
        n = uv_d[0].shape[0]
        if n < 3 or any(uv.shape[0] != n for uv in uv_d):
            raise ConfigError(f"uv_desired: expected >= 3 points, the same number in every view, got {[uv.shape[0] for uv in uv_d]}")
        object.__setattr__(self, "uv_desired", uv_d)
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ConfigError(f"gain: expected a positive number [1/s], got {self.gain}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ConfigError(f"damping: expected >= 0, got {self.damping}")
        for name, enum in (("interaction", InteractionMatrix), ("depth", DepthMode), ("solver", Solver)):
            if not isinstance(getattr(self, name), enum):
                raise ConfigError(f"{name}: expected a {enum.__name__}, got {getattr(self, name)!r}")
        eye_to_hand = self.nominal_rig is not None
        if eye_to_hand != (n_views == 2) or (self.T_b_cl_nominal is None) == eye_to_hand:
            raise ConfigError("IBVS: a stereo (eye-to-hand) controller needs nominal_rig and T_b_cl_nominal, a monocular one neither")
        if self.depth is DepthMode.TRUE and self.depth_provider is None:
            raise ConfigError("depth: DepthMode.TRUE needs a depth_provider (e.g. plant.depths)")
        if self.depth is DepthMode.CONSTANT and not (self.Z_constant is not None and np.isfinite(self.Z_constant) and self.Z_constant > 0):
            raise ConfigError(f"Z_constant: DepthMode.CONSTANT needs a positive depth [m], got {self.Z_constant}")
        if self.depth is DepthMode.ESTIMATED and not eye_to_hand:
            raise ConfigError("depth: DepthMode.ESTIMATED triangulates, so it needs two cameras; got a monocular controller")
        needs_Z_desired = self.depth is DepthMode.DESIRED or (
            self.depth is DepthMode.TRUE and self.interaction is not InteractionMatrix.CURRENT
        )
        if needs_Z_desired:
            if self.Z_desired is None:
                raise ConfigError(f"Z_desired: needed by depth={self.depth.value}, interaction={self.interaction.value}; got None")
            object.__setattr__(self, "Z_desired", as_array(self.Z_desired, "Z_desired", (n_views, n)))
        if eye_to_hand:
            R_b_cl = as_transform(self.T_b_cl_nominal, "T_b_cl_nominal")[:3, :3]
            R_cl_b = R_b_cl.T
            object.__setattr__(self, "_R_c_b", (R_cl_b, self.nominal_rig.T_cr_cl[:3, :3] @ R_cl_b))
            object.__setattr__(self, "_R_c_b_stack", np.stack(self._R_c_b))
            object.__setattr__(self, "_intrinsics", np.stack([cam.intrinsics for cam in self.cameras]))
        else:
            object.__setattr__(self, "_R_c_b", ())
        object.__setattr__(self, "_s_desired", np.concatenate([uv.ravel() for uv in uv_d]))
        L_d = None
        if self.interaction is not InteractionMatrix.CURRENT:
            L_d = self._jacobian(uv_d, self._depths(uv_d, desired=True))
        object.__setattr__(self, "_L_desired", L_d)

    @property
    def command_kind(self) -> CommandKind:
        return CommandKind.EE_TWIST if self.nominal_rig is not None else CommandKind.CAMERA_TWIST

    def _depths(self, uvs: Sequence[np.ndarray], desired: bool) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """Depths (n_views, N) for the features ``uvs`` and, eye-to-hand, the points (N, 3) per camera."""
        n = uvs[0].shape[0]
        P_ks = None
        if self.depth is DepthMode.ESTIMATED:
            P_cl = self.nominal_rig.triangulate(uvs[0], uvs[1])
            P_ks = [P_cl, se3.transform_points(self.nominal_rig.T_cr_cl, P_cl)]
            return np.stack([P[:, 2] for P in P_ks]), P_ks
        if self.depth is DepthMode.CONSTANT:
            Z = np.full((len(uvs), n), float(self.Z_constant))
        elif self.depth is DepthMode.DESIRED or desired:
            Z = self.Z_desired
        else:
            Z = as_array(self.depth_provider(), "depth_provider()", (len(uvs), n))
        return Z, P_ks

    def _jacobian(self, uvs: Sequence[np.ndarray], depths: tuple[np.ndarray, list | None]) -> np.ndarray:
        """Stacked ``L_hat`` (eye-in-hand, 2N x 6) or ``J_x = [L_l M_l; L_r M_r]`` (eye-to-hand, 4N x 6)."""
        Z, P_ks = depths
        if self.nominal_rig is None:
            return point_interaction_matrix(uvs[0], Z[0], self.cameras[0])
        P = np.stack([P_ks[k] if P_ks is not None else cam.back_project(uv, Z[k]) for k, (uv, cam) in enumerate(zip(uvs, self.cameras))])
        return stereo_interaction_matrix(np.stack(uvs), Z, P, self._intrinsics, self._R_c_b_stack)

    def initial_state(self, obs: Observation, joints: JointState | None) -> None:
        """IBVS keeps no state."""
        return None

    def step(self, state: None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One control step: ``u = -lambda L_hat^+ (s - s*)``.

        Parameters
        ----------
        state : None
        obs : Observation
            ``views`` as many as cameras; every point must be measured (finite pixels), else
            :class:`~stereo6d.errors.DegenerateGeometryError` (the runner reports FEATURES_LOST).
        joints : ignored
        t, dt : float, s
            Unused: the command is a velocity; the plant holds it for ``dt``.

        Returns
        -------
        ControlOutput
            ``command`` (6,) (camera twist or EE twist, see the module docstring); log ``cond``
            (condition number of ``L_hat``), ``depth_mean_m`` (mean depth used, current features).
        """
        uvs = [require_visible_pixels(v, f"views[{k}]") for k, v in enumerate(obs.views[: len(self.cameras)])]
        e = np.concatenate(uvs, axis=None) - self._s_desired
        J, depth_mean, _ = self.interaction_at(uvs)
        u, cond = ibvs_velocity(J, e, self.gain, self.solver, self.damping)
        return ControlOutput(u, None, {"cond": cond, "depth_mean_m": depth_mean})

    def interaction_at(self, uvs: Sequence[np.ndarray]) -> tuple[np.ndarray, float, tuple[np.ndarray, list | None] | None]:
        """``L_hat`` (eye-in-hand, 2N x 6) or ``J_x`` (eye-to-hand, 4N x 6) for the current pixels
        ``uvs`` (one (N, 2) array per view) as :attr:`interaction` says, the mean depth [m] of the
        first view it used, and the current depths ``(Z (n_views, N) m, points (N, 3) m per camera or
        None)`` (None for the DESIRED matrix, which uses none)."""
        if self.interaction is InteractionMatrix.DESIRED:
            return self._L_desired, float(np.mean(self.Z_desired)) if self.Z_desired is not None else float("nan"), None
        depths = self._depths(uvs, desired=False)
        # fmean on plain floats: np.mean's overhead on a handful of depths is ~10x the sum
        J, depth_mean = self._jacobian(uvs, depths), fmean(depths[0].ravel().tolist())
        if self.interaction is InteractionMatrix.MEAN:
            J = 0.5 * (J + self._L_desired)
        return J, depth_mean, depths
