"""Adaptive second-order sliding-mode control in the 6D visual space (method.md §3), its velocity-level
form, the two comparison laws (non-adaptive, first-order sign) and the closed-loop controller that
runs them on a plant (:class:`SlidingModeController`).

Equations (method.md §3; Parra-Vega, Arimoto et al., "Dynamic sliding PID control for tracking of
robot manipulators", IEEE T-RA 2003; the stereo 6D form of Cai et al., IROS 2014)::

    dW    = W_s - W_sd(t)                       angles wrapped to (-pi, pi]
    S     = dW_dot + alpha dW                   dW_dot = J_img_hat J_R q_dot [+ b_hat] - W_sd_dot
    S_d   = S(t0) exp(-kappa (t - t0)),   S_s = S - S_d
    sigma = int tanh(lambda S_s) dt             explicit Euler at the control rate
    Wr_dot = W_sd_dot - alpha dW + S_d - gamma sigma
    q_dot_r = J_R^-1 J_img_hat^-1 (Wr_dot [- b_hat])   damped inverse of J_R near singularities
    S_q   = q_dot - q_dot_r
    tau   = -K_d S_q + Y_r(q, q_dot, q_dot_r, q_ddot_r) Theta_hat,   Theta_hat_dot = -Gamma Y_r^T S_q

One module per concept, each with the decisions [D] it takes where method.md leaves them open:

=====================  ==============================================================================
``gains``              :class:`SlidingModeGains`, the variants and the rate and rig-orientation sources
``surface``            ``dW``, ``S``, ``S_d``, ``sigma``, ``Wr_dot`` (:func:`sliding_surface_step`)
``joint_reference``    ``q_dot_r``, ``q_ddot_r`` (:func:`joint_reference`), the damped inverse of ``J_R``
``torque``             the torque law (:func:`smc_torque_step`), its gains, the hold (:func:`hold_torque`)
``velocity``           the velocity-level law (:func:`velocity_step`)
``controller``         :class:`SlidingModeController`: frames, desired poses, lost features, the observer
=====================  ==============================================================================

The measured visual rate ``b_hat`` is estimated by :class:`stereo6d.estimation.VisualRateObserver`;
the step benchmark ``smc_step_us`` is :func:`stereo6d.bench.smc_step_us`.
"""

from stereo6d.control.sliding_mode.controller import (
    DesiredProvider,
    SlidingModeController,
    SmcControllerState,
    VisionFrame,
    from_trajectory,
)
from stereo6d.control.sliding_mode.gains import (
    GAINS_TABLE,
    RateSource,
    RigRotation,
    SlidingModeGains,
    SlidingModeVariant,
    gains_with_overrides,
)
from stereo6d.control.sliding_mode.joint_reference import DampedInverse, damped_inverse, joint_reference
from stereo6d.control.sliding_mode.surface import SurfaceLog, SurfaceState, sliding_surface_step, visual_error
from stereo6d.control.sliding_mode.torque import (
    SmcInputs,
    SmcLog,
    SmcParams,
    SmcState,
    adaptation_gain,
    hold_torque,
    init_smc_state,
    make_smc_params,
    smc_torque_step,
)
from stereo6d.control.sliding_mode.velocity import VelocityLog, velocity_step

__all__ = [
    "GAINS_TABLE",
    "DampedInverse",
    "DesiredProvider",
    "RateSource",
    "RigRotation",
    "SlidingModeController",
    "SlidingModeGains",
    "SlidingModeVariant",
    "SmcControllerState",
    "SmcInputs",
    "SmcLog",
    "SmcParams",
    "SmcState",
    "SurfaceLog",
    "SurfaceState",
    "VelocityLog",
    "VisionFrame",
    "adaptation_gain",
    "damped_inverse",
    "from_trajectory",
    "gains_with_overrides",
    "hold_torque",
    "init_smc_state",
    "joint_reference",
    "make_smc_params",
    "sliding_surface_step",
    "smc_torque_step",
    "velocity_step",
    "visual_error",
]
