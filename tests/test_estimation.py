"""Tests of stereo6d.estimation: the target Kalman filter against filterpy's functional form and on
synthetic target motion (line, circle, dropped frames, outliers)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from stereo6d.conventions import wrap_angle
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.estimation import (
    FilterEvent,
    MotionModel,
    TargetFilter,
    TargetFilterConfig,
    TargetFilterLog,
    VisualRateObserver,
    process_noise,
    transition_matrix,
)
from stereo6d.trajectories import CircleTrajectory, ConstantTrajectory, SmoothStart

MODELS = [MotionModel.CONSTANT_VELOCITY, MotionModel.CONSTANT_ACCELERATION]
DT_CONTROL = 0.004
DT_VISION = 0.030
SIGMA_PX = 0.5
SIGMA_RAD = 0.005


def _to_derivative_order(M_by_axis: np.ndarray, m: int) -> np.ndarray:
    """Permute a matrix from filterpy's per-axis order [x x' x'' y y' ...] to ours [x y ... x' y' ...]."""
    perm = np.array([axis * m + d for d in range(m) for axis in range(6)])
    return M_by_axis[np.ix_(perm, perm)]


@pytest.mark.parametrize("model", MODELS)
def test_process_noise_matches_filterpy_and_composes(model):
    m = model.order
    q = np.array([3.0e4, 2.0e4, 1.0e4, 0.5, 0.7, 0.9])
    dt = 0.017
    # oracle: filterpy's per-axis blocks (order_by_dim), each scaled by its own density
    blocks = [Q_continuous_white_noise(m, dt, spectral_density=qi) for qi in q]
    Q_oracle = _to_derivative_order(np.block([[blocks[i] if i == j else np.zeros((m, m)) for j in range(6)]
                                              for i in range(6)]), m)
    np.testing.assert_allclose(process_noise(model, dt, q), Q_oracle, rtol=1e-13, atol=0)
    # many short predictions equal one long one (what predicting at 4 ms between 30 ms frames relies on)
    a, b = 0.011, 0.004
    F_b = transition_matrix(model, b)
    np.testing.assert_allclose(F_b @ transition_matrix(model, a), transition_matrix(model, a + b), atol=1e-15)
    np.testing.assert_allclose(F_b @ process_noise(model, a, q) @ F_b.T + process_noise(model, b, q),
                               process_noise(model, a + b, q), rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(transition_matrix(model, 0.0), np.eye(6 * m))


@pytest.mark.parametrize("model", MODELS)
def test_adapter_matches_filterpy_functional_form(model):
    """Same numbers as filterpy.kalman.predict/update on a seeded sequence that crosses +-pi, has
    missed detections and irregular dt."""
    rng = np.random.default_rng(7)
    cfg = TargetFilterConfig(model=model, q_px=2.0e4, q_rad=0.8, sigma_px=0.7, sigma_rad=0.01,
                             gate_probability=None)
    m = model.order
    W0 = np.array([10.0, -20.0, 3000.0, 0.2, -0.1, 3.1])
    filt = TargetFilter(W0, cfg)

    x = np.zeros(6 * m)
    x[:6] = W0
    sig0 = [[0.7] * 3 + [0.01] * 3, [500.0] * 3 + [2.0] * 3, [2000.0] * 3 + [10.0] * 3][:m]
    P = np.diag(np.concatenate(sig0) ** 2)
    R = np.diag([0.7**2] * 3 + [0.01**2] * 3)
    H = np.hstack([np.eye(6), np.zeros((6, 6 * (m - 1)))])
    q = np.array([2.0e4] * 3 + [0.8] * 3)
    F_1 = {2: lambda dt: np.array([[1, dt], [0, 1]]),
           3: lambda dt: np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])}[m]

    W_true = W0.copy()
    rate = np.array([40.0, -25.0, 5.0, 0.3, -0.2, 1.5])
    n_missed = 0
    for k in range(120):
        dt = float(rng.choice([DT_CONTROL, DT_CONTROL, 0.002, 0.006]))
        F = _to_derivative_order(np.kron(np.eye(6), F_1(dt)), m)
        Q_axes = [Q_continuous_white_noise(m, dt, qi) for qi in q]
        Q = _to_derivative_order(np.block([[Q_axes[i] if i == j else np.zeros((m, m)) for j in range(6)]
                                           for i in range(6)]), m)
        x, P = kf_predict(x, P, F, Q)
        filt.predict(dt)
        W_true = W_true + rate * dt
        if k % 7 == 6:
            if rng.uniform() < 0.25:
                log = filt.update(None)
                assert log.event is FilterEvent.MISSED
                n_missed += 1
            else:
                z = W_true + rng.normal(0.0, [0.7] * 3 + [0.01] * 3)
                z[3:] = wrap_angle(z[3:])  # as a detector would report it
                z_unwrapped = z.copy()
                z_unwrapped[3:] = x[3:6] + wrap_angle(z[3:] - x[3:6])
                x, P = kf_update(x, P, z_unwrapped, R, H)
                log = filt.update(z)
                assert log.event is FilterEvent.UPDATED
        np.testing.assert_allclose(filt.state, x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(filt.P, P, rtol=1e-10, atol=1e-10)
    assert n_missed > 0
    assert filt.W[5] > math.pi  # the yaw crossed +pi and the state stayed continuous
    assert filt.n_updates > 10


def _track(filt: TargetFilter, trajectory, rng, duration: float, drop: float = 0.0, outlier_at=None):
    """Run the filter at the control rate with measurements at the vision rate, predicting exactly
    to each frame time; return per-control-tick truth and estimates after the first frame."""
    t, next_frame = 0.0, DT_VISION
    truth, est, logs = [], [], []
    while t < duration - 1e-12:
        t_next = t + DT_CONTROL
        while next_frame <= t_next + 1e-12:
            filt.predict(next_frame - t)
            t = next_frame
            W_true = trajectory(t)[0]
            z = W_true + rng.normal(0.0, [SIGMA_PX] * 3 + [SIGMA_RAD] * 3)
            z[3:] = wrap_angle(z[3:])
            if outlier_at is not None and abs(t - outlier_at) < 1e-9:
                z = z + np.array([200.0, -150.0, 300.0, 0.8, 0.0, -0.5])
            logs.append(filt.update(None if rng.uniform() < drop else z))
            next_frame += DT_VISION
        filt.predict(t_next - t)
        t = t_next
        W_true, W_dot_true, _ = trajectory(t)
        truth.append((t, W_true, W_dot_true))
        est.append((filt.W, filt.W_dot))
    return truth, est, logs


def _rms_errors(truth, est, t_settle: float) -> dict[str, float]:
    keep = [i for i, (t, _, _) in enumerate(truth) if t >= t_settle]
    e_pos = np.array([est[i][0][:3] - truth[i][1][:3] for i in keep])
    e_ang = np.array([wrap_angle(est[i][0][3:] - truth[i][1][3:]) for i in keep])
    e_vel = np.array([est[i][1][:3] - truth[i][2][:3] for i in keep])
    e_rate = np.array([est[i][1][3:] - truth[i][2][3:] for i in keep])
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, axis=1))))  # noqa: E731
    return {"pos_px": rms(e_pos), "ang_rad": rms(e_ang), "vel_px_s": rms(e_vel), "rate_rad_s": rms(e_rate)}


def _line(t: float):
    W0 = np.array([-150.0, 80.0, 4000.0, 0.1, -0.2, 3.0])
    W_dot = np.array([120.0, -60.0, 30.0, 0.2, -0.1, 0.5])
    return W0 + W_dot * t, W_dot, np.zeros(6)


_CIRCLE = CircleTrajectory(np.array([0.0, 0.0, 4000.0, 0.1, -0.2, 3.0]), radius_px=100.0, frequency_hz=0.25,
                           angle_amplitude=np.array([0.2, 0.15, 0.3]), angle_frequency_hz=0.25)

# RMS bounds (after 0.5 s settling, evaluated at every 4 ms tick, both models, default process noise)
# for sigma = 0.5 px / 5 mrad per frame at 30 ms (raw measurement RMS: 0.87 px, 8.7 mrad; differencing
# raw frames would give 41 px/s). Measured with seed 11 at full rate: 0.91-1.25 px, 7.7-8.0 mrad,
# 19-37 px/s, 0.11-0.12 rad/s; with 30 % dropped frames 1.28-1.73 px, 10.8-11.5 mrad, 22-36 px/s,
# 0.12-0.14 rad/s.
BOUNDS = dict(pos_px=1.6, ang_rad=0.012, vel_px_s=50.0, rate_rad_s=0.16)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("name", ["line", "circle"])
@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_tracks_synthetic_motion(model, name, drop):
    trajectory = {"line": _line, "circle": _CIRCLE}[name]
    rng = np.random.default_rng(11)
    W0 = trajectory(0.0)[0] + np.array([2.0, -2.0, 1.0, 0.01, 0.01, -0.01])
    filt = TargetFilter(W0, TargetFilterConfig(model=model, sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD))
    truth, est, logs = _track(filt, trajectory, rng, duration=4.0, drop=drop)
    rms = _rms_errors(truth, est, t_settle=0.5)
    print(f"{name:6s} {model.name:21s} drop={drop:.1f} " + " ".join(f"{k}={v:.4g}" for k, v in rms.items()))
    # dropped frames widen the errors; the filter keeps tracking within 1.5x the full-rate bounds
    scale = 1.0 if drop == 0.0 else 1.5
    for key, bound in BOUNDS.items():
        assert rms[key] < scale * bound, (key, rms[key])
    n_missed = sum(log.event is FilterEvent.MISSED for log in logs)
    assert (n_missed == 0) if drop == 0.0 else (0.2 * len(logs) < n_missed < 0.4 * len(logs))
    assert filt.n_gated == 0  # nothing in a clean sequence is an outlier


@pytest.mark.parametrize("model", MODELS)
def test_follows_a_hand_moved_rig_without_gating(model):
    """method.md §4: the rig moved by 0.3 m / 35 deg over 2 s shifts the target's visual pose by
    about 2000 px and 0.6 rad; with the default noise densities no frame of it is gated."""
    W0 = np.array([0.0, 0.0, 4000.0, 0.1, -0.2, 0.3])
    rig = SmoothStart(W0, ConstantTrajectory(W0 + np.array([2000.0, -500.0, 300.0, 0.0, 0.3, 0.6])),
                      t0=0.5, duration=2.0)
    filt = TargetFilter(W0, TargetFilterConfig(model=model, sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD))
    truth, est, logs = _track(filt, rig, np.random.default_rng(1), duration=3.5)
    assert filt.n_gated == 0
    e_pos = max(np.linalg.norm(W[:3] - tr[1][:3]) for (W, _), tr in zip(est, truth))
    # measured: 4.3 px (CV), 3.4 px (CA) peak lag at the fastest part of the motion
    assert e_pos < 8.0


def test_gross_outlier_is_gated_and_logged():
    rng = np.random.default_rng(3)
    filt = TargetFilter(_line(0.0)[0], TargetFilterConfig(sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD))
    t_out = 60 * DT_VISION
    truth, est, logs = _track(filt, _line, rng, duration=3.0, outlier_at=t_out)
    gated = [log for log in logs if log.gated]
    assert len(gated) == 1 and gated[0].event is FilterEvent.GATED
    assert gated[0].nis > chi2.ppf(0.9999, 6)
    assert gated[0].innovation[0] == pytest.approx(200.0, abs=5.0)
    assert filt.n_gated == 1 and logs[-1].n_gated == 1
    # the estimate right after the outlier frame did not move towards it
    i = next(i for i, (t, _, _) in enumerate(truth) if t > t_out)
    assert np.linalg.norm(est[i][0][:3] - truth[i][1][:3]) < 3.0
    accepted = [log.nis for log in logs if log.event is FilterEvent.UPDATED]
    assert max(accepted) < chi2.ppf(0.9999, 6)


def test_consecutive_gated_measurements_reset_the_filter():
    cfg = TargetFilterConfig(sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD, reset_after_gated=3)
    W0 = np.array([0.0, 0.0, 4000.0, 0.0, 0.0, 0.0])
    filt = TargetFilter(W0, cfg)
    for _ in range(20):  # settle the covariance
        filt.predict(DT_VISION)
        filt.update(W0)
    jumped = W0 + np.array([400.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    events = []
    for _ in range(4):
        filt.predict(DT_VISION)
        events.append(filt.update(jumped).event)
    assert events == [FilterEvent.GATED, FilterEvent.GATED, FilterEvent.RESET, FilterEvent.UPDATED]
    assert filt.n_gated == 3
    np.testing.assert_allclose(filt.W, jumped, atol=1e-3)


def test_nis_is_chi_square_when_the_model_holds():
    """A target that follows the filter's own model gives a mean NIS of 6 (consistency)."""
    rng = np.random.default_rng(5)
    model = MotionModel.CONSTANT_VELOCITY
    cfg = TargetFilterConfig(model=model, q_px=1.0e4, q_rad=0.5, sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD,
                             gate_probability=None)
    q = np.array([1.0e4] * 3 + [0.5] * 3)
    F, Q = transition_matrix(model, DT_VISION), process_noise(model, DT_VISION, q)
    x_true = np.concatenate([[0.0, 0.0, 4000.0, 0.0, 0.0, 0.0], [50.0, 0.0, 0.0, 0.1, 0.0, 0.0]])
    filt = TargetFilter(x_true[:6], cfg, W_dot0=x_true[6:])
    nis = []
    for _ in range(600):
        x_true = F @ x_true + rng.multivariate_normal(np.zeros(12), Q)
        filt.predict(DT_VISION)
        nis.append(filt.update(x_true[:6] + rng.normal(0.0, [SIGMA_PX] * 3 + [SIGMA_RAD] * 3)).nis)
    mean_nis = float(np.mean(nis[50:]))
    # mean of 550 chi2(6) samples: standard error 6 * sqrt(2 / (6 * 550)) ~ 0.15
    assert 5.4 < mean_nis < 6.6


def test_outputs_shapes_and_cv_acceleration_is_zero():
    for model in MODELS:
        filt = TargetFilter(np.zeros(6), TargetFilterConfig(model=model))
        filt.predict(DT_CONTROL)
        assert filt.W.shape == filt.W_dot.shape == filt.W_ddot.shape == (6,)
        assert filt.state.shape == (6 * model.order,) and filt.P.shape == (6 * model.order,) * 2
    filt = TargetFilter(np.zeros(6), TargetFilterConfig(model=MotionModel.CONSTANT_VELOCITY))
    filt.update(np.ones(6))
    np.testing.assert_array_equal(filt.W_ddot, np.zeros(6))
    # returned arrays are copies: editing them does not touch the filter
    W = filt.W
    W[:] = 1e6
    assert np.all(filt.W < 10)


def test_log_record_is_frozen():
    filt = TargetFilter(np.zeros(6))
    log = filt.update(np.full(6, 0.1))
    assert isinstance(log, TargetFilterLog)
    with pytest.raises(dataclasses.FrozenInstanceError):
        log.nis = 0.0
    with pytest.raises(ValueError):
        log.innovation[0] = 1.0
    missed = filt.update(None)
    assert missed.event is FilterEvent.MISSED and math.isnan(missed.nis) and not missed.gated


def test_invalid_inputs_raise_typed_errors():
    with pytest.raises(ShapeError, match=r"W0: expected shape \(6,\)"):
        TargetFilter(np.zeros(5))
    filt = TargetFilter(np.zeros(6))
    with pytest.raises(ShapeError, match="W_measured"):
        filt.update(np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.nan]))
    with pytest.raises(ConfigError, match="dt"):
        filt.predict(-0.001)
    with pytest.raises(ConfigError, match="sigma_px"):
        TargetFilterConfig(sigma_px=0.0)
    with pytest.raises(ConfigError, match="gate_probability"):
        TargetFilterConfig(gate_probability=1.0)
    with pytest.raises(ConfigError, match="reset_after_gated"):
        TargetFilterConfig(reset_after_gated=0)
    with pytest.raises(ConfigError, match="model"):
        TargetFilterConfig(model="cv")
    assert math.isinf(TargetFilterConfig(gate_probability=None).gate_threshold)


def test_an_abrupt_start_resets_the_filter_with_the_new_rate():
    """A target at rest that starts at 600 px/s: two gated frames, then a restart whose rates are
    those of the two gated measurements, after which the frames are accepted."""
    cfg = TargetFilterConfig(sigma_px=SIGMA_PX, sigma_rad=SIGMA_RAD, reset_after_gated=2)
    W0 = np.array([0.0, 0.0, 4000.0, 0.0, 0.0, 0.0])
    rate = np.array([600.0, -300.0, 0.0, 0.0, 0.0, 0.5])
    filt = TargetFilter(W0, cfg)
    for _ in range(30):  # at rest: a small rate covariance
        filt.predict(DT_VISION)
        filt.update(W0)
    events = []
    for k in range(1, 8):
        filt.predict(DT_VISION)
        events.append(filt.update(W0 + k * DT_VISION * rate).event)
    assert events[:2] == [FilterEvent.GATED, FilterEvent.RESET]
    assert all(e is FilterEvent.UPDATED for e in events[2:])
    np.testing.assert_allclose(filt.W_dot, rate, rtol=1e-6, atol=1e-6)
    assert filt.n_gated == 2


# ------------------------------------------------------------------------ measured visual rate
def test_rate_observer_recovers_the_bias_and_the_pose():
    from stereo6d.control.sliding_mode import visual_error

    # true rate = model rate u + b, frames every 30 ms, control every 4 ms
    rng = np.random.default_rng(3)
    b, u = np.r_[40.0, -25.0, 10.0, 0.02, -0.01, 0.03], np.r_[100.0, 50.0, -30.0, 0.1, 0.0, -0.05]
    W0 = np.r_[10.0, 20.0, 5000.0, 0.3, -0.2, np.pi - 0.05]  # gamma_s crosses +-pi
    obs = VisualRateObserver(W0, 0.0, TargetFilterConfig(q_px=1e3, q_rad=1e-3), tau_s=0.1)
    W_true, t = W0.copy(), 0.0
    for k in range(1, 745):  # ends on a frame: W_s is the pose at the last capture time
        obs.advance(u, DT_CONTROL)
        W_true, t = W_true + DT_CONTROL * (u + b), k * DT_CONTROL
        if k % 8 == 0:  # 32 ms frames with 0.3 px / 3 mrad noise
            noisy = W_true + rng.normal(size=6) * np.r_[0.3, 0.3, 0.3, 3e-3, 3e-3, 3e-3]
            obs.update(t, visual_error(noisy, np.zeros(6)), np.diag(np.r_[[0.09] * 3, [9e-6] * 3]))
    assert np.all(np.abs(obs.bias - b) < np.r_[[3.0] * 3, [0.02] * 3]), obs.bias - b
    assert np.all(np.abs(visual_error(obs.W_s, W_true)) < np.r_[[1.0] * 3, [0.01] * 3]), visual_error(obs.W_s, W_true)
    assert -np.pi < obs.W_s[5] <= np.pi


def test_rate_observer_refuses_a_negative_time_constant():
    with pytest.raises(ConfigError, match="tau_s"):
        VisualRateObserver(np.zeros(6), 0.0, TargetFilterConfig(), tau_s=-1.0)


def test_importing_the_module_leaves_filterpy_and_scipy_stats_to_the_first_filter():
    import subprocess
    import sys

    code = ("import sys, stereo6d.estimation as e; lazy = ('filterpy', 'scipy.stats');"
            "before = [m for m in lazy if m in sys.modules]; e.TargetFilter(e.np.zeros(6));"
            "e.TargetFilterConfig(gate_probability=0.99).gate_threshold;"
            "sys.exit(before != [] or not all(m in sys.modules for m in lazy))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
