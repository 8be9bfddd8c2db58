"""The closed-loop runner: stopping rules, statuses, multi-rate vision and latency."""

from dataclasses import dataclass

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.ibvs import IBVS
from stereo6d.errors import ConfigError
from stereo6d.plants import CommandKind, FreeFlyingCamera
from stereo6d.runner import ControlOutput, LoopSettings, Status, run

CAM = PinholeCamera(800, 800, 500, 500, 1000, 1000)
SQUARE = np.array([[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.25, 0.25, 0.0], [-0.25, 0.25, 0.0]])
T_DESIRED = se3.make_T(np.eye(3), [0.0, 0.0, -2.0])


@dataclass(frozen=True)
class ConstantTwist:
    """Commands one fixed camera twist; optionally logs a fixed cond or raises at a step."""

    twist: tuple
    cond: float = 1.0
    interrupt_at: float | None = None
    command_kind = CommandKind.CAMERA_TWIST

    def initial_state(self, obs, joints):
        return []

    def step(self, state, obs, joints, t, dt):
        if self.interrupt_at is not None and t >= self.interrupt_at:
            raise KeyboardInterrupt
        return ControlOutput(np.array(self.twist, float), state + [obs.t], {"cond": self.cond})


def _plant(T=None):
    return FreeFlyingCamera(CAM, SQUARE, T_DESIRED @ se3.make_T(se3.exp_so3([0, 0, 0.4]), [0.1, 0.1, -0.5]) if T is None else T)


def _ibvs(plant):
    desired = plant.features_at(T_DESIRED)
    return IBVS.eye_in_hand(CAM, desired.views[0].uv, gain=0.1, depth_provider=plant.depths), desired


def test_ibvs_converges_and_trace_has_the_documented_columns():
    plant = _plant()
    controller, desired = _ibvs(plant)
    result = run(plant, controller, LoopSettings(control_period=1.0, max_steps=500), desired=desired, T_desired=T_DESIRED)
    assert result.status is Status.CONVERGED
    for key in ("t", "feature_error_px", "position_error_m", "rotation_error_deg", "command", "cond", "all_visible"):
        assert key in result.trace, key
    assert result.trace["command"].shape[1] == 6
    assert result.final("feature_error_px") < 0.5
    # the error decreases (after the first steps) for this well-posed case
    e = result.trace["feature_error_px"]
    assert np.all(np.diff(e[5:]) <= 1e-9)


def test_max_steps():
    plant = _plant()
    controller, desired = _ibvs(plant)
    result = run(plant, controller, LoopSettings(control_period=1.0, max_steps=3), desired=desired)
    assert result.status is Status.MAX_STEPS and result.steps == 3


def test_features_lost_stop_and_continue():
    settings = dict(control_period=0.1, max_steps=100, feature_tolerance_px=None)
    lost = run(_plant(), ConstantTwist((0.5, 0, 0, 0, 0, 0)), LoopSettings(**settings))
    assert lost.status is Status.FEATURES_LOST
    assert not lost.trace["all_visible"][-1] and lost.trace["all_visible"][0]
    kept = run(_plant(), ConstantTwist((0.5, 0, 0, 0, 0, 0)), LoopSettings(**settings, on_features_lost="continue"))
    assert kept.status is Status.COMPLETED and kept.steps == 100
    assert [e["event"] for e in kept.events][:1] == ["features_lost"]


def test_non_finite_command_is_diverged_and_not_applied():
    plant = _plant()
    T0 = plant.true_pose().copy()
    result = run(plant, ConstantTwist((np.nan, 0, 0, 0, 0, 0)), LoopSettings(control_period=1.0, max_steps=10))
    assert result.status is Status.DIVERGED and "non-finite" in result.message
    assert np.array_equal(plant.true_pose(), T0)


def test_error_growth_is_diverged():
    plant = _plant()
    _, desired = _ibvs(plant)
    # rotating about the optical axis moves every point away from its goal without losing it
    result = run(
        plant,
        ConstantTwist((0, 0, 0.2, 0, 0, 0)),
        LoopSettings(control_period=1.0, max_steps=200, divergence_factor=1.5, on_features_lost="continue"),
        desired=desired,
    )
    assert result.status is Status.DIVERGED


def test_singular_status_from_logged_cond():
    result = run(_plant(), ConstantTwist((0, 0, 0, 0, 0, 0), cond=1e12), LoopSettings(control_period=1.0, max_steps=10))
    assert result.status is Status.SINGULAR and result.steps == 1


def test_interrupt_keeps_partial_trace():
    result = run(
        _plant(), ConstantTwist((0, 0, 0, 0, 0, 0), interrupt_at=0.5), LoopSettings(control_period=0.1, max_steps=100, feature_tolerance_px=None)
    )
    assert result.status is Status.INTERRUPTED
    assert result.steps == 5 and len(result.trace["t"]) == 5


def test_vision_period_zero_order_hold_and_latency():
    settings = LoopSettings(control_period=0.004, vision_period=0.03, max_steps=250, feature_tolerance_px=None)
    plant = _plant()
    result = run(plant, ConstantTwist((0.01, 0, 0, 0, 0, 0)), settings)
    fresh = result.trace["fresh_frame"]
    # 1 s of control at 4 ms: a frame every 30 ms on average, not every 32 ms
    assert fresh.sum() == 33
    # with one frame of latency the controller acts on the frame before the newest one
    seen: list = []

    @dataclass(frozen=True)
    class Recorder(ConstantTwist):
        def step(self, state, obs, joints, t, dt):
            seen.append(obs.views[0].uv.copy())
            return super().step(state, obs, joints, t, dt)

    late = LoopSettings(control_period=0.004, vision_period=0.03, latency_frames=1, max_steps=40, feature_tolerance_px=None)
    run(_plant(), Recorder((0.05, 0, 0, 0, 0, 0)), late)
    # frames change only at vision ticks; with latency, the first new image appears one frame later
    changes = [k for k in range(1, len(seen)) if not np.array_equal(seen[k], seen[k - 1])]
    assert changes[0] == 15  # second frame boundary (k = 8 is the first, held back by one frame)


def test_command_kind_mismatch_and_bad_settings_are_config_errors():
    class TorqueController(ConstantTwist):
        command_kind = CommandKind.JOINT_TORQUE

    with pytest.raises(ConfigError, match="joint_torque"):
        run(_plant(), TorqueController((0,) * 6), LoopSettings(control_period=1.0, max_steps=1))
    with pytest.raises(ConfigError, match="control_period"):
        LoopSettings(control_period=0.0, max_steps=1)
    with pytest.raises(ConfigError, match="vision_period"):
        LoopSettings(control_period=0.004, vision_period=0.001, max_steps=1)
    with pytest.raises(ConfigError, match="on_features_lost"):
        LoopSettings(control_period=1.0, max_steps=1, on_features_lost="pause")
    with pytest.raises(ConfigError, match="max_steps"):
        LoopSettings(control_period=1.0, max_steps=0)


def test_a_retreat_is_diverged_even_though_the_feature_error_stays_bounded():
    # moving straight back along the optical axis shrinks the image towards the principal point
    plant = _plant()
    _, desired = _ibvs(plant)
    result = run(plant, ConstantTwist((0, 0, -1.0, 0, 0, 0)), LoopSettings(control_period=1.0, max_steps=200), desired=desired)
    assert result.status is Status.DIVERGED and "depth" in result.message
    assert np.nanmax(result.trace["feature_error_px"]) < 20.0 * result.trace["feature_error_px"][0]
