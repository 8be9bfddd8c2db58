"""Soak test (slow): 10 simulated minutes of stereo IBVS inside the safety envelope on the ideal
eye-to-hand plant, in 30 episodes of 20 s, each with random initial poses and 3-6 random faults.
Asserts: every run completes (no exception, no stop), no NaN command, bounded errors, and
convergence once the last fault is over."""

import math

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.control.ibvs import IBVS, DepthMode
from stereo6d.faults import (
    DelayFrames,
    DropFrames,
    FaultyPlant,
    LoseAllPoints,
    NaNMeasurement,
    NoiseBurst,
    OccludePoint,
    PixelOutliers,
    RigBump,
    TargetLeavesView,
)
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.runner import LoopSettings, Status, run
from stereo6d.safety import SafetyEnvelope, SafetyLimits, safety_summary

from test_faults import P_EE, RIG, T_B_CL, T_B_EE_DESIRED  # the fault tests' scene

EPISODE_S, EPISODES, DT, VISION = 20.0, 30, 0.01, 0.03
FAULTS_END_BY = 14.0


def random_fault(rng):
    t0 = rng.uniform(1.0, FAULTS_END_BY - 1.5)
    t1 = t0 + rng.uniform(0.2, 1.5)
    kind = rng.integers(10)
    return [
        lambda: OccludePoint(t0, t1, index=int(rng.integers(4)), camera=None if rng.random() < 0.5 else int(rng.integers(2))),
        lambda: LoseAllPoints.starting(t0, 0.5),
        lambda: TargetLeavesView(t0, t1, angle_deg=40.0, axis=tuple(rng.choice([[1.0, 0, 0], [0, 1.0, 0]]))),
        lambda: RigBump(t0, angle_deg=5.0, axis=tuple(se3.random_rotation(rng)[:, 0])),
        lambda: PixelOutliers(t0, t1, probability=0.05, magnitude_px=40.0),
        lambda: NoiseBurst(t0, t1, sigma_px=3.0),
        lambda: DropFrames(t0, t1, probability=float(rng.uniform(0.2, 1.0))),
        lambda: DelayFrames(t0, t1, frames=int(rng.integers(1, 6))),
        lambda: NaNMeasurement(t0, camera=int(rng.integers(2)), index=int(rng.integers(4))),
        lambda: DropFrames(t0, t1, probability=1.0),
    ][kind]()


@pytest.mark.slow
def test_soak_ten_simulated_minutes_of_random_faults():
    rng = np.random.default_rng(2024)
    # the runner judges divergence on extrapolated pixels too, which a target turned out of view
    # exceeds; the bounded-error assertions below judge the visible features instead
    settings = LoopSettings(
        DT, round(EPISODE_S / DT), VISION, feature_tolerance_px=None, on_features_lost="continue", divergence_factor=1e3
    )
    limits = SafetyLimits(vision_timeout=0.1, velocity_limit=0.5, max_feature_jump_px=20.0)
    simulated, interventions = 0.0, {}
    for episode in range(EPISODES):
        T_initial = T_B_EE_DESIRED @ se3.make_T(se3.random_rotation(rng, math.radians(20)), rng.uniform(-0.04, 0.04, 3))
        plant = FreeFlyingEndEffector(RIG, T_B_CL, P_EE, T_initial, pixel_noise_px=0.3, rng=rng)
        desired = plant.features_at(T_B_EE_DESIRED)
        ibvs = IBVS.eye_to_hand_stereo(RIG, T_B_CL, desired.views[0].uv, desired.views[1].uv, gain=2.0, depth=DepthMode.ESTIMATED)
        faults = [random_fault(rng) for _ in range(rng.integers(3, 7))]
        faulty = FaultyPlant(plant, faults, rng)
        result = run(faulty, SafetyEnvelope(ibvs, limits), settings, desired=desired, T_desired=T_B_EE_DESIRED)
        where = f"episode {episode}: {[f.kind for f in faults]}"
        assert result.status is Status.COMPLETED, f"{where}: {result.status} {result.message}"
        command = result.trace["command"]
        assert np.all(np.isfinite(command)), where
        assert np.max(np.abs(command)) <= 0.5 + 1e-12, where
        visible = result.trace["all_visible"].astype(bool)
        assert np.nanmax(result.trace["feature_error_px"][visible]) < 300.0, where
        assert np.max(result.trace["position_error_m"]) < 0.15, where
        assert result.final("feature_error_px") < 2.0, where
        simulated += result.steps * DT
        for name, n in safety_summary(result.trace)["steps"].items():
            interventions[name] = interventions.get(name, 0) + n
    assert simulated >= 600.0
    assert {"HOLD_FEATURES_LOST", "HOLD_VISION_TIMEOUT"} <= set(interventions)
