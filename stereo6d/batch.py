"""Batched Monte Carlo: the trials of a set stepped together through the ideal eye-to-hand plant.

The single-trial runner (:func:`stereo6d.runner.run`) steps one trial through Python; a Monte Carlo
repeats the same small computation on hundreds of trials. Here the state of every trial is an array
with a leading trial axis and one control step is a few array operations for all unfinished trials
(the finished ones are masked out), with the runner's stopping rules applied per trial. Vision runs
at every control step (the trial sets' loop), without latency.

API::

    outcomes = stereo6d.trials.run_trials_batched([(trial_set, index), ...], method, options, traces=False)

gives one :class:`stereo6d.trials.TrialOutcome` per item, in order, whose CSV row (status, steps,
final errors, distances, ...) equals :func:`stereo6d.trials.run_trial`'s (tested per method); its
``result.trace`` holds the runner's trace columns when ``traces=True`` (else it is empty and
``T_true`` has the final pose only). The items may come from different trial sets (E2: one nominal
rig per trial) that share the eye-to-hand setup, the marker and the ``controller`` loop settings.

The laws are built from the single-trial controllers of the method's factory (so a batched law has
the same goal, options and validation), or from controllers the caller built (``controllers=``: a
PBVS with another marker model, say), then stepped on arrays:

* ``6d`` / ``6d-smc`` (:class:`SixDBatch`): ``W_s`` by :class:`stereo6d.visual_space.SpaceBatch`,
  ``J_img_hat^-1`` by :func:`stereo6d.visual_space.image_jacobian_inv`, the sliding surface of
  method.md §3 (kinematic form, ``J_R = I``);
* ``ibvs``, ``ibvs-est``, ``ibvs-mean`` (:class:`IBVSBatch`): stacked ``L M`` of :func:`stereo6d.features.interaction_matrices`
  and :func:`stereo6d.control.ibvs.stereo_twist_maps`, a batched SVD pseudo-inverse;
* ``ibvs-partitioned`` (:class:`PartitionedBatch`): the point part's ``J_x`` as ``ibvs``, the law of
  :func:`stereo6d.control.partitioned.stereo_partitioned_commands` (the single-trial controller's);
* ``pbvs`` (:class:`PBVSBatch`): triangulation, Kabsch through a batched SVD
  (:func:`stereo6d.control.pbvs.rigid_align_batch`), the ``lambda`` fraction of the remaining motion;
* ``2.5d`` (:class:`TwoHalfDBatch`): the functions of :mod:`stereo6d.control.two_half_d` that its
  single-trial controller runs on a batch of one (:func:`~stereo6d.control.two_half_d.measure_batch`,
  :func:`~stereo6d.control.two_half_d.two_half_d_commands`).

Methods without a batched law (plugins) and eye-in-hand sets run trial by trial
(:func:`stereo6d.trials.is_batched` says which path a set takes).

A trial whose law would raise :class:`~stereo6d.errors.DegenerateGeometryError` in the single-trial
path ends as there (``FEATURES_LOST`` when a feature is out of view, else ``SINGULAR``).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stereo6d import se3
from stereo6d.camera import MIN_DEPTH, project_points
from stereo6d.errors import ConfigError
from stereo6d.linalg import matvec, norm3, transform
from stereo6d.plants import marker_points_in_cameras
from stereo6d.runner import MAX_COMMAND, LoopSettings, Status, command_fault, logged_cond

#: Methods with a batched law (names of :data:`stereo6d.trials.METHODS`).
BATCHED_METHODS = ("6d", "6d-smc", "ibvs", "ibvs-est", "ibvs-mean", "ibvs-partitioned", "pbvs", "2.5d")


# ------------------------------------------------------------------------------------------ the plant
class EndEffectorBatch:
    """The ideal eye-to-hand plant (:class:`stereo6d.plants.FreeFlyingEndEffector`) of B trials.

    State: ``T_b_ee`` (B, 4, 4). Command: the marker centroid's velocity and the angular velocity in
    the base frame (B, 6), integrated exactly (``p_c <- p_c + v dt``, ``R <- exp(w dt) R``).

    Parameters
    ----------
    intrinsics : (B, 2, 4) px
        True ``(fx, fy, cx, cy)`` of the left and right cameras.
    size : (B, 2, 2) px
        Their ``(width, height)``.
    T_c_b : (B, 2, 4, 4)
        The base frame in the true left and right camera frames.
    P_ee : (N, 3) m
        Marker points in the end-effector frame.
    T_b_ee : (B, 4, 4)
        Initial poses.
    pixel_noise_px : float
    rngs : sequence of numpy.random.Generator or None
        One per trial, drawn from as :meth:`FreeFlyingEndEffector.observe` draws (left view, then
        right) when ``pixel_noise_px > 0``.
    p_b_cl : (B, 3) m, optional
        The true left camera's position in the base frame (default: from ``T_c_b``).
    """

    def __init__(self, intrinsics, size, T_c_b, P_ee, T_b_ee, pixel_noise_px: float = 0.0, rngs=None, p_b_cl=None):
        self.intrinsics = np.asarray(intrinsics, float)
        self.size = np.asarray(size, float)
        self.T_c_b = np.asarray(T_c_b, float)
        # the left camera's position in the base frame (the trial sets' T_b_cl, for the distances)
        self.o_cl_b = se3.inv(self.T_c_b[:, 0])[:, :3, 3] if p_b_cl is None else np.asarray(p_b_cl, float)
        self.P_ee = np.asarray(P_ee, float)
        self.c_ee = self.P_ee.mean(axis=0)
        self.T_b_ee = np.array(T_b_ee, float)
        self.pixel_noise_px = float(pixel_noise_px)
        self.rngs = rngs

    @property
    def n(self) -> int:
        return len(self.T_b_ee)

    def distances(self, index: np.ndarray) -> np.ndarray:
        """Distances (n,) [m] from the true left camera to the marker centroid of trials ``index``
        (the trial sets' ``*_distance_m``)."""
        T = self.T_b_ee[index]
        c = self.c_ee
        centroid = transform(T[:, :3, :3], T[:, :3, 3], c[None])[:, 0]
        return norm3(centroid - self.o_cl_b[index])

    def points_in_cameras(self, T_b_ee: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Marker points (n, 2, N, 3) [m] in the left and right true camera frames of trials ``index``."""
        return marker_points_in_cameras(self.T_c_b[index], T_b_ee, self.P_ee)

    def features_at(self, T_b_ee: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact pixels (n, 2, N, 2) and visibility (n, 2, N) with trials ``index`` at poses ``T_b_ee``."""
        return project_points(self.points_in_cameras(T_b_ee, index), self.intrinsics[index], self.size[index])

    def observe(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A frame of trials ``index``: pixels (n, 2, N, 2) (noisy when asked), visibility (n, 2, N),
        and the true points (n, 2, N, 3) [m] in both cameras."""
        P_c = self.points_in_cameras(self.T_b_ee[index], index)
        uv, visible = project_points(P_c, self.intrinsics[index], self.size[index])
        if self.pixel_noise_px > 0 and self.rngs is not None:
            n_points = self.P_ee.shape[0]
            for row, i in enumerate(index.tolist()):
                rng = self.rngs[i]
                for view in (0, 1):
                    uv[row, view] += rng.normal(0.0, self.pixel_noise_px, (n_points, 2))
        return uv, visible, P_c

    def apply(self, command: np.ndarray, dt: float, index: np.ndarray) -> None:
        """Hold ``command`` (n, 6) for ``dt`` [s] on trials ``index``; the arithmetic of
        :meth:`FreeFlyingEndEffector.apply`."""
        E = se3.exp_so3(command[:, 3:] * dt)
        T = self.T_b_ee[index]
        R = T[:, :3, :3]
        R_new = (E[:, :, 0, None] * R[:, None, 0, :] + E[:, :, 1, None] * R[:, None, 1, :]) + E[:, :, 2, None] * R[:, None, 2, :]
        c = self.c_ee
        D = R - R_new
        T[:, :3, 3] = (((T[:, :3, 3] + D[:, :, 0] * c[0]) + D[:, :, 1] * c[1]) + D[:, :, 2] * c[2]) + command[:, :3] * dt
        T[:, :3, :3] = R_new
        self.T_b_ee[index] = T


# -------------------------------------------------------------------------------------------- the laws
@dataclass
class LawStep:
    """One batched law step for n trials: ``command`` (n, 6), ``ok`` (n,) (False where the
    single-trial law raises DegenerateGeometryError), ``cond`` (n,) (None: the law inverts no
    matrix; the single-trial law then logs none) and per-step log columns."""

    command: np.ndarray
    ok: np.ndarray
    cond: np.ndarray | None
    log: dict[str, np.ndarray]


class SixDBatch:
    """The 6D laws (:class:`stereo6d.control.sixd.SixDController`, fixed goal) of B trials."""

    def __init__(self, controllers: Sequence):
        from stereo6d.control.sixd import SixDLaw
        from stereo6d.visual_space import SpaceBatch

        first = controllers[0]
        if any(c.trajectory is not None for c in controllers):
            raise ConfigError("batch: the 6D laws are batched for a fixed goal only")
        if any(c.law is not first.law for c in controllers):
            raise ConfigError("batch: expected one 6D law for every trial")
        self.sliding = first.law is SixDLaw.SLIDING_MODE
        self.space = SpaceBatch([c.space for c in controllers])
        self.R_hat_V_b = np.stack([c.R_hat_V_b for c in controllers])
        self.W_sd = np.stack([c.W_sd for c in controllers])
        self.gain = np.array([c.gain for c in controllers])
        self.max_linear = np.array([np.inf if c.max_linear_speed is None else c.max_linear_speed for c in controllers])
        self.max_angular = np.array([np.inf if c.max_angular_speed is None else c.max_angular_speed for c in controllers])
        n = len(controllers)
        self.previous = np.zeros((n, 6))  # the executed twist on a kinematic plant
        if self.sliding:
            self.smc = first.smc_gains
            if any(c.smc_gains != self.smc for c in controllers):
                raise ConfigError("batch: expected the same sliding-mode gains (and gain) for every trial")
            self.S0: np.ndarray | None = None  # S(t0), (B, 6) from the first step on
            self.elapsed = 0.0  # t - t0: the trials step together
            self.sigma = np.zeros((n, 6))

    def step(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray, dt: float) -> LawStep:
        from stereo6d.visual_space import image_jacobian_cond, image_jacobian_inv, visual_error

        W_s, _, ok = self.space.measure(uv[:, 0], uv[:, 1], index)
        theta = W_s[:, 3:]
        J_inv = image_jacobian_inv(theta, self.R_hat_V_b[index], self.space.rho[index])
        cos_beta = np.cos(theta[:, 1])
        cond = image_jacobian_cond(theta[:, 1])
        dW = visual_error(W_s, self.W_sd[index])
        log = {"W_s": W_s, "cos_beta_s": cos_beta, "cond": cond}
        if not self.sliding:
            u = matvec(J_inv, dW) * -self.gain[index, None]
        else:
            u, surface_log, ok_surface = self._sliding_step(index, theta, dW, J_inv, dt)
            ok &= ok_surface
            log.update(surface_log)
        log["dW"] = dW
        return LawStep(self._saturate(u, index), ok, cond, log)

    def _sliding_step(self, index, theta, dW, J_inv, dt):
        # velocity_step of stereo6d.control.sliding_mode with J_R = I: dW_dot = J_img_hat u_prev - 0
        from stereo6d.control.sliding_mode import SurfaceState, sliding_surface_step
        from stereo6d.visual_space import GIMBAL_COS_EPS, image_jacobian

        ok = np.abs(np.cos(theta[:, 1])) >= GIMBAL_COS_EPS  # image_jacobian raises at the singularity
        J = image_jacobian(np.where(ok[:, None], theta, 0.0), self.R_hat_V_b[index], self.space.rho[index, None, None])
        dW_dot = matvec(J, self.previous[index]) - 0.0
        zero = np.zeros_like(dW)
        state = SurfaceState(None if self.S0 is None else self.S0[index], self.elapsed, self.sigma[index])
        Wr_dot, _, new, log = sliding_surface_step(state, dW, dW_dot, zero, zero, dt, self.smc)
        if self.S0 is None:
            self.S0 = np.zeros((len(self.sigma), 6))
        self.S0[index] = new.S0 if new.S0 is not None else 0.0
        self.sigma[index] = new.sigma
        self.elapsed = new.elapsed
        return matvec(J_inv, Wr_dot), {"S": log.S, "S_d": log.S_d, "sigma": log.sigma}, ok

    def _saturate(self, u: np.ndarray, index: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore"):
            scale = np.minimum(1.0, np.minimum(self.max_linear[index] / np.maximum(np.linalg.norm(u[:, :3], axis=1), 1e-300),
                                               self.max_angular[index] / np.maximum(np.linalg.norm(u[:, 3:], axis=1), 1e-300)))
        return np.where((scale < 1.0)[:, None], u * scale[:, None], u)

    def applied(self, index: np.ndarray, command: np.ndarray) -> None:
        """The commands of trials ``index`` were applied (the next step's executed twist)."""
        self.previous[index] = command


class IBVSBatch:
    """Stacked stereo eye-to-hand IBVS (:class:`stereo6d.control.ibvs.IBVS`) of B trials."""

    def __init__(self, controllers: Sequence):
        from stereo6d.control.ibvs import DepthMode, InteractionMatrix

        first = controllers[0]
        for name in ("interaction", "depth", "solver"):
            if any(getattr(c, name) is not getattr(first, name) for c in controllers):
                raise ConfigError(f"batch: expected one IBVS {name} for every trial")
        if any(c.nominal_rig is None for c in controllers):
            raise ConfigError("batch: IBVS is batched for the eye-to-hand stereo setup only")
        self.interaction, self.depth, self.solver = first.interaction, first.depth, first.solver
        self.DepthMode, self.InteractionMatrix = DepthMode, InteractionMatrix
        self.intrinsics = np.stack([[cam.intrinsics for cam in c.cameras] for c in controllers])  # (B, 2, 4)
        self.R_c_b = np.stack([np.stack(c._R_c_b) for c in controllers])  # (B, 2, 3, 3)
        self.s_desired = np.stack([c._s_desired for c in controllers])
        self.gain = np.array([c.gain for c in controllers])
        self.damping = np.array([c.damping for c in controllers])
        self.Z_constant = np.array([np.nan if c.Z_constant is None else c.Z_constant for c in controllers])
        self.Z_desired = np.stack([c.Z_desired for c in controllers]) if first.Z_desired is not None else None
        self.L_desired = np.stack([c._L_desired for c in controllers]) if first._L_desired is not None else None
        if self.depth is DepthMode.ESTIMATED:
            from stereo6d.stereo import RigBatch

            self.rigs = RigBatch([c.nominal_rig for c in controllers])

    def point_jacobian(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray):
        """``J_x`` (n, 4N, 6) of trials ``index`` at pixels ``uv`` (n, 2, N, 2) as
        :meth:`stereo6d.control.ibvs.IBVS.interaction_at` builds it, whether it is defined (n,), the
        mean depth of the left view (n,) [m], and the current points (n, 2, N, 3) [m] in both
        (nominal) cameras, None for the DESIRED matrix. ``P_c`` (n, 2, N, 3) holds the true points
        (the TRUE depths)."""
        from stereo6d.control.ibvs import stereo_interaction_matrix

        n = len(index)
        ok = np.isfinite(uv).all(axis=(1, 2, 3))
        if self.interaction is self.InteractionMatrix.DESIRED:
            depth_mean = np.full(n, float(np.mean(self.Z_desired)) if self.Z_desired is not None else np.nan)
            return self.L_desired[index], ok, depth_mean, None
        if self.depth is self.DepthMode.ESTIMATED:
            P_cl, ok_t = self.rigs.triangulate(uv[:, 0], uv[:, 1], index)
            ok &= ok_t
            T_cr_cl = self.rigs.T_cr_cl[index]
            P_cr = transform(T_cr_cl[:, :3, :3], T_cr_cl[:, :3, 3], P_cl)
            P = np.stack([P_cl, P_cr], axis=1)  # (n, 2, N, 3)
            Z = P[..., 2]
        else:
            if self.depth is self.DepthMode.TRUE:
                Z = P_c[..., 2].copy()
            elif self.depth is self.DepthMode.CONSTANT:
                Z = np.broadcast_to(self.Z_constant[index, None, None], uv.shape[:3]).copy()
            else:
                Z = self.Z_desired[index].copy()
            with np.errstate(invalid="ignore"):
                ok &= (Z > MIN_DEPTH).all(axis=(1, 2))  # back_project's bound (the tighter one)
            f = self.intrinsics[index][:, :, None, :]
            with np.errstate(invalid="ignore"):
                xy = np.stack([(uv[..., 0] - f[..., 2]) / f[..., 0], (uv[..., 1] - f[..., 3]) / f[..., 1]], axis=-1)
            P = np.concatenate([xy * Z[..., None], Z[..., None]], axis=-1)
        with np.errstate(invalid="ignore"):
            ok &= (Z > 0).all(axis=(1, 2))
        Zs = np.where(ok[:, None, None], Z, 1.0)
        uvs = np.where(ok[:, None, None, None], uv, 0.0)
        Ps = np.where(ok[:, None, None, None], P, 0.0)
        J = stereo_interaction_matrix(uvs, Zs, Ps, self.intrinsics[index], self.R_c_b[index])
        if self.interaction is self.InteractionMatrix.MEAN:
            J = 0.5 * (J + self.L_desired[index])
        return J, ok, Z[:, 0].mean(axis=1), P

    def step(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray, dt: float) -> LawStep:
        from stereo6d.control.ibvs import ibvs_velocity_batch

        J, ok, depth_mean, _ = self.point_jacobian(index, uv, P_c)
        e = np.where(ok[:, None], uv.reshape(len(index), -1) - self.s_desired[index], 0.0)
        u, cond = ibvs_velocity_batch(J, e, self.gain[index], self.solver, self.damping[index])
        return LawStep(u, ok, cond, {"cond": cond, "depth_mean_m": depth_mean})

    def applied(self, index: np.ndarray, command: np.ndarray) -> None:
        """IBVS keeps no state."""


class PartitionedBatch:
    """XY/Z-partitioned stereo IBVS (:class:`stereo6d.control.partitioned.PartitionedIBVS`) of B
    trials: the point part's ``J_x`` by :class:`IBVSBatch`, the law by
    :func:`stereo6d.control.partitioned.stereo_partitioned_commands`."""

    def __init__(self, controllers: Sequence):
        self.pairs = np.array([c.pair for c in controllers])  # (B, 2): each trial's longest desired segment
        self.points = IBVSBatch([c.point for c in controllers])
        self.R_c_b_left = self.points.R_c_b[:, 0]  # the assumed left camera orientation
        self.theta_desired = np.array([c._theta_desired for c in controllers])
        self.log_sigma_desired = np.array([c._log_sigma_desired for c in controllers])
        if self.points.interaction is self.points.InteractionMatrix.DESIRED:  # the control point at the goal
            self.c_desired = np.stack([c.point.cameras[0].back_project(c.point.uv_desired[0], c.point.Z_desired[0]).mean(axis=0)
                                       for c in controllers])

    def step(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray, dt: float) -> LawStep:
        from stereo6d.control.partitioned import stereo_partitioned_commands

        points = self.points
        J, ok, depth_mean, P = points.point_jacobian(index, uv, P_c)
        c = self.c_desired[index] if P is None else np.where(ok[:, None], P[:, 0].mean(axis=1), 0.0)
        uv_ok = np.where(ok[:, None, None, None], uv, 0.0)
        e = np.where(ok[:, None], uv.reshape(len(index), -1) - points.s_desired[index], 0.0)
        n = len(index)
        u, cond, ok_law = np.zeros((n, 6)), np.zeros(n), np.zeros(n, bool)
        log = {"theta_z_error_rad": np.zeros(n), "log_sigma_ratio": np.zeros(n)}
        pairs = self.pairs[index]
        for pair in np.unique(pairs, axis=0):  # the trials of one segment together
            rows = np.flatnonzero((pairs == pair).all(axis=1))
            sub = index[rows]
            u[rows], cond[rows], sub_log, ok_law[rows] = stereo_partitioned_commands(
                J[rows], e[rows], uv_ok[rows, 0], (int(pair[0]), int(pair[1])), self.theta_desired[sub],
                self.log_sigma_desired[sub], points.gain[sub], points.solver, points.damping[sub], self.R_c_b_left[sub], c[rows])
            for key, value in sub_log.items():
                log[key][rows] = value
        return LawStep(u, ok & ok_law, cond, {"cond": cond, "depth_mean_m": depth_mean, **log})

    def applied(self, index: np.ndarray, command: np.ndarray) -> None:
        """The partitioned law keeps no state."""


class PBVSBatch:
    """Stereo eye-to-hand PBVS (:class:`stereo6d.control.pbvs.PBVSStereo`) of B trials, vision at
    every control step (the fraction ``lambda`` per step)."""

    def __init__(self, controllers: Sequence):
        from stereo6d.stereo import RigBatch

        self.rigs = RigBatch([c.nominal_rig for c in controllers])
        self.P_ee = np.stack([c.P_ee for c in controllers])
        self.T_cl_ee_desired = np.stack([c._T_cl_ee_desired for c in controllers])
        self.R_b_cl = np.stack([c.T_b_cl_nominal[:3, :3] for c in controllers])
        self.gain = np.array([c.gain for c in controllers])
        if any(c.vision_period is not None for c in controllers):
            raise ConfigError("batch: PBVS is batched with vision at every control step (vision_period None)")

    def step(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray, dt: float) -> LawStep:
        from stereo6d.control.pbvs import rigid_align_batch, stereo_pbvs_commands

        P_cl, ok = self.rigs.triangulate(uv[:, 0], uv[:, 1], index)
        P_cl = np.where(ok[:, None, None], P_cl, self.P_ee[index])
        T_cl_ee = rigid_align_batch(self.P_ee[index], P_cl)
        command, T_delta = stereo_pbvs_commands(T_cl_ee, self.T_cl_ee_desired[index], self.gain[index],
                                                self.P_ee[index].mean(axis=1), self.R_b_cl[index])
        dp, dr = se3.pose_errors(T_delta, np.eye(4))
        log = {"est_position_error_m": dp, "est_rotation_error_deg": np.degrees(dr)}
        return LawStep(command / dt, ok, None, log)  # the hold of a frame at every step

    def applied(self, index: np.ndarray, command: np.ndarray) -> None:
        """PBVS at every frame keeps no state."""


class TwoHalfDBatch:
    """Stereo eye-to-hand 2 1/2-D visual servoing (:class:`stereo6d.control.two_half_d.TwoHalfDStereo`)
    of B trials: the controllers' functions on the batch."""

    def __init__(self, controllers: Sequence):
        from stereo6d.stereo import RigBatch

        self.rigs = RigBatch([c.nominal_rig for c in controllers])
        self.goal = tuple(np.concatenate([c._goal[k] for c in controllers]) for k in range(3))
        self.R_b_cl = np.stack([c.T_b_cl_nominal[:3, :3] for c in controllers])
        self.gain = np.array([c.gain for c in controllers])

    def step(self, index: np.ndarray, uv: np.ndarray, P_c: np.ndarray, dt: float) -> LawStep:
        from stereo6d.control.two_half_d import measure_batch, two_half_d_commands

        xy, Z, P_cl, ok = measure_batch(self.rigs, index, uv[:, 0], uv[:, 1])
        u, log, ok = two_half_d_commands(xy, Z, P_cl, ok, tuple(g[index] for g in self.goal), self.gain[index], self.R_b_cl[index])
        return LawStep(u, ok, None, log)

    def applied(self, index: np.ndarray, command: np.ndarray) -> None:
        """2 1/2-D keeps no state."""


# -------------------------------------------------------------------------------------------- the loop
@dataclass
class BatchResult:
    """Per trial (B,): status, steps, message, whether a feature left an image, the distances, the
    time of the last step; the final poses (B, 4, 4); per-trial traces when recorded."""

    status: list[Status]
    steps: np.ndarray
    message: list[str]
    left_image: np.ndarray
    t_last: np.ndarray
    T_final: np.ndarray
    distance_initial: np.ndarray
    distance_max: np.ndarray
    distance_final: np.ndarray
    traces: list[dict[str, np.ndarray]] | None
    poses: list[np.ndarray] | None


def run_batch(plant: EndEffectorBatch, law, settings: LoopSettings, uv_desired: np.ndarray, T_desired: np.ndarray,
              *, traces: bool = False, trace_columns: Collection[str] | None = None) -> BatchResult:
    """Step B trials together with :func:`stereo6d.runner.run`'s stopping rules (vision every control
    step, no latency).

    Parameters
    ----------
    plant : EndEffectorBatch
    law : SixDBatch, IBVSBatch, PartitionedBatch, PBVSBatch or TwoHalfDBatch
    settings : LoopSettings
        ``vision_period`` None (or the control period) and ``latency_frames`` 0.
    uv_desired : (B, 2, N, 2) px
        Desired features (the feature error and the convergence test).
    T_desired : (B, 4, 4)
        Desired poses (the ground-truth pose errors of the traces).
    traces : bool
        Record the per-step trace of every trial (``t``, ``feature_error_px``, ``all_visible``,
        ``fresh_frame``, ``position_error_m``, ``rotation_error_deg``, the law's log, ``command``)
        and the poses it went through.
    trace_columns : collection of str, optional
        Only these trace columns (``t`` and the poses always; default every column): a study that
        reads a few columns does not pay for the rest.
    """
    if settings.latency_frames != 0 or (settings.vision_period is not None and settings.vision_period > settings.control_period):
        raise ConfigError("batch: expected vision at every control step without latency")
    if (settings.runaway_s, settings.max_error_growth_m, settings.max_error_growth_deg) != (None, None, None) or (
            settings.max_joint_speed is not None):
        raise ConfigError("batch: expected no runaway rules (runaway_s, max_error_growth_m/_deg), which the batched loop "
                          "does not apply")
    B, dt, factor, tol = plant.n, settings.control_period, settings.divergence_factor, settings.feature_tolerance_px
    status: list[Status | None] = [None] * B
    message = [""] * B
    steps = np.zeros(B, int)
    left_image = np.zeros(B, bool)
    t_last = np.full(B, np.nan)
    recorder = _BatchTrace(B, settings.max_steps, plant.T_b_ee, trace_columns) if traces else None
    everyone = np.arange(B)
    distance_initial = plant.distances(everyone)
    distance_max = distance_initial.copy()
    uv, visible, P_c = plant.observe(everyone)
    initial_error = _feature_errors(uv, uv_desired)
    initial_depth = P_c[:, 0, :, 2].mean(axis=1)
    active = everyone
    for k in range(settings.max_steps):
        if not active.size:
            break
        if k > 0:
            uv, visible, P_c = plant.observe(active)
        t = k * dt
        all_visible = visible.all(axis=(1, 2))
        err = _feature_errors(uv, uv_desired[active])
        # a start with the points at the camera's centre (mean depth 0) has no depth scale to diverge
        # from (the runner's rule)
        start_depth = initial_depth[active]
        depth_ratio = P_c[:, 0, :, 2].mean(axis=1) / np.where(start_depth > 0, start_depth, 1.0)
        depth_ratio[~(start_depth > 0)] = 1.0
        # the frame's stopping rules, in the runner's order
        stop = np.zeros(len(active), bool)
        codes: list[tuple[np.ndarray, Status, Any]] = []
        if settings.on_features_lost == "stop":
            codes.append((~all_visible, Status.FEATURES_LOST, lambda i: "a feature left an image"))
        if tol is not None:
            codes.append((err < tol, Status.CONVERGED, lambda i: ""))
        initial = initial_error[active]
        with np.errstate(invalid="ignore"):
            codes.append((all_visible & np.isfinite(initial) & (err > factor * np.maximum(initial, 1.0)), Status.DIVERGED,
                          lambda i: f"feature error {err[i]:.3g} px > {factor} x initial"))
            codes.append((depth_ratio > factor, Status.DIVERGED, lambda i: f"mean depth {depth_ratio[i]:.3g} x initial > {factor}"))
        for mask, code, text in codes:
            if mask.any():
                for i in np.flatnonzero(mask & ~stop).tolist():
                    status[active[i]], message[active[i]] = code, text(i)
                stop |= mask
        everyone_goes = not stop.any()  # the common step: no index arrays to build
        go = np.arange(len(active)) if everyone_goes else np.flatnonzero(~stop)
        if everyone_goes:
            out = law.step(active, uv, P_c, dt)
        else:
            out = law.step(active[go], uv[go], P_c[go], dt) if go.size else None
        output_stop = np.zeros(len(active), bool)
        if out is not None:
            if not out.ok.all():
                for i in go[~out.ok].tolist():
                    status[active[i]] = Status.FEATURES_LOST if not all_visible[i] else Status.SINGULAR
                    message[active[i]] = "degenerate geometry (a point not measured, behind a camera, or a degenerate marker image)"
            valid = np.isfinite(out.command).all(axis=1) & (np.abs(out.command) <= MAX_COMMAND).all(axis=1)
            singular = np.zeros(len(go), bool)
            if out.cond is not None:
                # the runner's contract on a logged cond (stereo6d.runner.logged_cond), on the rows it judges
                judged = out.ok & valid
                with np.errstate(invalid="ignore"):
                    refused = judged & ~(out.cond >= 0.0)
                    singular = judged & (out.cond > settings.cond_limit)
                if refused.any():
                    logged_cond({"cond": out.cond[np.flatnonzero(refused)[0]]})
            bad = out.ok & (~valid | singular)
            for j in np.flatnonzero(bad).tolist():
                i = go[j]
                if not valid[j]:
                    status[active[i]], message[active[i]], output_stop[i] = Status.INVALID_COMMAND, command_fault(out.command[j].tolist()), True
                else:
                    status[active[i]], message[active[i]], output_stop[i] = Status.SINGULAR, f"cond {out.cond[j]:.3g} > {settings.cond_limit:.3g}", True
        # every active trial records this step
        steps[active] += 1
        t_last[active] = t
        if not all_visible.all():
            left_image[active] |= ~all_visible
        if recorder is not None:
            columns = {"feature_error_px": err, "all_visible": all_visible, "fresh_frame": np.full(len(active), k > 0)}
            if recorder.pose_errors:
                columns["T"] = plant.T_b_ee[active]
            if out is not None:
                # a step that stopped before its law (or whose law raised) logs no law values (NaN)
                rows = go[out.ok]
                for key, value in {**out.log, "command": out.command}.items():
                    recorder.put(key, k, active[rows], value[out.ok])
                recorder.law_keys.update(out.log, ("command",))
            recorder.put_all(columns, k, active)
        if out is not None and everyone_goes and out.ok.all() and not output_stop.any():
            rows, command = go, out.command
        else:
            apply = np.zeros(len(active), bool)
            if out is not None:
                apply[go] = out.ok
            apply &= ~output_stop
            rows = np.flatnonzero(apply)
            command = out.command[np.searchsorted(go, rows)] if rows.size else None
        if rows.size:
            moved = active if rows.size == len(active) else active[rows]
            law.applied(moved, command)
            plant.apply(command, dt, moved)
            distance_max[moved] = np.maximum(distance_max[moved], plant.distances(moved))
            if recorder is not None:
                recorder.put("_pose", k + 1, moved, plant.T_b_ee[moved])
            active = moved
        else:
            active = active[:0]
    final = Status.MAX_STEPS if tol is not None else Status.COMPLETED
    status = [final if s is None else s for s in status]
    if recorder is not None:
        recorder.check_known()
    trace_list, poses = recorder.per_trial(steps, dt, T_desired) if recorder is not None else (None, None)
    return BatchResult(status, steps, message, left_image, t_last, plant.T_b_ee.copy(), distance_initial, distance_max,
                       plant.distances(everyone), trace_list, poses)


def _feature_errors(uv: np.ndarray, uv_desired: np.ndarray) -> np.ndarray:
    """Largest pixel distance to the goal over every point of every view (n,) (NaN when a point is
    not measured): :func:`stereo6d.runner.feature_error_px` per trial."""
    d = uv - uv_desired
    distances = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]).reshape(len(uv), -1)
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(distances).any(axis=1), np.nan, distances.max(axis=1, initial=-np.inf))


#: The trace columns the loop records for every trial (the law adds its log and ``command``).
LOOP_TRACE_COLUMNS = frozenset({"t", "feature_error_px", "all_visible", "fresh_frame", "position_error_m", "rotation_error_deg"})


class _BatchTrace:
    """The per-step values of B trials as arrays (steps, B, ...), NaN (False) where a trial has no
    value; a trial is active over a prefix of the steps, so its trace is the first ``steps`` rows of
    its column."""

    def __init__(self, B: int, max_steps: int, T_initial: np.ndarray, keep: Collection[str] | None = None):
        self.B, self.max_steps = B, max_steps
        self.pose_errors = keep is None or bool({"position_error_m", "rotation_error_deg"} & set(keep))
        # the poses always (the path); the poses of every step ("T") for the pose errors
        self.keep = None if keep is None else set(keep) | {"_pose"} | ({"T"} if self.pose_errors else set())
        self.columns: dict[str, np.ndarray] = {}
        self.law_keys: set[str] = set()  # the columns the law's steps logged (recorded or not)
        self.requested = None if keep is None else set(keep)
        self.put("_pose", 0, np.arange(B), T_initial)

    def check_known(self) -> None:
        """Refuse requested columns that are neither the loop's nor the law's (a misspelt name would
        silently give no column), once the law has stepped."""
        if self.requested is None or not self.law_keys:
            return
        unknown = self.requested - LOOP_TRACE_COLUMNS - self.law_keys
        if unknown:
            raise ConfigError(f"trace_columns: unknown {sorted(unknown)} (the loop's {sorted(LOOP_TRACE_COLUMNS)}, "
                              f"the law's {sorted(self.law_keys)})")

    def put(self, key: str, k: int, index: np.ndarray, values: np.ndarray) -> None:
        if self.keep is not None and key not in self.keep:
            return
        values = np.asarray(values)
        column = self.columns.get(key)
        if column is None or k >= len(column):
            # rows grow by doubling (a run rarely uses all of max_steps)
            rows = min(self.max_steps + 1, max(64, 2 * k + 2))
            boolean = values.dtype == bool
            grown = np.full((rows, self.B) + values.shape[1:], False if boolean else np.nan, dtype=bool if boolean else float)
            if column is not None:
                grown[: len(column)] = column
            self.columns[key] = column = grown
        column[k, index] = values

    def put_all(self, values: Mapping[str, np.ndarray], k: int, index: np.ndarray) -> None:
        for key, value in values.items():
            self.put(key, k, index, value)

    def per_trial(self, steps: np.ndarray, dt: float, T_desired: np.ndarray) -> tuple[list[dict], list[np.ndarray]]:
        """The runner's trace columns of each trial, and the poses it went through (applied steps + 1)."""
        traces, poses = [], []
        rows = max(len(c) for c in self.columns.values())
        for key, column in self.columns.items():  # a law's columns may have stopped growing before the last step
            if len(column) < rows:
                grown = np.full((rows,) + column.shape[1:], False if column.dtype == bool else np.nan, dtype=column.dtype)
                grown[: len(column)] = column
                self.columns[key] = grown
        T_all, pose_all = self.columns.pop("T", None), self.columns.pop("_pose")
        for i, n in enumerate(steps.tolist()):
            trace: dict[str, np.ndarray] = {"t": np.arange(n) * dt}
            for key in ("feature_error_px", "all_visible", "fresh_frame"):
                if key in self.columns:
                    trace[key] = self.columns[key][:n, i].copy()
            if self.pose_errors:
                dp, dr = se3.pose_errors(T_all[:n, i], T_desired[i]) if n else (np.zeros(0), np.zeros(0))
                trace["position_error_m"], trace["rotation_error_deg"] = dp, np.degrees(dr)
            for key, column in self.columns.items():
                if key not in trace:
                    trace[key] = column[:n, i].copy()
            traces.append(trace)
            path = pose_all[: n + 1, i]
            poses.append(path[~np.isnan(path[:, 0, 0])].copy())
        return traces, poses
