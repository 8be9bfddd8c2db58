"""The desired 6D visual pose held relative to a moving target seen by the same rig (method.md §4).

:class:`TargetTracker` is a *desired provider*: a callable ``tracker(t, obs) -> (W_sd, W_sd_dot,
W_sd_ddot)``, each (6,) [px, rad and their rates], called once per control step with the frame the
controller holds. From ``obs.target_views`` (the target's 4-point marker in both images) it measures
``W_target`` with the controller's nominal visual space (:class:`stereo6d.visual_space.VisualSpace`)
and runs a :class:`stereo6d.estimation.TargetFilter`:

* a frame with a new capture time ``t_k``: ``predict(t_k - t_{k-1})``, then ``update(W_target)``
  (``update(None)``, prediction only, when the target is not measured; the filter gates outliers);
* every control step at time ``t``: the filter's mean predicted to ``t``,
  ``x(t) = F(t - t_k) x_k`` (:meth:`~stereo6d.estimation.TargetFilter.extrapolate`) — the same mean
  as predicting at the control rate, and it also bridges a frame latency (``t_k < t``);
* the task ``W_sd = W_target ⊕ offset`` (:func:`stereo6d.trajectories.relative_to_target`) with the
  filter's ``W_dot, W_ddot`` as the feedforward ``W_sd_dot, W_sd_ddot``, or none (``feedforward=False``:
  ``W_sd_dot = W_sd_ddot = 0``, the comparison case);
* a :class:`~stereo6d.trajectories.SmoothStart` from the end-effector's first measured ``W_s`` onto
  that task, so the task starts without a step.

A rig translation or rotation moves ``W_target`` and the end-effector's ``W_s`` alike, so the task,
defined in the target's visual frame, does not change (method.md §4).

:class:`TrackingController` runs any controller against a tracker and adds the tracker's log to every
trace row. The metric helpers (:func:`frame_samples`, :func:`estimate_lag`, :func:`recovery_time`,
:func:`relative_pose_errors`, :func:`miscalibration_residual`) turn traces into the reported numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

# the filter's libraries (stereo6d.estimation imports them when a filter is first made, so that a
# process that never filters does not pay for scipy.stats): a process that tracks pays them once
# here, and the sweep workers it forks inherit them (stereo6d.sweep.worker_start_method)
import filterpy.kalman  # noqa: F401
import numpy as np
import pinocchio as pin
import scipy.stats  # noqa: F401

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError
from stereo6d.estimation import FilterEvent, TargetFilter, TargetFilterConfig
from stereo6d.plants import JointState, Observation, View
from stereo6d.runner import ControlOutput
from stereo6d.stereo import StereoRig
from stereo6d.trajectories import SmoothStart, TargetOffset, relative_to_target
from stereo6d.visual_space import VisualSpace

_ZERO6 = np.zeros(6)
_NAN6 = np.full(6, np.nan)


def _measure(space: VisualSpace, views: tuple[View, ...] | None) -> np.ndarray | None:
    """``W`` (6,) of a stereo pair of marker views, or None when not measurable (a point not
    detected, or degenerate geometry): the caller treats that as a missed detection."""
    if views is None or len(views) != 2:
        return None
    try:
        return space.pose(views[0].uv, views[1].uv)
    except DegenerateGeometryError:
        return None


def _measurement_covariance(space: VisualSpace, views: tuple[View, ...], sigma_uv: float) -> np.ndarray:
    """``R = σ_uv² J Jᵀ`` (6, 6) [px², px rad, rad²] of a visual pose measured from pixels with
    independent noise ``σ_uv`` [px], ``J = dW/duv`` (6, 16) through the nominal triangulation."""
    J = space.measurement_jacobian(views[0].uv, views[1].uv)
    return sigma_uv * sigma_uv * (J @ J.T)


def _angle_between(W_a: np.ndarray, W_b: np.ndarray) -> float:
    """Angle [rad] of ``R_aᵀ R_b`` for the ZYX angles of two visual poses (6,)."""
    R = pin.rpy.rpyToMatrix(W_a[3:]).T @ pin.rpy.rpyToMatrix(W_b[3:])
    return float(np.linalg.norm(pin.log3(R)))


class TargetTracker:
    """Desired provider ``(t, obs) -> (W_sd, W_sd_dot, W_sd_ddot)`` relative to a filtered target.

    Parameters
    ----------
    space : VisualSpace
        The controller's visual space (nominal rig), used for the target and the end-effector.
    offset : TargetOffset, optional
        The task in the target's visual frame. Default: the relative pose of the first frame (hold
        where the end-effector is with respect to the target). :meth:`teach_by_showing` measures it
        from an image pair taken at the desired relative pose.
    filter_config : TargetFilterConfig
    feedforward : bool
        True: ``W_sd_dot, W_sd_ddot`` from the filter (and the smooth start); False: both zero.
    start_duration : float, s, > 0
        Length of the quintic :class:`~stereo6d.trajectories.SmoothStart` from the end-effector's
        first ``W_s`` onto the task.
    pixel_sigma_px : float > 0 or None
        Pixel noise [px] of the target's detections. When set, each update uses the measurement
        covariance ``σ² J Jᵀ`` propagated through the nominal triangulation (``J = dW/duv``): with a
        stereo rig ``z_s`` and the out-of-plane angles are an order of magnitude noisier than
        ``x_s, y_s``. None: the filter configuration's fixed ``sigma_px, sigma_rad``.
    align_to_frame : bool
        True: ``W_sd`` is the task at the **capture time** of the held frame (the time of the
        end-effector's held ``W_s``, so ``ΔW`` compares poses of one instant and carries no
        zero-order-hold sawtooth), its rates at the control time. False: all at the control time.

    Notes
    -----
    Log (:attr:`log`, one trace row per call, all (6,) in px, rad unless said):
    ``W_target_hat`` (filter, continuous angles), ``W_target_meas`` (this frame; NaN when missed),
    ``W_ee_meas`` (the end-effector's ``W_s`` of this frame), ``W_sd``, ``W_sd_dot`` (the
    feedforward handed to the law), ``W_task_dot`` (the filter's rate of the task, also without
    feedforward),
    ``target_frame_t`` [s] (capture time of the frame), ``target_new_frame``, ``target_updated``,
    ``target_missed``, ``target_gated`` (bool, true on the step that processed the frame),
    ``target_nis``, and the 6D visual error between the end-effector's held ``W_s`` and ``W_sd``:
    ``tracking_error_px`` (distance of the visual positions) and ``tracking_error_deg`` (angle of
    the relative visual rotation), NaN when the end-effector is not measured. With
    ``align_to_frame`` both refer to the frame's capture time. :func:`visual_task_error` gives the
    error against the unfiltered task.
    """

    def __init__(self, space: VisualSpace, offset: TargetOffset | None = None, *,
                 filter_config: TargetFilterConfig = TargetFilterConfig(), feedforward: bool = True,
                 start_duration: float = 1.0, pixel_sigma_px: float | None = 0.5, align_to_frame: bool = True):
        if not isinstance(space, VisualSpace):
            raise ConfigError(f"space: expected a VisualSpace, got {type(space).__name__}")
        if offset is not None and not isinstance(offset, TargetOffset):
            raise ConfigError(f"offset: expected a TargetOffset or None, got {type(offset).__name__}")
        if not isinstance(filter_config, TargetFilterConfig):
            raise ConfigError(f"filter_config: expected a TargetFilterConfig, got {type(filter_config).__name__}")
        if not (isinstance(start_duration, (int, float)) and math.isfinite(start_duration) and start_duration > 0):
            raise ConfigError(f"start_duration: expected a number > 0 [s], got {start_duration!r}")
        if pixel_sigma_px is not None and not (isinstance(pixel_sigma_px, (int, float)) and math.isfinite(pixel_sigma_px)
                                               and pixel_sigma_px > 0):
            raise ConfigError(f"pixel_sigma_px: expected a number > 0 [px] or None, got {pixel_sigma_px!r}")
        self.space = space
        self.offset = offset
        self.pixel_sigma_px = None if pixel_sigma_px is None else float(pixel_sigma_px)
        self.align_to_frame = bool(align_to_frame)
        self.filter_config = filter_config
        self.feedforward = bool(feedforward)
        self.start_duration = float(start_duration)
        self.filter: TargetFilter | None = None
        self.n_frames = self.n_missed = 0
        self._smooth: SmoothStart | None = None
        self._t_frame = -math.inf
        self._target_now = (_ZERO6, _ZERO6, _ZERO6)
        self._bound: Observation | None = None
        self._cache_key: tuple | None = None
        self._out = (_ZERO6, _ZERO6, _ZERO6)
        self._frame_log: dict[str, Any] = {}
        self.log: dict[str, Any] = {}

    @classmethod
    def teach_by_showing(cls, space: VisualSpace, desired_obs: Observation, **kwargs) -> TargetTracker:
        """Tracker whose offset is the relative pose of the end-effector marker (``views``) and the
        target marker (``target_views``) in one image pair taken at the desired relative pose (e.g.
        ``plant.features_at(T_b_ee_desired)``), measured with ``space``.

        Raises
        ------
        DegenerateGeometryError
            Either marker is not measurable in ``desired_obs``.
        """
        W_ee = _measure(space, desired_obs.views)
        W_t = _measure(space, desired_obs.target_views)
        if W_ee is None or W_t is None:
            raise DegenerateGeometryError("teach_by_showing: both markers must be measured in the desired image pair")
        return cls(space, TargetOffset.between(W_t, W_ee), **kwargs)

    # ------------------------------------------------------------------ the provider
    def __call__(self, t: float, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired visual pose and its rates at control time ``t`` [s] given the held frame ``obs``.

        Parameters
        ----------
        t : float, s
            Control time (>= the capture time ``obs.t``).
        obs : Observation
            ``views`` (end-effector marker) and ``target_views`` (target marker), both stereo.

        Returns
        -------
        W_sd : (6,) px, rad (angles wrapped)
        W_sd_dot : (6,) px/s, rad/s
        W_sd_ddot : (6,) px/s², rad/s²

        Raises
        ------
        DegenerateGeometryError
            On the first call, when the end-effector or the target is not measured (no task can be
            defined); later missed detections only predict.
        """
        if not isinstance(obs, Observation):
            raise ShapeError(f"obs: expected an Observation, got {type(obs).__name__}")
        key = (t, id(obs), obs.t)
        if key == self._cache_key:
            return self._out
        if self.filter is None:
            self._start(t, obs)
        elif obs.t > self._t_frame:
            self._process_frame(obs)
        W_t, W_t_dot, W_t_ddot = self.filter.extrapolate(max(t - self._t_frame, 0.0))
        self._target_now = (W_t, W_t_dot, W_t_ddot)
        W_sd, W_sd_dot, W_sd_ddot = self._smooth(t)
        if self.align_to_frame:
            # the pose part at the held frame's capture time (the filter's posterior there)
            self._target_now = self.filter.extrapolate(0.0)
            W_sd = self._smooth(min(self._t_frame, t))[0]
        W_task_dot = W_sd_dot
        if not self.feedforward:
            W_sd_dot, W_sd_ddot = _ZERO6, _ZERO6
        self._out = (W_sd, W_sd_dot, W_sd_ddot)
        self._cache_key = key
        new = self._frame_log.pop("target_new_frame", False)
        self.log = {**self._frame_log, "target_new_frame": new, "W_target_hat": W_t, "W_sd": W_sd,
                    "W_sd_dot": W_sd_dot, "W_task_dot": W_task_dot, **self._errors(W_sd)}
        if not new:
            self.log.update(target_updated=False, target_missed=False, target_gated=False)
        return self._out

    def bind(self, obs: Observation) -> None:
        """Hold ``obs`` for :meth:`trajectory` (laws whose desired trajectory is a function of time
        only, e.g. :class:`stereo6d.control.sixd.SixDController`; :class:`TrackingController` binds
        every frame before the law's step)."""
        self._bound = obs

    def trajectory(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``t -> (W_sd, W_sd_dot, W_sd_ddot)`` on the frame given to :meth:`bind`."""
        if self._bound is None:
            raise ConfigError("TargetTracker.trajectory: no frame bound; run the law inside a TrackingController")
        return self(t, self._bound)

    @property
    def task(self):
        """The task without the smooth start, ``t -> W_target_hat(t) ⊕ offset`` (with feedforward)."""
        return self._relative_now

    # ------------------------------------------------------------------ internals
    def _errors(self, W_sd: np.ndarray) -> dict[str, float]:
        W_ee = self._frame_log["W_ee_meas"]
        if not np.all(np.isfinite(W_ee)):
            return {"tracking_error_px": math.nan, "tracking_error_deg": math.nan}
        return {"tracking_error_px": float(np.linalg.norm(W_ee[:3] - W_sd[:3])),
                "tracking_error_deg": math.degrees(_angle_between(W_sd, W_ee))}

    def _relative_now(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return relative_to_target(*self._target_now, self.offset)

    def _start(self, t: float, obs: Observation) -> None:
        W_ee = _measure(self.space, obs.views)
        W_t = _measure(self.space, obs.target_views)
        if W_ee is None or W_t is None:
            raise DegenerateGeometryError("TargetTracker: the first frame must show both the end-effector and the target marker")
        if self.offset is None:
            self.offset = TargetOffset.between(W_t, W_ee)
        self.filter = TargetFilter(W_t, self.filter_config)
        self._t_frame = obs.t
        self._smooth = SmoothStart(W_ee, self._relative_now, t0=t, duration=self.start_duration)
        self.n_frames = 1
        self._log_frame(obs, W_t, W_ee, FilterEvent.UPDATED, 0.0)

    def _process_frame(self, obs: Observation) -> None:
        self.filter.predict(obs.t - self._t_frame)
        self._t_frame = obs.t
        W_t = _measure(self.space, obs.target_views)
        R = None
        if W_t is not None and self.pixel_sigma_px is not None:
            R = _measurement_covariance(self.space, obs.target_views, self.pixel_sigma_px)
        flog = self.filter.update(W_t, R)
        self.n_frames += 1
        self.n_missed += int(W_t is None)
        self._log_frame(obs, W_t, _measure(self.space, obs.views), flog.event, flog.nis)

    def _log_frame(self, obs, W_t, W_ee, event: FilterEvent, nis: float) -> None:
        self._frame_log = {
            "target_frame_t": obs.t,
            "target_new_frame": True,
            "target_updated": event is FilterEvent.UPDATED,
            "target_missed": event is FilterEvent.MISSED,
            "target_gated": event in (FilterEvent.GATED, FilterEvent.RESET),
            "target_nis": nis,
            "W_target_meas": _NAN6 if W_t is None else W_t,
            "W_ee_meas": _NAN6 if W_ee is None else W_ee,
        }


def visual_task_error(space: VisualSpace, offset: TargetOffset, obs: Observation) -> tuple[float, float]:
    """How far the end-effector is from the task in one frame, in the visual space: with ``W_ee`` and
    ``W_t`` measured from ``obs.views`` and ``obs.target_views`` and ``W_sd = W_t ⊕ offset``,
    ``(|X_ee − X_sd|, angle(R_sdᵀ R_ee))`` [px, rad]. On exact projections
    (``plant.features_at(plant.true_pose())``) it is the noise-free tracking error; NaN when a marker
    is not measured.
    """
    W_ee = _measure(space, obs.views)
    W_t = _measure(space, obs.target_views)
    if W_ee is None or W_t is None:
        return math.nan, math.nan
    W_sd = relative_to_target(W_t, _ZERO6, _ZERO6, offset)[0]
    return float(np.linalg.norm(W_ee[:3] - W_sd[:3])), _angle_between(W_sd, W_ee)


def true_task_errors(space: VisualSpace, offset: TargetOffset, rig: StereoRig, T_b_cl: np.ndarray, T_b_ee: np.ndarray,
                     T_b_target: np.ndarray, P_ee: np.ndarray, P_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tracking error without detection errors: :func:`visual_task_error` of the exact projections
    of both markers at their true poses through the true rig at its true (possibly moved) pose,
    measured with the controller's nominal ``space``. The difference to the measured error is what
    detection adds, its noise and its bias (which differs between two markers seen at different
    angles): the controller drives the measured error to zero, so a bias difference shows here.

    Parameters
    ----------
    space : VisualSpace
        The controller's nominal visual space.
    offset : TargetOffset
        The task's offset (e.g. :attr:`TargetTracker.offset`).
    rig : StereoRig
        The true rig (intrinsics and ``T_cl_cr``).
    T_b_cl, T_b_ee, T_b_target : (K, 4, 4)
        True left-camera, end-effector-marker and target-marker poses in the base frame at K instants.
    P_ee, P_target : (N, 3) m
        The markers' points in their frames.

    Returns
    -------
    position_px : (K,) px
    orientation_rad : (K,) rad
        NaN where a point is behind a camera (a point outside the image still has its pixels).
    """
    T_b_cl = as_array(T_b_cl, "T_b_cl", (None, 4, 4))
    T_b_ee = as_array(T_b_ee, "T_b_ee", (T_b_cl.shape[0], 4, 4))
    T_b_target = as_array(T_b_target, "T_b_target", (T_b_cl.shape[0], 4, 4))
    P = {"ee": as_array(P_ee, "P_ee", (None, 3)), "target": as_array(P_target, "P_target", (None, 3))}
    out = np.full((T_b_cl.shape[0], 2), np.nan)
    for k in range(T_b_cl.shape[0]):
        views = {}
        for name, T_b_m in (("ee", T_b_ee[k]), ("target", T_b_target[k])):
            P_cl = se3.inv_transform_points(T_b_cl[k], se3.transform_points(T_b_m, P[name]))
            P_cr = se3.transform_points(rig.T_cr_cl, P_cl)
            views[name] = tuple(View(*cam.project_visible(P_c)) for cam, P_c in ((rig.left, P_cl), (rig.right, P_cr)))
        out[k] = visual_task_error(space, offset, Observation(0.0, views["ee"], views["target"]))
    return out[:, 0], out[:, 1]


class TrackingController:
    """A controller run against a :class:`TargetTracker`: binds every frame to the tracker before the
    law's step and adds the tracker's :attr:`TargetTracker.log` to the step's log (so it reaches the
    runner's trace). Implements the runner's controller protocol.

    Parameters
    ----------
    inner : Controller
        A law whose desired provider is ``tracker`` (``tracker`` itself for ``(t, obs)`` providers,
        ``tracker.trajectory`` for time-only ones).
    tracker : TargetTracker
    """

    def __init__(self, inner: Any, tracker: TargetTracker):
        if not isinstance(tracker, TargetTracker):
            raise ConfigError(f"tracker: expected a TargetTracker, got {type(tracker).__name__}")
        self.inner = inner
        self.tracker = tracker
        self.command_kind = inner.command_kind

    def initial_state(self, obs: Observation, joints: JointState | None) -> Any:
        self.tracker.bind(obs)
        return self.inner.initial_state(obs, joints)

    def step(self, state: Any, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """The inner law's step; log = the law's log plus the tracker's (the tracker's keys win)."""
        self.tracker.bind(obs)
        out = self.inner.step(state, obs, joints, t, dt)
        return ControlOutput(out.command, out.state, {**out.log, **self.tracker.log})


# ----------------------------------------------------------------------------------- metrics
def frame_samples(trace: Mapping[str, np.ndarray], key: str) -> tuple[np.ndarray, np.ndarray]:
    """One sample of a per-frame trace column per processed frame: ``(t_frame (K,), values (K, ...))``
    at the rows where ``target_new_frame`` is set (held frames are not counted twice)."""
    rows = np.asarray(trace["target_new_frame"], bool)
    return np.asarray(trace["target_frame_t"], float)[rows], np.asarray(trace[key], float)[rows]


def relative_pose_errors(T_b_target: np.ndarray, T_b_ee: np.ndarray, T_target_ee_desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth task errors: position [m] and rotation [rad] of the end-effector's pose relative to
    the target, ``T_target_ee = T_b_targetᵀ T_b_ee``, against the desired one.

    Parameters
    ----------
    T_b_target, T_b_ee : (T, 4, 4)
    T_target_ee_desired : (4, 4)

    Returns
    -------
    position_error_m : (T,)
        ``|p_target_ee − p_target_ee*|``.
    rotation_error_rad : (T,)
        Angle of ``R*ᵀ R_target_ee``.
    """
    T_b_target = as_array(T_b_target, "T_b_target", (None, 4, 4))
    T_b_ee = as_array(T_b_ee, "T_b_ee", (T_b_target.shape[0], 4, 4))
    T_d = as_transform(T_target_ee_desired, "T_target_ee_desired")
    R_t = T_b_target[:, :3, :3]
    p = np.einsum("tji,tj->ti", R_t, T_b_ee[:, :3, 3] - T_b_target[:, :3, 3])
    R = np.einsum("tji,tjk->tik", R_t, T_b_ee[:, :3, :3])
    R_err = np.einsum("ji,tjk->tik", T_d[:3, :3], R)
    cos = np.clip(0.5 * (np.trace(R_err, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    return np.linalg.norm(p - T_d[:3, 3], axis=1), np.arccos(cos)


def estimate_lag(t: np.ndarray, x: np.ndarray, x_ref: np.ndarray, max_lag: float, resolution: float = 0.002) -> float:
    """Delay ``τ`` [s] in ``[0, max_lag]`` by which ``x`` best follows ``x_ref``: the minimiser of
    ``mean |x(t) − x_ref(t − τ)|²`` over the samples with ``t − τ`` inside the record, ``x_ref``
    interpolated linearly.

    Parameters
    ----------
    t : (T,) s, increasing
    x, x_ref : (T, D), any unit (e.g. ground-truth positions [m])
    max_lag, resolution : float, s

    Returns
    -------
    float, s (a multiple of ``resolution``).
    """
    t = as_array(t, "t", (None,))
    x = as_array(x, "x", (t.size, None))
    x_ref = as_array(x_ref, "x_ref", x.shape)
    lags = np.arange(0.0, max_lag + 0.5 * resolution, resolution)
    cost = np.full(lags.size, np.inf)
    for i, lag in enumerate(lags):
        keep = t - lag >= t[0]
        if np.count_nonzero(keep) < 2:
            break
        shifted = np.column_stack([np.interp(t[keep] - lag, t, x_ref[:, d]) for d in range(x.shape[1])])
        cost[i] = float(np.mean(np.sum((x[keep] - shifted) ** 2, axis=1)))
    return float(lags[int(np.argmin(cost))])


def miscalibration_residual(R_b_cl: np.ndarray, R_b_cl_assumed: np.ndarray, R_V_cl: np.ndarray,
                            W_task_dot: np.ndarray, alpha: float, feedforward: bool) -> np.ndarray:
    """Visual position error [px] that a wrong assumed rig orientation leaves while the task moves,
    for a law whose velocity loop runs through ``J_img_hat`` (method.md §3).

    With ``Q = J_img J_img_hat⁻¹`` (position rows: ``Q = R_V_cl R_b_clᵀ R_b_cl_assumed R_V_clᵀ``, the
    rig rotation since it was assumed) and the end-effector following its nominal visual velocity,
    the error ``e = W_s − W_sd`` obeys ``ė = Q (Ẇ_ff − α e) − Ẇ_task``, so for a task rate that
    changes slowly against ``α`` it settles at

        e ≈ (I − Q⁻¹) Ẇ_task / α   with feedforward (``Ẇ_ff = Ẇ_task``),
        e ≈ −Q⁻¹ Ẇ_task / α        without (``Ẇ_ff = 0``).

    The integral of ``tanh(λ S_s)`` of the sliding-mode law does not remove it: its surface uses
    ``Ẇ_s = J_img_hat J_R q̇``, so on the manifold ``S_s = −γ σ`` whatever ``e`` is, and ``σ``
    only rejects errors of the joint-velocity loop.

    Parameters
    ----------
    R_b_cl : (T, 3, 3)
        True left-camera orientation in the base frame over time.
    R_b_cl_assumed : (3, 3)
        The orientation the controller assumes (``J_img_hat``).
    R_V_cl : (3, 3)
        Virtual frame of the visual space.
    W_task_dot : (T, 6) px/s, rad/s
        Rate of the task (:attr:`TargetTracker.log` ``W_task_dot``); position rows used.
    alpha : float, 1/s, > 0
    feedforward : bool

    Returns
    -------
    (T,) px
        ``|e|`` of the quasi-static residual above.
    """
    R_b_cl = as_array(R_b_cl, "R_b_cl", (None, 3, 3))
    R_hat = as_array(R_b_cl_assumed, "R_b_cl_assumed", (3, 3))
    R_V_cl = as_array(R_V_cl, "R_V_cl", (3, 3))
    v = as_array(W_task_dot, "W_task_dot", (R_b_cl.shape[0], 6))[:, :3]
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha > 0):
        raise ConfigError(f"alpha: expected a number > 0 [1/s], got {alpha!r}")
    Q = np.einsum("ij,tkj,kl,ml->tim", R_V_cl, R_b_cl, R_hat, R_V_cl)
    Q_inv_v = np.einsum("tji,tj->ti", Q, v)
    e = v - Q_inv_v if feedforward else Q_inv_v
    return np.linalg.norm(e, axis=1) / alpha


def recovery_time(t: np.ndarray, error: np.ndarray, t_from: float, threshold: float) -> float:
    """Time after ``t_from`` [s] from which ``error`` stays below ``threshold`` to the end of the
    record: ``t_r − t_from`` with ``t_r`` the first sample after the last one at or above the
    threshold (0 when it never exceeds it after ``t_from``; inf when the last sample does). NaN
    samples count as above the threshold (an unmeasured error has not recovered).

    Parameters
    ----------
    t : (T,) s
    error : (T,) any unit
    t_from : float, s
    threshold : float, same unit as ``error``
    """
    t = as_array(t, "t", (None,))
    error = np.asarray(error, float)
    if error.shape != t.shape:
        raise ShapeError(f"error: expected shape {t.shape} like t, got {error.shape}")
    after = t >= t_from
    bad = after & ~(error < threshold)
    if not np.any(bad):
        return 0.0
    last = int(np.flatnonzero(bad)[-1])
    if last == t.size - 1:
        return math.inf
    return float(t[last + 1] - t_from)


__all__ = [
    "TargetTracker",
    "TrackingController",
    "true_task_errors",
    "estimate_lag",
    "frame_samples",
    "miscalibration_residual",
    "recovery_time",
    "relative_pose_errors",
    "visual_task_error",
]
