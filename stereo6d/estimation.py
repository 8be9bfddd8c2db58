"""Visual-pose estimation: a Kalman filter on the target's 6D visual pose (method.md §4) and the
end-effector's visual-rate observer.

The target's visual pose ``W_target = [x_s, y_s, z_s, alpha, beta, gamma]`` (6,) [px, px, px, rad,
rad, rad] is measured at the vision rate (30 ms) and needed at the control rate (4 ms). One adapter,
:class:`TargetFilter`, wraps ``filterpy.kalman.KalmanFilter`` with a kinematic motion model per axis
(:class:`MotionModel`), predicts over any ``dt``, unwraps measured angles against the prediction,
skips updates on missed detections and gates outliers by their Mahalanobis distance.

State vector, ordered by derivative (``n`` = 12 for constant velocity, 18 for constant
acceleration)::

    x = [ W (6,) | W_dot (6,) | W_ddot (6,), CA only ]
    x[0:6]   = x_s, y_s, z_s [px],  alpha, beta, gamma [rad]      (angles continuous, not wrapped)
    x[6:12]  = their rates [px/s, rad/s]
    x[12:18] = their second derivatives [px/s^2, rad/s^2]

Each axis is an independent chain of integrators driven by continuous white noise of spectral
density ``q`` (white acceleration for constant velocity, white jerk for constant acceleration;
Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and Navigation*, 2001,
§6.2-6.3). Position and angle axes get separate densities because their units differ.

The same filter, on the discrepancy between the end-effector's measured ``W_s`` and the model rate's
integral, estimates the visual-rate bias ``b_hat`` of the sliding-mode law
(:class:`VisualRateObserver`).
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from stereo6d.checks import as_array
from stereo6d.conventions import wrap_angle
from stereo6d.errors import ConfigError

_LOG = logging.getLogger(__name__)

#: Dimension of the measured visual pose W (6,).
DIM_W = 6
#: Slice of the angle components (alpha, beta, gamma) in W.
ANGLES = slice(3, 6)


class MotionModel(enum.Enum):
    """Kinematic model of every axis of ``W_target``."""

    #: W_ddot is white noise; state [W, W_dot] (12,).
    CONSTANT_VELOCITY = 2
    #: The third derivative of W is white noise; state [W, W_dot, W_ddot] (18,).
    CONSTANT_ACCELERATION = 3

    @property
    def order(self) -> int:
        """Number of derivative blocks in the state (2 or 3)."""
        return self.value


class FilterEvent(enum.Enum):
    """What happened to a measurement handed to :meth:`TargetFilter.update`."""

    UPDATED = "updated"
    #: Mahalanobis distance above the gate: the measurement was ignored.
    GATED = "gated"
    #: No detection: prediction only.
    MISSED = "missed"
    #: Too many consecutive gated measurements: the filter restarted at this measurement.
    RESET = "reset"


def transition_matrix(model: MotionModel, dt: float) -> np.ndarray:
    """State transition ``F(dt)`` of the integrator chains, in the derivative-ordered layout.

    ``F = F_1(dt) ⊗ I_6`` with ``F_1[i, j] = dt^(j-i) / (j-i)!`` for ``j >= i`` (0 below the diagonal),
    i.e. ``[[1, dt], [0, 1]]`` (CV) or ``[[1, dt, dt²/2], [0, 1, dt], [0, 0, 1]]`` (CA).

    Parameters
    ----------
    model : MotionModel
    dt : float, s, >= 0

    Returns
    -------
    numpy.ndarray, (n, n), n = 6 * model.order.
    """
    m = model.order
    F_1 = np.zeros((m, m))
    for i in range(m):
        for j in range(i, m):
            F_1[i, j] = dt ** (j - i) / math.factorial(j - i)
    return np.kron(F_1, np.eye(DIM_W))


def process_noise(model: MotionModel, dt: float, spectral_density: np.ndarray) -> np.ndarray:
    """Discretised continuous white-noise process covariance ``Q(dt)`` (derivative-ordered layout).

    ``Q = Q_1(dt) ⊗ diag(q)`` with, for ``m`` derivative blocks and ``k = 2m - 1 - i - j``,
    ``Q_1[i, j] = dt^k / ((m-1-i)! (m-1-j)! k)``: for CV ``[[dt³/3, dt²/2], [dt²/2, dt]]``, for CA
    ``[[dt⁵/20, dt⁴/8, dt³/6], [dt⁴/8, dt³/3, dt²/2], [dt³/6, dt²/2, dt]]`` (Bar-Shalom et al. 2001,
    eqs. 6.2.2-12 and 6.2.3-8; filterpy's ``Q_continuous_white_noise``). It satisfies
    ``Q(a + b) = F(b) Q(a) F(b)ᵀ + Q(b)``, so many short predictions equal one long one.

    Parameters
    ----------
    model : MotionModel
    dt : float, s, >= 0
    spectral_density : (6,)
        ``q`` per axis of W: px²/s³ and rad²/s³ (CV), px²/s⁵ and rad²/s⁵ (CA).

    Returns
    -------
    numpy.ndarray, (n, n), n = 6 * model.order.
    """
    q = as_array(spectral_density, "spectral_density", (DIM_W,))
    m = model.order
    Q_1 = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            k = 2 * m - 1 - i - j
            Q_1[i, j] = dt**k / (math.factorial(m - 1 - i) * math.factorial(m - 1 - j) * k)
    return np.kron(Q_1, np.diag(q))


#: Process-noise spectral densities used when the configuration leaves them unset: px²/s³ and
#: rad²/s³ (CV), px²/s⁵ and rad²/s⁵ (CA). Chosen with 0.5 px / 5 mrad measurement noise at 30 ms so
#: that the hand-moved rig of method.md §4 (a smooth 2000 px, 0.6 rad visual motion over 2 s) is
#: followed without a gated frame; half the CV / a third of the CA value gates frames of that motion.
#: Slower targets are tracked with less noise at smaller values.
DEFAULT_SPECTRAL_DENSITY = {
    MotionModel.CONSTANT_VELOCITY: {"q_px": 1.0e5, "q_rad": 0.3},
    MotionModel.CONSTANT_ACCELERATION: {"q_px": 1.0e6, "q_rad": 10.0},
}


@dataclass(frozen=True)
class TargetFilterConfig:
    """Parameters of :class:`TargetFilter`. Position axes are x_s, y_s, z_s [px], angle axes
    alpha, beta, gamma [rad].

    Attributes
    ----------
    model : MotionModel
    q_px, q_rad : float > 0, or None
        Process-noise spectral density of the position / angle axes: px²/s³, rad²/s³ (white
        acceleration, CV) or px²/s⁵, rad²/s⁵ (white jerk, CA). ``None`` picks the model's entry of
        :data:`DEFAULT_SPECTRAL_DENSITY`. Rule of thumb (CV): ``q ≈ a² τ`` for accelerations of size
        ``a`` lasting ``τ`` seconds; larger ``q`` follows manoeuvres with less lag and more noise.
    sigma_px, sigma_rad : float, > 0
        Measurement noise standard deviation of W's position [px] / angle [rad] components.
    gate_probability : float in (0, 1) or None
        A measurement whose normalised innovation squared exceeds the chi-square(6) quantile of
        this probability is rejected; ``None`` accepts everything.
    reset_after_gated : int >= 1 or None
        After this many consecutive gated measurements the filter restarts at the last one (the
        target really moved: it reappeared elsewhere after an occlusion, or started or changed its
        motion abruptly), with the rates of the last two gated measurements (their difference over
        the time between them; zero after a single one); ``None`` never resets.
    initial_rate_sigma_px, initial_rate_sigma_rad : float, > 0
        Initial standard deviation of the rates [px/s, rad/s].
    initial_accel_sigma_px, initial_accel_sigma_rad : float, > 0
        Initial standard deviation of the second derivatives [px/s², rad/s²] (CA only).
    """

    model: MotionModel = MotionModel.CONSTANT_VELOCITY
    q_px: float | None = None
    q_rad: float | None = None
    sigma_px: float = 0.5
    sigma_rad: float = 5.0e-3
    gate_probability: float | None = 0.9999
    reset_after_gated: int | None = 5
    initial_rate_sigma_px: float = 500.0
    initial_rate_sigma_rad: float = 2.0
    initial_accel_sigma_px: float = 2000.0
    initial_accel_sigma_rad: float = 10.0

    def __post_init__(self):
        if not isinstance(self.model, MotionModel):
            raise ConfigError(f"model: expected a MotionModel, got {self.model!r}")
        defaults = DEFAULT_SPECTRAL_DENSITY[self.model]
        for key in ("q_px", "q_rad"):
            if getattr(self, key) is None:
                object.__setattr__(self, key, defaults[key])
        for key in ("q_px", "q_rad", "sigma_px", "sigma_rad", "initial_rate_sigma_px",
                    "initial_rate_sigma_rad", "initial_accel_sigma_px", "initial_accel_sigma_rad"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{key}: expected a finite number > 0, got {value!r}")
        p = self.gate_probability
        if p is not None and not (isinstance(p, float) and 0.0 < p < 1.0):
            raise ConfigError(f"gate_probability: expected a float in (0, 1) or None, got {p!r}")
        n = self.reset_after_gated
        if n is not None and not (isinstance(n, int) and n >= 1):
            raise ConfigError(f"reset_after_gated: expected an int >= 1 or None, got {n!r}")

    @property
    def gate_threshold(self) -> float:
        """NIS threshold: the chi-square quantile with 6 degrees of freedom (inf without a gate)."""
        if self.gate_probability is None:
            return math.inf
        from scipy.stats import chi2  # imported when first needed: scipy.stats costs a worker ~0.3-0.9 s

        return float(chi2.ppf(self.gate_probability, DIM_W))


@dataclass(frozen=True)
class TargetFilterLog:
    """Frozen record of one :meth:`TargetFilter.update` call.

    Attributes
    ----------
    event : FilterEvent
    innovation : (6,) px, rad
        Measurement minus prediction, angle part wrapped to (-pi, pi]; NaN for a missed detection.
    nis : float
        Normalised innovation squared ``yᵀ S⁻¹ y``; NaN for a missed detection.
    gated : bool
        True if the measurement was rejected by the gate (events GATED and RESET).
    n_gated : int
        Measurements rejected so far (cumulative, resets included).
    """

    event: FilterEvent
    innovation: np.ndarray = field(repr=False)
    nis: float
    gated: bool
    n_gated: int


class TargetFilter:
    """Kalman filter on the target's 6D visual pose; the one adapter around filterpy.

    Predict at the control rate with :meth:`predict` (any ``dt``), correct at the vision rate with
    :meth:`update` (``None`` for a missed detection). See the module docstring for the state layout.

    Angles: before an update the measured angles are unwrapped against the predicted ones,
    ``θ_z ← θ_pred + wrap(θ_z − θ_pred)``, so the state stays continuous across ±pi and
    :attr:`W` returns **continuous** angles (its derivative is :attr:`W_dot`). Wrap them with
    :func:`stereo6d.conventions.wrap_angle` where an angle in (-pi, pi] is needed.

    Gate: with innovation ``y`` and its covariance ``S = H P Hᵀ + R``, an update is rejected when
    ``yᵀ S⁻¹ y > chi2.ppf(gate_probability, 6)`` (Bar-Shalom et al. 2001, §5.4).

    Parameters
    ----------
    W0 : (6,) px, rad
        Initial visual pose of the target (e.g. its first measurement).
    config : TargetFilterConfig
    W_dot0 : (6,) px/s, rad/s, optional
        Initial rates, zero by default.
    """

    def __init__(self, W0: np.ndarray, config: TargetFilterConfig = TargetFilterConfig(),
                 W_dot0: np.ndarray | None = None):
        if not isinstance(config, TargetFilterConfig):
            raise ConfigError(f"config: expected a TargetFilterConfig, got {type(config).__name__}")
        self.config = config
        c = config
        self._m = c.model.order
        self._n = DIM_W * self._m
        self._q = _per_axis(c.q_px, c.q_rad)
        self._gate = c.gate_threshold
        sigma0 = [_per_axis(c.sigma_px, c.sigma_rad),
                  _per_axis(c.initial_rate_sigma_px, c.initial_rate_sigma_rad),
                  _per_axis(c.initial_accel_sigma_px, c.initial_accel_sigma_rad)][: self._m]
        self._P0 = np.diag(np.concatenate(sigma0) ** 2)
        # imported when first needed: filterpy's __init__ imports all of it, scipy.stats included
        # (~0.3-0.9 s), which a process that never filters should not pay
        from filterpy.kalman import KalmanFilter

        self._kf = KalmanFilter(dim_x=self._n, dim_z=DIM_W)
        self._kf.H = np.hstack([np.eye(DIM_W), np.zeros((DIM_W, self._n - DIM_W))])
        self._R_default = np.diag(_per_axis(c.sigma_px, c.sigma_rad) ** 2)
        self._kf.R = self._R_default.copy()
        self._dt_cached: float | None = None
        self.n_gated = 0
        self.n_updates = 0
        self._consecutive_gated = 0
        self._elapsed = 0.0  # time predicted so far [s], the clock of the gated measurements
        self._last_gated: tuple[np.ndarray, float] | None = None
        self.reset(W0, W_dot0)

    def reset(self, W0: np.ndarray, W_dot0: np.ndarray | None = None) -> None:
        """Restart the filter at ``W0`` (6,) [px, rad] with rates ``W_dot0`` (6,) (default zero),
        zero second derivatives and the initial covariance. Counters are kept."""
        x = np.zeros(self._n)
        x[:DIM_W] = as_array(W0, "W0", (DIM_W,))
        if W_dot0 is not None:
            x[DIM_W : 2 * DIM_W] = as_array(W_dot0, "W_dot0", (DIM_W,))
        self._kf.x = x
        self._kf.P = self._P0.copy()
        self._consecutive_gated = 0
        self._last_gated = None

    def predict(self, dt: float) -> None:
        """Propagate the state by ``dt`` [s] >= 0: ``x ← F x``, ``P ← F P Fᵀ + Q`` (see
        :func:`transition_matrix`, :func:`process_noise`)."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0.0):
            raise ConfigError(f"dt: expected a finite number >= 0 [s], got {dt!r}")
        if dt != self._dt_cached:
            # the control loop repeats the same dt; rebuilding F and Q each tick would dominate
            self._kf.F = transition_matrix(self.config.model, dt)
            self._kf.Q = process_noise(self.config.model, dt, self._q)
            self._dt_cached = dt
        self._kf.predict()
        self._elapsed += dt

    def update(self, W_measured: np.ndarray | None, R: np.ndarray | None = None) -> TargetFilterLog:
        """Correct the state with a measured visual pose, or do nothing on a missed detection.

        Parameters
        ----------
        W_measured : (6,) px, rad, or None
            Measured ``W_target``; angles in any range (they are unwrapped against the prediction).
            ``None`` means the target was not detected in this frame.
        R : (6, 6) px², px rad, rad², optional
            Covariance of this measurement (e.g. ``σ_uv² J Jᵀ`` with ``J = dW/duv`` of
            :meth:`stereo6d.visual_space.VisualSpace.measurement_jacobian`: stereo depth makes
            ``z_s`` and the out-of-plane angles far noisier than ``x_s, y_s``). Default: the
            configured ``diag(sigma_px², sigma_rad²)``. Used for the gate too.

        Returns
        -------
        TargetFilterLog
        """
        if W_measured is None:
            return TargetFilterLog(FilterEvent.MISSED, _frozen(np.full(DIM_W, np.nan)), math.nan, False,
                                   self.n_gated)
        z = as_array(W_measured, "W_measured", (DIM_W,)).copy()
        x_W = self._kf.x[:DIM_W]
        z[ANGLES] = x_W[ANGLES] + wrap_angle(z[ANGLES] - x_W[ANGLES])
        y = z - x_W
        R_z = self._R_default if R is None else as_array(R, "R", (DIM_W, DIM_W))
        S = self._kf.P[:DIM_W, :DIM_W] + R_z
        nis = float(y @ np.linalg.solve(S, y))
        if nis > self._gate:
            self.n_gated += 1
            self._consecutive_gated += 1
            limit = self.config.reset_after_gated
            if limit is not None and self._consecutive_gated >= limit:
                _LOG.info("target filter reset after %d consecutive gated measurements (NIS %.3g)",
                          self._consecutive_gated, nis)
                self.reset(z, self._gated_rate(z))
                event = FilterEvent.RESET
            else:
                _LOG.debug("target measurement gated: NIS %.3g > %.3g", nis, self._gate)
                self._last_gated = (z, self._elapsed)
                event = FilterEvent.GATED
            return TargetFilterLog(event, _frozen(y), nis, True, self.n_gated)
        self._kf.update(z, R=R_z)
        self.n_updates += 1
        self._consecutive_gated = 0
        self._last_gated = None
        return TargetFilterLog(FilterEvent.UPDATED, _frozen(y), nis, False, self.n_gated)

    def _gated_rate(self, z: np.ndarray) -> np.ndarray | None:
        """Rates (6,) [px/s, rad/s] from the previous gated measurement to ``z`` (angle part
        wrapped), or None without one or without time between them."""
        if self._last_gated is None:
            return None
        z_prev, t_prev = self._last_gated
        dt = self._elapsed - t_prev
        if not dt > 0.0:
            return None
        d = z - z_prev
        d[ANGLES] = wrap_angle(d[ANGLES])
        return d / dt

    def extrapolate(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mean of the state predicted ``dt`` [s] >= 0 ahead, ``F(dt) x``, without changing the filter.

        ``W(dt) = W + dt W_dot + dt²/2 W_ddot``, ``W_dot(dt) = W_dot + dt W_ddot``, ``W_ddot(dt) =
        W_ddot`` (``W_ddot = 0`` for constant velocity): the same mean as :meth:`predict`, so reading
        it at every control step between frames equals predicting at the control rate (only the
        covariance, which no one reads between frames, is not propagated).

        Returns
        -------
        W : (6,) px, rad (continuous angles)
        W_dot : (6,) px/s, rad/s
        W_ddot : (6,) px/s², rad/s²
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0.0):
            raise ConfigError(f"dt: expected a finite number >= 0 [s], got {dt!r}")
        x = self._kf.x
        W, W_dot = x[:DIM_W], x[DIM_W : 2 * DIM_W]
        if self._m < 3:
            return W + dt * W_dot, W_dot.copy(), np.zeros(DIM_W)
        W_ddot = x[2 * DIM_W : 3 * DIM_W]
        return W + dt * W_dot + 0.5 * dt * dt * W_ddot, W_dot + dt * W_ddot, W_ddot.copy()

    @property
    def state(self) -> np.ndarray:
        """Copy of the state vector x (n,), layout in the module docstring."""
        return self._kf.x.copy()

    @property
    def P(self) -> np.ndarray:
        """Copy of the state covariance (n, n), same layout as :attr:`state`."""
        return self._kf.P.copy()

    @property
    def W(self) -> np.ndarray:
        """Estimated visual pose (6,) [px, rad]; angles continuous (not wrapped)."""
        return self._kf.x[:DIM_W].copy()

    @property
    def W_dot(self) -> np.ndarray:
        """Estimated rate of W (6,) [px/s, rad/s]."""
        return self._kf.x[DIM_W : 2 * DIM_W].copy()

    @property
    def W_ddot(self) -> np.ndarray:
        """Estimated second derivative of W (6,) [px/s², rad/s²]; zeros for constant velocity."""
        if self._m < 3:
            return np.zeros(DIM_W)
        return self._kf.x[2 * DIM_W : 3 * DIM_W].copy()


def _per_axis(px: float, rad: float) -> np.ndarray:
    """(6,) vector with ``px`` on the position axes of W and ``rad`` on its angle axes."""
    return np.array([px, px, px, rad, rad, rad], dtype=float)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


class VisualRateObserver:
    """Complementary estimate of the end-effector's visual rate and pose (the sliding-mode law's
    :attr:`stereo6d.control.sliding_mode.RateSource.MEASURED`).

    The model rate ``u = J_img_hat J_R q_dot`` (px/s, rad/s) is exact up to the unknown
    ``Q = J_img J_img_hat^-1``; the true rate is ``W_s_dot = u + b`` with ``b = (Q - I) u`` plus
    whatever moves the marker in the images without ``q_dot`` (the rig moved by hand). The
    observer is a Kalman filter on ``W_s`` with ``u`` as a known input and ``b`` a random walk::

        W_model(t) = W_s(t0) + int_t0^t u dt            per control step (:meth:`advance`)
        d_k        = W_s,meas(t_k) - W_model(t_k)        per frame (:meth:`update`)
        d          ~ constant velocity, rate b           TargetFilter on d
        tau b_hat_dot = d_dot_hat_k - b_hat              per control step, d_dot_hat_k of the last frame
        W_s_hat_k  = W_model(t_k) + d_hat_k              filtered pose at the capture time

    (a Kalman filter on ``[W_s, b]`` with ``W_s_dot = u + b`` is the same filter on ``d``). The fast
    part of the motion comes from ``u`` at the control rate, only the slow discrepancy from the
    30 ms images: ``b_hat`` needs no difference of images and no model of the arm's accelerations,
    and ``W_s_hat`` follows the arm without the filter's lag while smoothing the detection noise
    of ``W_s`` (``z_s`` above all). Measurement covariance ``R = sigma_uv^2 J J^T`` with
    ``J = dW_s/duv`` (:meth:`stereo6d.visual_space.VisualSpace.measurement_jacobian`). A frame with
    a latency is compared with ``W_model(t_k) = W_model(t) - (t - t_k) u``.

    Mutable (one instance per run, carried in the controller's state,
    :class:`stereo6d.control.sliding_mode.SmcControllerState`).

    Parameters
    ----------
    W_s0 : (6,) px, rad
        First measured visual pose, at ``t0``.
    t0 : float, s
        Its capture time.
    config : TargetFilterConfig
        The constant-velocity filter on ``d`` (the law's ``rate_q_px``, ``rate_q_rad``).
    tau_s : float >= 0, s
        Time constant of the low-pass from the filter's rate of ``d`` to ``b_hat`` (0: none).
    b0 : (6,) px/s, rad/s, optional
        Initial bias (e.g. the previous estimate when restarting after lost features); zero by default.

    Raises
    ------
    ConfigError
        ``tau_s`` negative or not finite.
    """

    def __init__(self, W_s0: np.ndarray, t0: float, config: TargetFilterConfig, tau_s: float,
                 b0: np.ndarray | None = None):
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ConfigError(f"VisualRateObserver.tau_s: expected a finite value >= 0, got {tau_s}")
        W_s0 = as_array(W_s0, "W_s0", (6,))
        b = np.zeros(6) if b0 is None else as_array(b0, "b0", (6,)).copy()
        self.tau = tau_s
        self._dt_gain = (math.nan, 1.0)  # (dt, 1 - exp(-dt / tau)) of the last control period
        self.filter = TargetFilter(np.zeros(6), config, W_dot0=b)
        self._W_model = W_s0.copy()
        self._u = np.zeros(6)
        self._t = self.t_frame = float(t0)
        self.bias = b
        self._d_dot = b
        self.W_s = W_s0.copy()

    def advance(self, W_s_dot_model: np.ndarray, dt: float) -> None:
        """Integrate the model rate ``u`` (6,) [px/s, rad/s] over one control period ``dt`` [s] and
        move ``b_hat`` towards the last frame's rate of ``d`` (first-order low-pass, continuous)."""
        self._W_model += dt * W_s_dot_model
        self._u = W_s_dot_model
        self._t += dt
        if dt != self._dt_gain[0]:
            self._dt_gain = (dt, 1.0 if self.tau == 0.0 else -math.expm1(-dt / self.tau))
        self.bias = self.bias + self._dt_gain[1] * (self._d_dot - self.bias)

    def update(self, t_frame: float, W_s_meas: np.ndarray | None, R: np.ndarray | None = None) -> None:
        """Correct with the frame captured at ``t_frame`` [s]: ``W_s_meas`` (6,) [px, rad] with
        covariance ``R`` (6, 6), or None (not measured: prediction only)."""
        dt = t_frame - self.t_frame
        if not dt > 0.0:
            return
        self.filter.predict(dt)
        self.t_frame = t_frame
        W_model = self._W_model - (self._t - t_frame) * self._u
        self.filter.update(None if W_s_meas is None else W_s_meas - W_model, R)
        d, self._d_dot, _ = self.filter.extrapolate(0.0)
        W_s = W_model + d
        W_s[3:] = wrap_angle(W_s[3:])  # the filter's angles are continuous
        self.W_s = W_s
