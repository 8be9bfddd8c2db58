"""Tests of stereo6d.control.sliding_mode: surface terms, damped inverse, analytic q_ddot_r, and closed
loops on a pure-pinocchio arm (aba at 1 kHz, control at 4 ms) with an exact 6D visual map."""

from dataclasses import replace

import numpy as np
import pybullet_data
import pytest

from stereo6d import numdiff, se3
from stereo6d.control.sliding_mode import (
    RateSource,
    SlidingModeGains,
    SlidingModeVariant,
    SmcInputs,
    SurfaceState,
    damped_inverse,
    init_smc_state,
    joint_reference,
    make_smc_params,
    sliding_surface_step,
    smc_torque_step,
    velocity_step,
    visual_error,
)
from stereo6d.dynamics import Payload, load_arm
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError

URDF = pybullet_data.getDataPath() + "/xarm/xarm6_robot.urdf"
RHO = 6.7e3  # px/m, f/B of the default rig
DT_CONTROL, DT_PHYSICS = 0.004, 0.001
Q0 = np.array([0.2, -0.5, -1.3, 0.3, 1.2, 0.2])
Q_GOAL = Q0 + np.array([0.4, 0.25, -0.3, -0.7, 0.5, 0.6])
R_V_B = se3.look_at([1.2, -0.3, 0.6], [0.35, 0.0, 0.5])[:3, :3].T  # virtual frame = left camera
R_V_B_HAT = se3.exp_so3(np.radians(30.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)) @ R_V_B  # 30 deg wrong


# ------------------------------------------------------------------ exact visual map (test oracle)
def euler_rate_matrix(theta):
    """``omega = T(theta) theta_dot`` for ZYX angles (method.md §2)."""
    _, b, g = theta
    return np.array([[np.cos(g) * np.cos(b), -np.sin(g), 0.0], [np.sin(g) * np.cos(b), np.cos(g), 0.0], [-np.sin(b), 0.0, 1.0]])


def visual_pose(T_b_marker, R_V_b=R_V_B):
    return np.concatenate([RHO * R_V_b @ T_b_marker[:3, 3], se3.euler_zyx(R_V_b @ T_b_marker[:3, :3])])


def j_img(W_s, R_V_b, rho):
    J = np.zeros((6, 6))
    J[:3, :3] = rho * R_V_b
    J[3:, 3:] = np.linalg.solve(euler_rate_matrix(W_s[3:]), R_V_b)
    return J


def make_arm():
    flange = load_arm(URDF)
    R_b_flange = flange.marker_pose(Q0)[:3, :3]
    # mount the marker so that its visual orientation at Q0 is (10, -15, 20) deg, far from beta = 90 deg
    R_flange_marker = R_b_flange.T @ R_V_B.T @ se3.from_euler_zyx(np.radians([10.0, -15.0, 20.0]))
    return load_arm(URDF, se3.make_T(R_flange_marker, [0.0, 0.0, 0.05]))


ARM = make_arm()


def test_visual_oracle_jacobian_against_finite_differences():
    T = ARM.marker_pose(Q0)
    J_num = numdiff.numjac_pose(visual_pose, T, 1e-6, side="mixed")
    np.testing.assert_allclose(j_img(visual_pose(T), R_V_B, RHO), J_num, rtol=1e-6, atol=1e-4)


def simulate(variant, *, T_end, payload=0.0, theta_scale=0.5, vision_period=DT_CONTROL, track=None, gains=None,
             tau_scale=1.0):
    """Closed loop: true arm (optionally with payload) integrated with aba at 1 kHz, the law at 4 ms on
    the nominal model, W_s from the exact visual map held between vision frames, J_img_hat with the
    rig rotation 30 deg wrong. ``track(t) -> (W_sd, Wd_dot, Wd_ddot)``; default: reach Q_GOAL's pose.
    The law's torque limits are ``tau_scale`` times the URDF's."""
    true_arm = ARM if payload == 0.0 else ARM.with_payload(Payload(payload, np.array([0.0, 0.0, 0.05])))
    gains = replace(gains or SlidingModeGains(), variant=variant)
    theta_hat0 = theta_scale * ARM.theta
    params = make_smc_params(ARM, Q0, theta_hat0, gains)
    if tau_scale != 1.0:
        params = replace(params, tau_max=tau_scale * ARM.tau_max)
    state = init_smc_state(theta_hat0)
    W_goal = visual_pose(ARM.marker_pose(Q_GOAL))
    if track is None:
        track = lambda t: (W_goal, np.zeros(6), np.zeros(6))  # noqa: E731
    q, q_dot = Q0.copy(), np.zeros(6)
    n_vision = round(vision_period / DT_CONTROL)
    out = {k: [] for k in ("t", "e_px", "e_deg", "tau", "saturated", "theta_hat_norm", "S_s")}
    for k in range(round(T_end / DT_CONTROL)):
        t = k * DT_CONTROL
        W_true = visual_pose(ARM.marker_pose(q))
        if k % n_vision == 0:  # a vision frame: W_s and J_img_hat held until the next one
            W_s = W_true
            J_img_hat = j_img(W_s, R_V_B_HAT, RHO)
            J_img_hat_inv = np.linalg.inv(J_img_hat)
        W_sd, Wd_dot, Wd_ddot = track(t)
        inputs = SmcInputs(q, q_dot, W_s, J_img_hat, J_img_hat_inv, W_sd, Wd_dot, Wd_ddot)
        tau, state, log = smc_torque_step(state, inputs, ARM, params, DT_CONTROL)
        e = visual_error(W_true, W_sd)
        for key, value in (("t", t), ("e_px", np.linalg.norm(e[:3])), ("e_deg", np.degrees(np.abs(e[3:]).max())),
                           ("tau", tau), ("saturated", log.saturated.any()), ("theta_hat_norm", log.theta_hat_norm),
                           ("S_s", np.abs(log.S_s).max())):
            out[key].append(value)
        for _ in range(round(DT_CONTROL / DT_PHYSICS)):
            q_dot = q_dot + DT_PHYSICS * true_arm.forward_dynamics(q, q_dot, tau)
            q = q + DT_PHYSICS * q_dot
    return {k: np.array(v) for k, v in out.items()}


def convergence_rate(run, lo=50.0, hi=1.0):
    """Slope [1/s] of log(position error) between the times it crosses ``lo`` and ``hi`` px."""
    i0, i1 = np.argmax(run["e_px"] < lo), np.argmax(run["e_px"] < hi)
    return -np.polyfit(run["t"][i0:i1], np.log(run["e_px"][i0:i1]), 1)[0]


def high_frequency_energy(tau, t_from, f_min=20.0):
    """Sum over joints of the torque power above ``f_min`` [Hz] after ``t_from`` [s]."""
    x = tau[round(t_from / DT_CONTROL):]
    spectrum = np.fft.rfft(x - x.mean(axis=0), axis=0)
    f = np.fft.rfftfreq(len(x), DT_CONTROL)
    return float((np.abs(spectrum[f > f_min]) ** 2).sum())


def sinusoid_track(W0, amplitude, freq_hz=0.5):
    w = 2.0 * np.pi * freq_hz

    def track(t):
        return W0 + amplitude * np.sin(w * t), amplitude * w * np.cos(w * t), -amplitude * w**2 * np.sin(w * t)

    return track


# --------------------------------------------------------------------------------- unit tests
def test_visual_error_wraps_angles():
    dW = visual_error(np.array([10.0, 0, 0, np.pi - 0.1, 0, 0]), np.array([0.0, 0, 0, -np.pi + 0.1, 0, 0]))
    np.testing.assert_allclose(dW, [10.0, 0, 0, -0.2, 0, 0], atol=1e-12)


def test_surface_has_no_reaching_phase_and_decays():
    gains = SlidingModeGains()
    rng = np.random.default_rng(0)
    dW, dW_dot = rng.normal(size=6) * 100, rng.normal(size=6) * 10
    state = SurfaceState()
    _, _, state, log = sliding_surface_step(state, dW, dW_dot, np.zeros(6), np.zeros(6), 0.004, gains)
    np.testing.assert_allclose(log.S_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(log.S_d, dW_dot + gains.alpha * dW)
    S0 = log.S_d
    sigma = np.zeros(6)
    for k in range(1, 50):
        dW = rng.normal(size=6)
        Wr_dot, Wr_ddot, state, log = sliding_surface_step(state, dW, dW_dot, np.ones(6), np.zeros(6), 0.004, gains)
        np.testing.assert_allclose(log.S_d, S0 * np.exp(-gains.kappa * 0.004 * k))
        sigma = sigma + 0.004 * np.tanh(gains.lam * log.S_s)
        np.testing.assert_allclose(log.sigma, sigma)
        gamma = np.r_[[gains.gamma] * 3, [gains.gamma_rot] * 3]
        np.testing.assert_allclose(Wr_dot, 1.0 - gains.alpha * dW + log.S_d - gamma * sigma)
        switch = np.tanh(gains.lam * log.S_s)
        np.testing.assert_allclose(Wr_ddot, -gains.alpha * dW_dot - gains.kappa * log.S_d - gamma * switch)


def test_first_order_surface_is_plain():
    gains = SlidingModeGains(variant=SlidingModeVariant.FIRST_ORDER_SIGN)
    dW, dW_dot = np.arange(6.0), np.ones(6)
    Wr_dot, Wr_ddot, state, log = sliding_surface_step(SurfaceState(), dW, dW_dot, np.zeros(6), np.zeros(6), 0.004, gains)
    np.testing.assert_allclose(Wr_dot, -gains.alpha * dW)
    np.testing.assert_allclose(Wr_ddot, -gains.alpha * dW_dot)
    np.testing.assert_allclose(log.S_s, dW_dot + gains.alpha * dW)


def test_damped_inverse():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(6, 6))
    inv = damped_inverse(J, 1e-3, 0.05)
    np.testing.assert_allclose(inv.J_inv, np.linalg.inv(J), atol=1e-10)
    assert inv.mu == 0.0
    s = np.linalg.svd(J, compute_uv=False)
    assert s[0] / s[-1] <= inv.cond <= 6 * s[0] / s[-1]
    U, s, Vt = np.linalg.svd(J)
    s[-1] = 1e-4
    J_near = U @ np.diag(s) @ Vt
    near = damped_inverse(J_near, 0.02, 0.05)
    mu2 = 0.05**2 * (1 - (1e-4 / 0.02) ** 2)
    np.testing.assert_allclose(near.J_inv, Vt.T @ np.diag(s / (s**2 + mu2)) @ U.T, atol=1e-9)
    assert near.mu == pytest.approx(np.sqrt(mu2))
    s[-1] = 0.0
    assert np.isfinite(damped_inverse(U @ np.diag(s) @ Vt, 0.02, 0.05).J_inv).all()
    with pytest.raises(DegenerateGeometryError):
        damped_inverse(U @ np.diag(s) @ Vt, 0.02, 0.0)


def test_analytic_q_ddot_r_matches_finite_difference():
    # along q(t) = Q0 + t v with Wr_dot(t) = a + t b and a fixed J_img_hat, q_ddot_r = d/dt q_dot_r
    rng = np.random.default_rng(2)
    v, a, b = rng.normal(size=6), rng.normal(size=6) * 100, rng.normal(size=6) * 100
    J_img_hat = j_img(visual_pose(ARM.marker_pose(Q0)), R_V_B_HAT, RHO)

    def q_dot_r(t):
        q = Q0 + t * v
        return joint_reference(np.linalg.inv(ARM.marker_jacobian(q)), np.linalg.inv(J_img_hat), a + t * b, b)[0]

    J_R, J_R_dot = ARM.marker_jacobian_and_rate(Q0, v)
    _, q_ddot_r = joint_reference(np.linalg.inv(J_R), np.linalg.inv(J_img_hat), a, b, J_R_dot)
    np.testing.assert_allclose(q_ddot_r, numdiff.numjac(lambda t: q_dot_r(t[0]), np.zeros(1), 1e-6)[:, 0], rtol=1e-6, atol=1e-7)


def test_torque_step_log_saturation_and_adaptation():
    theta_hat0 = 0.5 * ARM.theta
    W_s = visual_pose(ARM.marker_pose(Q0))
    inputs = SmcInputs.checked(Q0, np.full(6, 0.3), W_s, j_img(W_s, R_V_B_HAT, RHO), W_s + np.r_[300.0, 300.0, 300.0, 0.0, 0.0, 0.0], np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(inputs.J_img_hat_inv @ inputs.J_img_hat, np.eye(6), atol=1e-9)
    for variant in SlidingModeVariant:
        params = make_smc_params(ARM, Q0, theta_hat0, SlidingModeGains(variant=variant))
        tau, state, log = smc_torque_step(init_smc_state(theta_hat0), inputs, ARM, params, DT_CONTROL)
        assert tau.shape == (6,) and log.S_q.shape == (6,) and log.saturated.dtype == bool
        assert np.all(np.abs(tau) <= params.tau_max)
        changed = not np.array_equal(state.theta_hat, theta_hat0)
        assert changed == (variant is SlidingModeVariant.ADAPTIVE_SECOND_ORDER)
        tight = replace(params, tau_max=np.full(6, 1e-9))
        tau, _, log = smc_torque_step(init_smc_state(theta_hat0), inputs, ARM, tight, DT_CONTROL)
        assert log.saturated.all() and np.allclose(np.abs(tau), 1e-9, rtol=0, atol=1e-15)


def test_boundary_errors():
    with pytest.raises(ConfigError):
        SlidingModeGains(alpha=0.0)
    with pytest.raises(ConfigError):
        SlidingModeGains(variant="adaptive")
    with pytest.raises(ShapeError):
        SmcInputs.checked(Q0, Q0, np.zeros(5), np.eye(6), np.zeros(6), np.zeros(6), np.zeros(6))
    with pytest.raises(ShapeError):
        SmcInputs.checked(Q0, Q0[:5], np.zeros(6), np.eye(6), np.zeros(6), np.zeros(6), np.zeros(6))
    with pytest.raises(ShapeError):
        SmcInputs.checked(Q0, Q0, np.zeros(6), np.eye(6), np.full(6, np.nan), np.zeros(6), np.zeros(6))
    with pytest.raises(DegenerateGeometryError):
        SmcInputs.checked(Q0, Q0, np.zeros(6), np.zeros((6, 6)), np.zeros(6), np.zeros(6), np.zeros(6))
    with pytest.raises(ConfigError):
        SlidingModeGains(gamma_theta_floor=(1.0, 1.0))
    with pytest.raises(ConfigError):
        make_smc_params(ARM, Q0, -ARM.theta)


# ------------------------------------------------------------------------------- closed loops
def test_velocity_level_free_flying_marker_converges():
    # kinematic plant: the marker moves with the commanded twist exactly (J_R = I)
    T_b_marker = ARM.marker_pose(Q0)
    W_sd = visual_pose(ARM.marker_pose(Q_GOAL))
    state, twist = SurfaceState(), np.zeros(6)
    for _ in range(round(3.0 / DT_CONTROL)):
        W_s = visual_pose(T_b_marker)
        twist, state, log = velocity_step(state, W_s, j_img(W_s, R_V_B_HAT, RHO), np.eye(6), twist, W_sd, np.zeros(6), DT_CONTROL)
        T_b_marker = se3.make_T(se3.exp_so3(DT_CONTROL * twist[3:]) @ T_b_marker[:3, :3], T_b_marker[:3, 3] + DT_CONTROL * twist[:3])
    e = visual_error(visual_pose(T_b_marker), W_sd)
    assert np.linalg.norm(e[:3]) < 1.0 and np.degrees(np.abs(e[3:]).max()) < 0.1


def test_adaptive_law_converges_exponentially_with_30ms_vision():
    run = simulate(SlidingModeVariant.ADAPTIVE_SECOND_ORDER, T_end=3.5, vision_period=0.032)
    assert run["e_px"][0] > 400 and run["e_deg"][0] > 30
    assert run["e_px"][-1] < 1.0 and run["e_deg"][-1] < 0.1
    assert convergence_rate(run) > 3.0  # measured 6.4 /s
    assert not run["saturated"].any()
    # no reaching phase: S_s starts at zero
    assert run["S_s"][0] == 0.0


def test_anti_windup_recovers_from_a_long_saturation():
    # torque limits at 0.33 of the URDF's, just above what holding the arm needs, and the estimate
    # starting at half the parameters: gravity is undercompensated, the torque clips, and S_q stays
    # large while it does. Integrated on it, |Theta_hat| winds up (measured 1.4e5 x its initial norm
    # after 2 s, clipped 93 % of the time) and the arm falls off (4800 px at 2 s; the simulation
    # leaves finite numbers later); with conditional integration the clipping ends at 0.23 s and
    # the error is below 1 px from 1.5 s (0.11 px at 6 s)
    runs = {aw: simulate(SlidingModeVariant.ADAPTIVE_SECOND_ORDER, T_end=6.0 if aw else 2.0, vision_period=0.032,
                         tau_scale=0.33, gains=SlidingModeGains(anti_windup=aw)) for aw in (False, True)}
    plain, guarded = runs[False], runs[True]
    assert plain["saturated"].mean() > 0.5 and plain["e_px"][-1] > 1000.0
    assert plain["theta_hat_norm"].max() > 1e4 * plain["theta_hat_norm"][0]
    last_clipped = guarded["t"][np.flatnonzero(guarded["saturated"])[-1]]
    assert guarded["saturated"].any() and last_clipped < 0.5
    assert guarded["e_px"][-1] < 0.3 and np.all(guarded["e_px"][guarded["t"] >= 3.0] < 1.0)
    assert guarded["theta_hat_norm"].max() < 2.0 * guarded["theta_hat_norm"][0]
    # unclipped, the option changes nothing
    free = simulate(SlidingModeVariant.ADAPTIVE_SECOND_ORDER, T_end=0.5, vision_period=0.032, gains=SlidingModeGains(anti_windup=True))
    base = simulate(SlidingModeVariant.ADAPTIVE_SECOND_ORDER, T_end=0.5, vision_period=0.032)
    assert not free["saturated"].any()
    np.testing.assert_array_equal(free["tau"], base["tau"])


def test_anti_windup_freezes_the_integrators_on_a_clipped_step():
    theta_hat0 = ARM.theta.copy()
    W0, W_goal = visual_pose(ARM.marker_pose(Q0)), visual_pose(ARM.marker_pose(Q_GOAL))
    inputs = SmcInputs.checked(Q0, np.full(6, 0.3), W0, j_img(W0, R_V_B, RHO), W_goal, np.zeros(6), np.zeros(6))
    state = init_smc_state(theta_hat0)._replace(surface=SurfaceState(np.zeros(6), 0.1, np.full(6, 0.01)))
    for aw, tau_scale in ((False, 1.0), (True, 1.0), (False, 0.05), (True, 0.05)):
        params = replace(make_smc_params(ARM, Q0, theta_hat0, SlidingModeGains(anti_windup=aw)), tau_max=tau_scale * ARM.tau_max)
        tau, new, log = smc_torque_step(state, inputs, ARM, params, DT_CONTROL)
        clipped = log.saturated.any()
        assert clipped == (tau_scale < 1.0)
        frozen = aw and clipped
        assert np.array_equal(new.theta_hat, theta_hat0) == frozen
        assert np.array_equal(new.surface.sigma, state.surface.sigma) == frozen
        assert np.all(np.abs(tau) <= params.tau_max)


def _a_step_towards_the_goal():
    """``(theta_hat0, q_dot, inputs, state)`` of one torque-law step at Q0, moving, towards Q_GOAL's
    visual pose, with a surface already integrating."""
    theta_hat0 = ARM.theta.copy()
    W0, W_goal = visual_pose(ARM.marker_pose(Q0)), visual_pose(ARM.marker_pose(Q_GOAL))
    q_dot = np.full(6, 0.3)
    inputs = SmcInputs.checked(Q0, q_dot, W0, j_img(W0, R_V_B, RHO), W_goal, np.zeros(6), np.zeros(6))
    state = init_smc_state(theta_hat0)._replace(surface=SurfaceState(np.zeros(6), 0.1, np.full(6, 0.01)))
    return theta_hat0, q_dot, inputs, state


def test_the_joint_reference_is_kept_within_its_speed_limit_direction_kept():
    theta_hat0, q_dot, inputs, state = _a_step_towards_the_goal()
    references = {}
    for fraction, aw in ((None, True), (1e-3, False), (1e-3, True)):
        params = make_smc_params(ARM, Q0, theta_hat0, SlidingModeGains(anti_windup=aw, joint_speed_fraction=fraction))
        _, new, log = smc_torque_step(state, inputs, ARM, params, DT_CONTROL)
        references[fraction, aw] = q_dot - log.S_q  # S_q = q_dot - q_dot_r
        if fraction is not None:
            assert np.max(np.abs(references[fraction, aw]) / (fraction * ARM.v_max)) == pytest.approx(1.0)
            assert np.array_equal(new.surface.sigma, state.surface.sigma) == aw  # anti-windup: sigma held
    free = references[None, True]
    assert np.max(np.abs(free) / (1e-3 * ARM.v_max)) > 1.0  # the unscaled reference is beyond it
    scaled = references[1e-3, True]
    np.testing.assert_allclose(scaled / np.linalg.norm(scaled), free / np.linalg.norm(free), atol=1e-12)
    with pytest.raises(ConfigError, match="joint_speed_fraction"):
        SlidingModeGains(joint_speed_fraction=1.5)


def test_the_joint_limit_damper_slows_the_reference_towards_a_near_limit_and_stops_it_inside_the_margin():
    theta_hat0, q_dot, inputs, state = _a_step_towards_the_goal()
    gains = SlidingModeGains(anti_windup=True, joint_limit_influence_rad=0.5, joint_limit_margin_rad=0.05)
    params = make_smc_params(ARM, Q0, theta_hat0, gains)
    q_lo, q_hi, k = params.limit_damper
    np.testing.assert_allclose(q_lo, ARM.q_lower + 0.05)
    np.testing.assert_allclose(q_hi, ARM.q_upper - 0.05)
    np.testing.assert_allclose(k, ARM.v_max / 0.45)

    def reference(damper):
        _, new, log = smc_torque_step(state, inputs, ARM, replace(params, limit_damper=damper), DT_CONTROL)
        return q_dot - log.S_q, new

    free, _ = reference(None)
    # Q0 is far from the arm's limits: the damper leaves the reference as it is
    np.testing.assert_array_equal(reference(params.limit_damper)[0], free)
    j = int(np.argmax(np.abs(free)))
    toward = np.sign(free[j])
    for distance in (0.3, 0.1, 0.06):  # from the limit's margin, within the influence distance
        lo, hi = np.full(6, -np.inf), np.full(6, np.inf)
        if toward > 0:
            hi[j] = Q0[j] + distance
        else:
            lo[j] = Q0[j] - distance
        bound = k[j] * distance
        assert abs(free[j]) > bound  # the free reference would run into the limit
        damped, new = reference((lo, hi, k))
        assert abs(damped[j]) == pytest.approx(bound)  # at the damper's speed towards the limit
        np.testing.assert_allclose(damped / np.linalg.norm(damped), free / np.linalg.norm(free), atol=1e-12)
        assert np.array_equal(new.surface.sigma, state.surface.sigma)  # held: no wind-up
    # inside the margin and pushed on: the whole reference stops
    lo, hi = np.full(6, -np.inf), np.full(6, np.inf)
    (hi if toward > 0 else lo)[j] = Q0[j] - 0.01 * toward
    damped, _ = reference((lo, hi, k))
    np.testing.assert_array_equal(damped, np.zeros(6))
    # moving away from the limit is never slowed
    lo, hi = np.full(6, -np.inf), np.full(6, np.inf)
    (lo if toward > 0 else hi)[j] = Q0[j] - 0.01 * toward
    np.testing.assert_array_equal(reference((lo, hi, k))[0], free)
    with pytest.raises(ConfigError, match="joint_limit_influence_rad"):
        SlidingModeGains(joint_limit_influence_rad=0.04, joint_limit_margin_rad=0.05)


@pytest.mark.slow
def test_first_order_sign_law_chatters():
    # same exact model for both, so both converge and only the switching differs
    smooth = simulate(SlidingModeVariant.ADAPTIVE_SECOND_ORDER, T_end=4.0, theta_scale=1.0)
    sign = simulate(SlidingModeVariant.FIRST_ORDER_SIGN, T_end=4.0, theta_scale=1.0)
    assert sign["e_px"][-1] < 5.0
    ratio = high_frequency_energy(sign["tau"], 1.0) / high_frequency_energy(smooth["tau"], 1.0)
    assert ratio >= 1.5e4  # measured 3.4e4


@pytest.mark.slow
def test_adaptation_beats_fixed_parameters_with_unknown_payload():
    W0 = visual_pose(ARM.marker_pose(Q0))
    track = sinusoid_track(W0, np.r_[80.0, 60.0, 40.0, np.radians([5.0, 5.0, 5.0])])
    rms = {}
    for variant in (SlidingModeVariant.ADAPTIVE_SECOND_ORDER, SlidingModeVariant.NON_ADAPTIVE):
        run = simulate(variant, T_end=10.0, payload=2.0, theta_scale=1.0, track=track)
        rms[variant] = np.sqrt(np.mean(run["e_px"][run["t"] >= 4.0] ** 2))
    # measured 4.6 px against 1597 px (0.0029x)
    assert rms[SlidingModeVariant.ADAPTIVE_SECOND_ORDER] < 0.008 * rms[SlidingModeVariant.NON_ADAPTIVE]
    assert rms[SlidingModeVariant.ADAPTIVE_SECOND_ORDER] < 10.0


# ------------------------------------------------------------------- the controller, closed loop
#: The marker of the closed loops below: a centred square listed from its (+x, +y) corner,
#: anticlockwise, so its points define the arm's marker frame.
MARKER_SQUARE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])


class PinocchioStereoArm:
    """Torque- or velocity-controlled pinocchio arm (aba at 1 kHz) watched by an exact stereo rig;
    features blanked (NaN, not visible) between ``lost_from`` and ``lost_to`` [s]."""

    def __init__(self, command_kind, lost=(np.inf, np.inf), P_ee=None):
        from stereo6d.camera import PinholeCamera
        from stereo6d.plants import FreeFlyingEndEffector
        from stereo6d.stereo import StereoRig

        self.command_kind = command_kind
        self.rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
        self.T_b_cl = se3.look_at([1.2, -0.3, 0.6], [0.35, 0.0, 0.5])
        P_ee = MARKER_SQUARE if P_ee is None else P_ee  # the marker points in the arm's marker frame
        self.camera = FreeFlyingEndEffector(self.rig, self.T_b_cl, P_ee, ARM.marker_pose(Q0))
        self.q, self.dq, self.time, self.lost = Q0.copy(), np.zeros(6), 0.0, lost

    def features_at(self, T):
        return self.camera.features_at(T)

    def observe(self):
        from stereo6d.plants import Observation, View

        obs = self.features_at(ARM.marker_pose(self.q))
        if self.lost[0] <= self.time < self.lost[1]:
            return Observation(self.time, tuple(View(np.full((4, 2), np.nan), np.zeros(4, bool)) for _ in obs.views))
        return Observation(self.time, obs.views)

    def joint_state(self):
        from stereo6d.plants import JointState

        return JointState(self.q.copy(), self.dq.copy())

    def apply(self, command, dt):
        from stereo6d.plants import CommandKind

        for _ in range(round(dt / DT_PHYSICS)):
            if self.command_kind is CommandKind.JOINT_TORQUE:
                self.dq = self.dq + DT_PHYSICS * ARM.forward_dynamics(self.q, self.dq, command)
            else:
                self.dq = np.asarray(command, float)
            self.q = self.q + DT_PHYSICS * self.dq
        self.time += dt

    def true_pose(self):
        return ARM.marker_pose(self.q)


def run_controller(command_kind, T_end, lost=(np.inf, np.inf), variant=SlidingModeVariant.ADAPTIVE_SECOND_ORDER):
    from stereo6d import runner
    from stereo6d.control.sliding_mode import SlidingModeController
    from stereo6d.visual_space import VisualSpace

    plant = PinocchioStereoArm(command_kind, lost)
    space = VisualSpace(plant.rig)
    goal = plant.features_at(ARM.marker_pose(Q_GOAL))
    W_sd = space.pose(goal.views[0].uv, goal.views[1].uv)
    R_assumed = se3.exp_so3(np.radians(30.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)) @ plant.T_b_cl[:3, :3]
    controller = SlidingModeController(ARM, space, R_assumed, W_sd, gains=SlidingModeGains(variant=variant),
                                       theta_hat0=0.5 * ARM.theta, command_kind=command_kind)
    settings = runner.LoopSettings(control_period=DT_CONTROL, vision_period=0.03, max_steps=round(T_end / DT_CONTROL),
                                   feature_tolerance_px=None, on_features_lost="continue")
    return plant, runner.run(plant, controller, settings, desired=goal, T_desired=ARM.marker_pose(Q_GOAL))


def test_controller_regulates_on_exact_stereo_features():
    from stereo6d.plants import CommandKind

    _, result = run_controller(CommandKind.JOINT_TORQUE, 3.0)
    tr = result.trace
    assert result.status.value == "completed"
    e_px, e_deg = np.linalg.norm(tr["dW"][:, :3], axis=1), np.degrees(np.abs(tr["dW"][:, 3:]).max(axis=1))
    assert e_px[0] > 300 and e_px[-1] < 1.0 and e_deg[-1] < 0.1
    assert tr["feature_error_px"][-1] < 0.5 and tr["position_error_m"][-1] < 1e-3
    # documented log keys and shapes
    for key, shape in (("W_s", (6,)), ("W_sd", (6,)), ("dW", (6,)), ("S_s", (6,)), ("sigma", (6,)), ("tau", (6,)),
                       ("S_q", (6,)), ("theta_hat_norm", ()), ("cos_beta_s", ()), ("cond_J_R", ()), ("cond", ()),
                       ("saturated", ()), ("holding", ())):
        assert tr[key].shape[1:] == shape, key
    np.testing.assert_allclose(tr["tau"], tr["command"])
    assert np.all(tr["cos_beta_s"] > 0.5) and not tr["holding"].any()
    assert abs(tr["theta_hat_norm"][-1] - tr["theta_hat_norm"][0]) > 1e-6  # adapted
    np.testing.assert_allclose(tr["S_s"][0], 0.0, atol=1e-9)


def test_controller_holds_while_features_are_lost_and_resumes():
    from stereo6d.plants import CommandKind

    plant, result = run_controller(CommandKind.JOINT_TORQUE, 3.5, lost=(0.3, 0.8))
    tr = result.trace
    t = tr["t"]
    holding = tr["holding"]
    # lost frames are seen from the first frame after 0.3 s until the first frame after 0.8 s
    assert holding[(t > 0.35) & (t < 0.8)].all() and not holding[t < 0.3].any() and not holding[t > 0.9].any()
    # no integration while holding: sigma and Theta_hat frozen
    held = np.flatnonzero(holding)
    np.testing.assert_array_equal(tr["sigma"][held[0]], tr["sigma"][held[-1]])
    np.testing.assert_array_equal(tr["theta_hat_norm"][held[0]], tr["theta_hat_norm"][held[-1]])
    # the joint-space hold stops the arm (moving at ~0.3 m/s when the features go) within a few cm
    # although its gravity estimate is about half the true one (Theta_hat(0) = Theta / 2)
    assert abs(tr["position_error_m"][held[-1]] - tr["position_error_m"][held[0]]) < 0.08
    e_px = np.linalg.norm(tr["dW"][:, :3], axis=1)
    assert e_px[-1] < 1.0
    assert [e["event"] for e in result.events] == ["features_lost", "features_recovered"]


def test_velocity_level_controller_on_joints():
    from stereo6d.plants import CommandKind

    _, result = run_controller(CommandKind.JOINT_VELOCITY, 3.0)
    tr = result.trace
    assert np.linalg.norm(tr["dW"][-1, :3]) < 1.0 and np.degrees(np.abs(tr["dW"][-1, 3:]).max()) < 0.1
    assert np.isnan(tr["tau"]).all()


def test_controller_boundary_errors():
    from stereo6d.control.sliding_mode import SlidingModeController, from_trajectory
    from stereo6d.plants import CommandKind, JointState
    from stereo6d.visual_space import VisualSpace

    plant = PinocchioStereoArm(CommandKind.JOINT_TORQUE)
    space = VisualSpace(plant.rig)
    with pytest.raises(ConfigError):
        SlidingModeController(ARM, space, np.eye(3), np.zeros(6), command_kind=CommandKind.EE_TWIST)
    with pytest.raises(ShapeError):
        SlidingModeController(ARM, space, 2 * np.eye(3), np.zeros(6))
    bad = SlidingModeController(ARM, space, plant.T_b_cl[:3, :3], from_trajectory(lambda t: (np.zeros(5), np.zeros(6), np.zeros(6))))
    obs = plant.observe()
    with pytest.raises(ConfigError):
        bad.initial_state(obs, None)
    state = bad.initial_state(obs, plant.joint_state())
    with pytest.raises(ShapeError):
        bad.step(state, obs, plant.joint_state(), 0.0, DT_CONTROL)
    with pytest.raises(ShapeError):
        bad.step(state, obs, JointState(np.zeros(5), np.zeros(5)), 0.0, DT_CONTROL)


def test_adaptation_gain_groups():
    from stereo6d.control.sliding_mode import adaptation_gain

    gains = SlidingModeGains(gamma_theta=2.0, gamma_theta_floor=(1.0, 0.1, 0.01))
    Gamma = adaptation_gain(np.arange(20.0), gains)
    floor = np.array([1.0, 0.1, 0.1, 0.1] + [0.01] * 6)
    np.testing.assert_allclose(Gamma, 2.0 * (np.arange(20.0) ** 2 + np.tile(floor, 2)))


# ------------------------------------------------------------------------ measured visual rate
def test_bias_enters_the_surface_and_the_reference():
    theta_hat0 = ARM.theta
    W_s = visual_pose(ARM.marker_pose(Q0))
    b = np.r_[30.0, -20.0, 10.0, 0.01, 0.0, -0.02]
    J = j_img(W_s, R_V_B_HAT, RHO)
    plain = SmcInputs.checked(Q0, np.full(6, 0.1), W_s, J, W_s + 5.0, np.zeros(6), np.zeros(6))
    biased = plain._replace(W_s_dot_bias=b)
    params = make_smc_params(ARM, Q0, theta_hat0)
    _, _, log0 = smc_torque_step(init_smc_state(theta_hat0), plain, ARM, params, DT_CONTROL)
    _, _, log1 = smc_torque_step(init_smc_state(theta_hat0), biased, ARM, params, DT_CONTROL)
    np.testing.assert_allclose(log1.S - log0.S, b, atol=1e-9)
    np.testing.assert_allclose(log0.W_s_dot_model, J @ ARM.marker_jacobian(Q0) @ np.full(6, 0.1), rtol=1e-12)
    # first step: S_d = S, so Wr_dot = S - alpha dW (+0) and the reference asks the model for Wr_dot - b
    np.testing.assert_allclose(J @ ARM.marker_jacobian(Q0) @ (np.full(6, 0.1) - log1.S_q),
                               log1.S - SlidingModeGains().alpha * log1.dW - b, rtol=1e-9, atol=1e-6)
    with pytest.raises(ShapeError):
        SmcInputs.checked(Q0, Q0, W_s, J, W_s, np.zeros(6), np.zeros(6), W_s_dot_bias=np.zeros(5))
    assert SlidingModeGains(rate_source="measured").rate_source is RateSource.MEASURED
    with pytest.raises(ConfigError):
        SlidingModeGains(rate_source="images")
    with pytest.raises(ConfigError):
        SlidingModeGains(filtered_pose=1)


#: A visual task at constant velocity under a rig rotation assumed 35 deg wrong (the two tests below).
TASK_RATE = np.r_[120.0, -80.0, 60.0, 0.0, 0.0, 0.05]
R_RIG_ERROR = se3.exp_so3(np.radians(35.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0))


def _track_constant_rate_task(gains, P_ee=None, marker_points=None):
    """3 s of the torque law on the pinocchio arm, W_sd moving at TASK_RATE (at the frame's capture
    time, as TargetTracker does), the rig assumed R_RIG_ERROR off, the marker ``P_ee`` on the arm
    (default MARKER_SQUARE) and ``marker_points`` told to the controller: (plant, space, trace)."""
    from stereo6d import runner
    from stereo6d.control.sliding_mode import SlidingModeController
    from stereo6d.plants import CommandKind
    from stereo6d.visual_space import VisualSpace

    plant = PinocchioStereoArm(CommandKind.JOINT_TORQUE, P_ee=P_ee)
    space = VisualSpace(plant.rig)
    W0 = space.pose(*(view.uv for view in plant.observe().views))
    controller = SlidingModeController(ARM, space, R_RIG_ERROR @ plant.T_b_cl[:3, :3],
                                       lambda t, obs: (W0 + TASK_RATE * obs.t, TASK_RATE, np.zeros(6)),
                                       gains=gains, theta_hat0=ARM.theta, marker_points=marker_points)
    settings = runner.LoopSettings(control_period=DT_CONTROL, vision_period=0.03, max_steps=round(3.0 / DT_CONTROL),
                                   feature_tolerance_px=None)
    return plant, space, runner.run(plant, controller, settings).trace


def _steady_error_px(trace) -> float:
    late = trace["t"] >= 2.0
    return float(np.sqrt(np.mean(np.sum(trace["dW"][late, :3] ** 2, axis=1))))


def test_measured_rate_removes_the_residual_of_a_wrong_rig_rotation():
    # MODEL keeps (I - Q^-1) v / alpha, MEASURED removes it
    from stereo6d.target_tracking import miscalibration_residual

    steady = {}
    for source in RateSource:
        plant, _, tr = _track_constant_rate_task(SlidingModeGains(rate_source=source))
        steady[source] = _steady_error_px(tr)
        if source is RateSource.MODEL:
            predicted = miscalibration_residual(plant.T_b_cl[None, :3, :3], R_RIG_ERROR @ plant.T_b_cl[:3, :3], np.eye(3),
                                                TASK_RATE[None], SlidingModeGains().alpha, True)[0]
            assert steady[source] == pytest.approx(predicted, rel=0.01)  # measured 8.150 px, predicted 8.114 (0.44 %)
            assert np.isnan(tr["W_s_dot_bias"]).all()
        else:
            assert np.isfinite(tr["W_s_dot_bias"]).all() and np.isfinite(tr["W_s_filtered"]).all()
    assert steady[RateSource.MEASURED] < 0.01 * steady[RateSource.MODEL]  # measured 0.024 px vs 8.15 px


# ------------------------------------------------------------------------ estimated rig rotation
def test_estimated_rig_rotation_removes_the_residual_without_the_observer():
    # the same wrong assumption: ESTIMATED takes R_V_b from each frame's marker and the forward
    # kinematics, so J_img_hat is right and the model-rate law keeps no residual
    from stereo6d.control.sliding_mode import RigRotation

    steady = {}
    for rig_rotation in RigRotation:
        plant, space, tr = _track_constant_rate_task(SlidingModeGains(rig_rotation=rig_rotation.value, rig_tau_s=0.05))
        steady[rig_rotation] = _steady_error_px(tr)
        if rig_rotation is RigRotation.ESTIMATED:
            R_true = space.frame.R_V_cl @ plant.T_b_cl[:3, :3].T
            err = [np.degrees(np.linalg.norm(se3.log_so3(R_true.T @ R))) for R in tr["R_V_b_hat"]]
            assert max(err) < 1e-6  # exact features: every frame's estimate is the true orientation
        else:
            assert "R_V_b_hat" not in tr
    assert steady[RigRotation.ASSUMED] > 5.0  # px; the residual of the test above (8.15 px)
    assert steady[RigRotation.ESTIMATED] < 0.05 * steady[RigRotation.ASSUMED]  # measured 0.03 px vs 8.15 px


@pytest.mark.parametrize("layout", ["rotated", "offset"])
def test_a_marker_layout_other_than_the_marker_frame_is_carried_into_J_R_and_the_rig_estimate(layout):
    # the square listed from its next corner (its points' frame turned 90 deg about z), or the square
    # off the marker frame's origin by (3, -2, 1) cm; ESTIMATED takes R_V_b from the marker and J_R
    # at its frame
    from stereo6d.visual_space import marker_points_frame

    P = np.roll(MARKER_SQUARE, 1, axis=0) if layout == "rotated" else MARKER_SQUARE + [0.03, -0.02, 0.01]
    T_m_s = marker_points_frame(P)
    assert (np.degrees(np.linalg.norm(se3.log_so3(T_m_s[:3, :3]))), np.linalg.norm(T_m_s[:3, 3])) == (
        pytest.approx(90.0) if layout == "rotated" else 0.0, 0.0 if layout == "rotated" else pytest.approx(np.sqrt(0.0014)))
    gains = SlidingModeGains(rig_rotation="estimated", rig_tau_s=0.05)
    plant, space, told = _track_constant_rate_task(gains, P, marker_points=P)
    R_true = space.frame.R_V_cl @ plant.T_b_cl[:3, :3].T
    err = [np.degrees(np.linalg.norm(se3.log_so3(R_true.T @ R))) for R in told["R_V_b_hat"]]
    assert len(told["t"]) == round(3.0 / DT_CONTROL) and max(err) < 1e-6
    assert _steady_error_px(told) < 0.1  # measured 0.027 px (rotated), 0.030 px (offset); the square's 0.030
    # not told, the controller takes the marker frame for the points' frame: the rotated layout is a
    # 90 deg rig error (the arm runs off; the run stopped at 1.44 s), the offset one a J_R at the
    # wrong point (measured 1.16 px steady)
    _, _, untold = _track_constant_rate_task(gains, P)
    if layout == "rotated":
        R_hat = untold["R_V_b_hat"][np.isfinite(untold["R_V_b_hat"]).all(axis=(1, 2))]
        assert np.degrees(np.linalg.norm(se3.log_so3(R_true.T @ R_hat[0]))) == pytest.approx(90.0)
        assert len(untold["t"]) < round(3.0 / DT_CONTROL)
    else:
        assert _steady_error_px(untold) > 0.5


def _torque_arm_seen():
    """``(plant, space, obs, W, R_true)``: the torque-driven pinocchio arm, its visual space, its
    first observation and visual pose, and the true rotation ``R_V_b`` of the rig."""
    from stereo6d.plants import CommandKind
    from stereo6d.visual_space import VisualSpace

    plant = PinocchioStereoArm(CommandKind.JOINT_TORQUE)
    space = VisualSpace(plant.rig)
    obs = plant.observe()
    W = space.pose(*(view.uv for view in obs.views))
    R_true = space.frame.R_V_cl @ plant.T_b_cl[:3, :3].T
    return plant, space, obs, W, R_true


def test_estimated_rig_rotation_low_pass_and_errors():
    from stereo6d.control.sliding_mode import RigRotation, SlidingModeController
    from stereo6d.plants import Observation

    plant, space, obs, W, R_true = _torque_arm_seen()
    controller = SlidingModeController(ARM, space, np.eye(3), W, gains=SlidingModeGains(rig_rotation="estimated", rig_tau_s=0.1))
    first = controller.frame(obs, Q0)
    np.testing.assert_allclose(first.R_V_b, R_true, atol=1e-9)  # no previous frame: this frame's estimate
    # from a previous estimate 20 deg off, one 30 ms frame moves a fraction 1 - exp(-0.3) of the way
    R_off = se3.exp_so3(np.radians(20.0) * np.array([0.0, 0.0, 1.0])) @ R_true
    previous = first._replace(obs=Observation(obs.t - 0.03, obs.views, obs.target_views), R_V_b=R_off)
    nxt = controller.frame(obs, Q0, previous)
    left = np.degrees(np.linalg.norm(se3.log_so3(R_true.T @ nxt.R_V_b)))
    assert left == pytest.approx(20.0 * np.exp(-0.3), rel=1e-6)
    np.testing.assert_allclose(nxt.J_img_hat[:3, :3], space.rho * nxt.R_V_b)
    with pytest.raises(ConfigError):
        controller.frame(obs)  # no joint positions
    with pytest.raises(ConfigError):
        SlidingModeGains(rig_rotation="calibrated")
    with pytest.raises(ConfigError):
        SlidingModeGains(rig_tau_s=-0.1)
    assert SlidingModeGains().rig_rotation is RigRotation.ASSUMED


# ------------------------------------------------------- the measured-rate observer's loop vs the rig error
#: The regulation of the sweep below: from the start pose to OFFSET away (26.9 px, about 0.9 deg).
OFFSET = np.r_[20.0, -15.0, 10.0, 0.01, -0.01, 0.015]
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0), "xy": (1.0, 1.0, 0.0)}
#: E8's former measured-rate variant (E5's plain observer with its filtered pose), its
#: assumed-measured variant (the scaled residual observer, raw pose) and the paper's law.
PLAIN = dict(rate_source="measured", rate_tau_s=0.03, filtered_pose=True)
SCALED = dict(rate_source="measured", rate_tau_s=0.3, rate_rig_scaled=True, rate_q_px=1e7, rate_q_rad=30.0)
MODEL = dict(rate_source="model")


def _regulate(phi_deg, axis, command_kind, gains, T_end=4.0):
    """Regulation to OFFSET with the rig assumed ``phi_deg`` off about the base ``axis``, exact
    features at 30 ms: the largest position error [px] in each second of the run."""
    from stereo6d import runner
    from stereo6d.control.sliding_mode import SlidingModeController
    from stereo6d.visual_space import VisualSpace

    plant = PinocchioStereoArm(command_kind)
    space = VisualSpace(plant.rig)
    W0 = space.pose(*(view.uv for view in plant.observe().views))
    R_error = se3.exp_so3(np.radians(phi_deg) * np.asarray(AXES[axis]) / np.linalg.norm(AXES[axis]))
    controller = SlidingModeController(ARM, space, R_error @ plant.T_b_cl[:3, :3], W0 + OFFSET, gains=SlidingModeGains(**gains),
                                       theta_hat0=ARM.theta, command_kind=command_kind)
    settings = runner.LoopSettings(control_period=DT_CONTROL, vision_period=0.03, max_steps=round(T_end / DT_CONTROL),
                                   feature_tolerance_px=None, on_features_lost="continue")
    try:
        tr = runner.run(plant, controller, settings).trace
    except ShapeError:  # the arm ran off to non-finite joint states: diverged
        return np.full(round(T_end), np.inf)
    e = np.linalg.norm(tr["dW"][:, :3], axis=1)
    e = np.where(np.isfinite(e), e, np.inf)  # the markers left the views
    t = tr["t"]
    return np.array([e[(t >= k) & (t < k + 1)].max() if np.any((t >= k) & (t < k + 1)) else np.inf for k in range(round(T_end))])


def decays(w):
    """Below half the initial error all through the last two seconds (slow ringing allowed)."""
    return max(w[-2:]) < 0.5 * w[0]


def diverges(w):
    return w[-1] > w[0]


def test_the_plain_observer_loop_diverges_far_inside_the_bound_where_the_model_rate_law_holds():
    # ideal arm (velocity-controlled): the model-rate law decays at 70 deg about every axis (measured
    # 26.9 px -> 0.02, 0.04, 0.03 px in the 4th second about z, x, y), the plain observer diverges at 60 deg
    from stereo6d.plants import CommandKind

    for axis in ("x", "y", "z"):
        assert decays(_regulate(70.0, axis, CommandKind.JOINT_VELOCITY, MODEL)), axis
    assert decays(_regulate(30.0, "xy", CommandKind.JOINT_VELOCITY, PLAIN))
    assert diverges(_regulate(60.0, "xy", CommandKind.JOINT_VELOCITY, PLAIN))


def test_the_scaled_observer_loop_holds_to_its_stated_margin_on_the_ideal_arm():
    # the margin stated in VisualRateObserver's notes: 80 deg about every axis (measured 4th-second
    # errors 1.06, 0.79, 0.59 px about z, x, y), and at 85 deg about z it still decays (5.2 px) where
    # the model-rate law diverges (188 px)
    from stereo6d.plants import CommandKind

    for axis in ("x", "y", "z"):
        w = _regulate(80.0, axis, CommandKind.JOINT_VELOCITY, SCALED)
        assert decays(w) and w[-1] < 0.05 * w[0], (axis, w)
    assert decays(_regulate(85.0, "z", CommandKind.JOINT_VELOCITY, SCALED))
    assert diverges(_regulate(85.0, "z", CommandKind.JOINT_VELOCITY, MODEL))


def test_on_the_torque_arm_the_plain_observer_diverges_at_40_deg_and_the_scaled_one_holds_to_50_deg():
    # E8's ringing after a 40 deg rig move, reproduced without rendering: the pinocchio torque arm,
    # regulation (measured: plain 24 -> 82 px from the 1st to the 4th second at 40 deg about (1, 1, 0);
    # scaled 0.06 px in the 4th second at 50 deg about each axis). Its stated margin: at 60 deg about z
    # it stays at 16 px, where the model-rate law decays (0.06 px); about x, y and (1, 1, 0) it decays
    from stereo6d.plants import CommandKind

    assert diverges(_regulate(40.0, "xy", CommandKind.JOINT_TORQUE, PLAIN))
    for axis in ("x", "y", "z", "xy"):
        w = _regulate(50.0, axis, CommandKind.JOINT_TORQUE, SCALED)
        assert decays(w) and w[-1] < 0.01 * w[0], (axis, w)
    assert not decays(_regulate(60.0, "z", CommandKind.JOINT_TORQUE, SCALED))
    assert decays(_regulate(60.0, "z", CommandKind.JOINT_TORQUE, MODEL))
    assert decays(_regulate(60.0, "xy", CommandKind.JOINT_TORQUE, SCALED))


def test_the_scaled_observer_still_removes_the_residual_of_a_wrong_rig_rotation():
    # its fixed point is the plain observer's: b = (I - Q^-1) Wr_dot, whatever its loop gain
    _, _, model = _track_constant_rate_task(SlidingModeGains(rate_source="model"))
    _, _, scaled = _track_constant_rate_task(SlidingModeGains(**SCALED))
    assert _steady_error_px(scaled) < 0.01 * _steady_error_px(model)


def test_the_scaled_loop_gain_is_the_inverse_of_the_rig_error_the_marker_implies():
    from stereo6d.control.sliding_mode import SlidingModeController
    from stereo6d.visual_space import image_jacobian

    plant, space, obs, W, R_true = _torque_arm_seen()
    for gains, scaled in ((SCALED, True), (PLAIN, False), ({**SCALED, "rig_rotation": "estimated"}, False)):
        controller = SlidingModeController(ARM, space, R_RIG_ERROR @ plant.T_b_cl[:3, :3], W, gains=SlidingModeGains(**gains))
        frame = controller.frame(obs, Q0)
        if scaled:
            Q = image_jacobian(W[3:], R_true, space.rho) @ frame.J_img_hat_inv
            np.testing.assert_allclose(frame.rate_loop_gain @ Q, np.eye(6), atol=1e-9)
        else:
            assert frame.rate_loop_gain is None
