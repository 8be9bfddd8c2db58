"""The closed-loop runner: stopping rules, statuses, multi-rate vision and latency."""

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.ibvs import IBVS
from stereo6d.errors import ConfigError, ContractError
from stereo6d.plants import CommandKind, FreeFlyingCamera
from stereo6d.runner import MAX_COMMAND, STEP_CONTRACT, ControlOutput, LoopSettings, Status, run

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


@pytest.mark.parametrize("twist, message", [((np.nan, 0, 0, 0, 0, 0), "non-finite"), ((0, 0, 0, 0, 0, np.inf), "non-finite"),
                                             ((1e6, 0, 0, 0, 0, 0), "beyond stereo6d.runner.MAX_COMMAND")])
def test_invalid_command_is_its_own_status_and_not_applied(twist, message):
    plant = _plant()
    T0 = plant.true_pose().copy()
    result = run(plant, ConstantTwist(twist), LoopSettings(control_period=1.0, max_steps=10))
    assert result.status is Status.INVALID_COMMAND and message in result.message, result.message
    assert np.array_equal(plant.true_pose(), T0)


def test_a_command_at_the_limit_is_applied():
    plant = _plant()
    result = run(plant, ConstantTwist((0, 0, 0, 0, 0, MAX_COMMAND * 1e-9)), LoopSettings(control_period=1.0, max_steps=2,
                                                                                       feature_tolerance_px=None))
    assert result.status is Status.COMPLETED


class BrokenStep(ConstantTwist):
    """Breaks the step contract one way (``how``)."""

    def __init__(self, how):
        super().__init__((0, 0, 0, 0, 0, 0))
        self.how = how

    def step(self, state, obs, joints, t, dt):
        command = np.zeros(6)
        return {"tuple": lambda: (command, state, {}), "array": lambda: command,
                "short": lambda: ControlOutput(np.zeros(3), state, {}), "log": lambda: ControlOutput(command, state, None),
                "words": lambda: ControlOutput(["a"] * 6, state, {})}[self.how]()


class TwoArgumentStep(ConstantTwist):
    def step(self, state, obs):
        return ControlOutput(np.zeros(6), state, {})


@pytest.mark.parametrize("controller, found", [
    (BrokenStep("tuple"), "step returned a tuple"), (BrokenStep("array"), "step returned a ndarray"),
    (BrokenStep("short"), "a command of shape (3,)"), (BrokenStep("log"), "a log of type NoneType"),
    (BrokenStep("words"), "a command that is not numbers"),
    (TwoArgumentStep((0, 0, 0, 0, 0, 0)), "step(state, obs) cannot take them")])
def test_a_broken_step_contract_raises_naming_the_contract(controller, found):
    plant = _plant()
    T0 = plant.true_pose().copy()
    with pytest.raises(ContractError) as info:
        run(plant, controller, LoopSettings(control_period=1.0, max_steps=10))
    assert str(info.value).startswith(STEP_CONTRACT) and found in str(info.value), str(info.value)
    assert np.array_equal(plant.true_pose(), T0)  # nothing was applied


class Logging(ConstantTwist):
    """Stands still and logs one given mapping every step."""

    def __init__(self, log):
        super().__init__((0, 0, 0, 0, 0, 0))
        object.__setattr__(self, "log", log)

    def step(self, state, obs, joints, t, dt):
        return ControlOutput(np.zeros(6), state, self.log)


@pytest.mark.parametrize("log, found", [
    ({"cond": math.nan}, "log['cond'] = nan"), ({"cond": np.float64("nan")}, "log['cond'] = nan"),
    ({"cond": -math.inf}, "log['cond'] = -inf"), ({"cond": -2.0}, "log['cond'] = -2.0"),
    ({"cond": "big"}, "log['cond'] is a str"), ({"saturated": math.nan}, "log['saturated'] is a float"),
    ({"residual": "small"}, "log['residual'] is not numbers")])
def test_a_log_entry_that_says_nothing_where_the_runner_reads_it_is_a_contract_error(log, found):
    plant = _plant()
    T0 = plant.true_pose().copy()
    with pytest.raises(ContractError) as info:
        run(plant, Logging(log), LoopSettings(control_period=1.0, max_steps=3, feature_tolerance_px=None))
    assert str(info.value).startswith(STEP_CONTRACT) and found in str(info.value), str(info.value)
    if "cond" in log or "saturated" in log:  # refused at the step, before its command is applied
        assert np.array_equal(plant.true_pose(), T0)


def test_the_log_rules_that_hold():
    settings = LoopSettings(control_period=1.0, max_steps=3, feature_tolerance_px=None)
    # a singular matrix's cond is inf: the run stops as singular
    assert run(_plant(), Logging({"cond": math.inf}), settings).status is Status.SINGULAR
    # NaN elsewhere is a value the step does not have, as where a step leaves a key out
    result = run(_plant(), Logging({"residual": np.array([1.0, math.nan]), "saturated": np.bool_(False)}), settings)
    assert result.status is Status.COMPLETED and np.isnan(result.trace["residual"][:, 1]).all()
    assert "cond" not in run(_plant(), Logging({}), settings).trace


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


def test_an_output_constant_between_frames_is_reused_on_held_frames():
    @dataclass(frozen=True)
    class Counting(ConstantTwist):
        calls: list = None

        def step(self, state, obs, joints, t, dt):
            self.calls.append(t)
            return super().step(state, obs, joints, t, dt)

    @dataclass(frozen=True)
    class Declared(Counting):
        constant_between_frames = True

    settings = LoopSettings(control_period=0.004, vision_period=0.03, latency_frames=1, max_steps=100, feature_tolerance_px=None)
    every, held = Counting((0.01, 0, 0, 0, 0, 0.02), calls=[]), Declared((0.01, 0, 0, 0, 0, 0.02), calls=[])
    plant_every, plant_held = _plant(), _plant()
    a = run(plant_every, every, settings, desired=plant_every.features_at(T_DESIRED), T_desired=T_DESIRED)
    b = run(plant_held, held, settings, desired=plant_held.features_at(T_DESIRED), T_desired=T_DESIRED)
    assert len(every.calls) == 100
    # one call per frame the controller sees: the first one, then each new frame after the latency
    assert len(held.calls) == b.trace["fresh_frame"].sum() and held.calls[0] == 0.0
    assert sorted(a.trace) == sorted(b.trace)
    for key in a.trace:
        np.testing.assert_array_equal(a.trace[key], b.trace[key], err_msg=key)


def test_on_step_sees_each_step_of_the_trace():
    rows = []
    plant = _plant()
    controller, desired = _ibvs(plant)
    result = run(plant, controller, LoopSettings(control_period=1.0, max_steps=20), desired=desired, T_desired=T_DESIRED,
                 on_step=lambda k, record: rows.append((k, record)))
    assert [k for k, _ in rows] == list(range(len(rows))) and len(rows) >= result.steps - 1
    for k, record in rows:
        assert "position_error_m" not in record  # computed at the end of the run
        for key, value in record.items():
            np.testing.assert_array_equal(result.trace[key][k], value, err_msg=key)


@pytest.mark.parametrize("dt, vision_period", [(0.004, 0.03), (0.004, 0.004), (0.001, 1 / 30), (0.1, 0.3)])
def test_frame_hold_is_the_time_to_the_runners_next_frame(dt, vision_period):
    from stereo6d.runner import frame_hold_s

    result = run(_plant(), ConstantTwist((0.0,) * 6), LoopSettings(dt, 400, vision_period=vision_period, feature_tolerance_px=None))
    frames = np.r_[0, np.flatnonzero(result.trace["fresh_frame"]), len(result.trace["t"])]
    for start, end in zip(frames[:-2], frames[1:-1]):  # every step of a frame, up to the next one
        for k in range(start, end):
            assert frame_hold_s(k * dt, dt, vision_period) == pytest.approx((end - k) * dt, abs=1e-12)
    assert frame_hold_s(0.3, 0.004, None) == 0.004


def test_a_controller_built_for_another_frame_schedule_is_refused():
    from dataclasses import replace

    from stereo6d.safety import SafetyEnvelope, SafetyLimits
    from stereo6d.trials import build_controller, corke_ibvs_example, make_plant

    ts = corke_ibvs_example()
    plant = make_plant(ts, ts.trials[0])
    pbvs = build_controller("pbvs", ts, ts.trials[0], plant, {})  # a frame every control step
    multi_rate = LoopSettings(1.0, 10, vision_period=3.0)
    for controller in (pbvs, SafetyEnvelope(pbvs, SafetyLimits(vision_timeout=None))):
        with pytest.raises(ConfigError, match="vision_period"):
            run(plant, controller, multi_rate)
    assert run(plant, replace(pbvs, vision_period=3.0), multi_rate).steps == 10
    assert run(make_plant(ts, ts.trials[0]), pbvs, LoopSettings(1.0, 10, vision_period=1.0)).steps > 0


@pytest.mark.parametrize("dt, vision_period", [(0.004, 0.03), (0.004, 0.004), (0.001, 1 / 30), (1.0, 2.5), (0.002, 0.0171), (0.1, 0.3)])
def test_frame_schedule_is_the_frame_index_rule(dt, vision_period):
    # the runner jumps from frame to frame: the same steps as testing floor(k dt / T + 1e-9) every step
    from stereo6d.runner import _frame_index, _next_frame_step

    n = 5000
    expected = [k for k in range(1, n) if _frame_index(k, dt, vision_period) > _frame_index(k - 1, dt, vision_period)]
    fresh, frame_index, k = [], 0, 0
    while True:
        k = _next_frame_step(k, frame_index, dt, vision_period)
        if k >= n:
            break
        fresh.append(k)
        frame_index = _frame_index(k, dt, vision_period)
    assert fresh == expected and fresh


# ------------------------------------------------------------- pinned traces of every controller
# The traces of short runs of every controller on the ideal plants (and the torque sliding-mode law
# on a pinocchio arm), recorded once in tests/data/runner_reference.npz: a faster runner or plant must
# reproduce them. Regenerate (only after a deliberate change of behaviour) with
# ``python tests/test_runner.py``.
REFERENCE = Path(__file__).parent / "data" / "runner_reference.npz"

#: The digits the pinned traces keep: floats on a grid of 1e-9 of their column's decade. Across
#: OpenBLAS kernels (the CPU's own, Haswell, SandyBridge) these runs differ by at most 7e-14 of the
#: column's scale, so the file comes out the same on every machine, and a changed law, gain or
#: schedule moves a trace by far more than one grid step.
TRACE_DIGITS = 9


def _grid(column: np.ndarray) -> float:
    """The grid step of a float column: ``10^(decade of 1 + max |x|) x 10^-TRACE_DIGITS`` (a decade,
    not the scale itself, whose last bits differ between machines)."""
    scale = 1.0 + np.nanmax(np.abs(column), initial=0.0)
    return 10.0 ** (math.ceil(math.log10(scale)) - TRACE_DIGITS)


def _stored(column: np.ndarray) -> np.ndarray:
    if column.dtype.kind != "f" or not column.size:
        return column
    step = _grid(column)
    return np.round(column / step) * step


def _eye_to_hand_trial_set(**controller):
    from stereo6d.stereo import StereoRig
    from stereo6d.trials import parse_trial_set

    cam = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
    T_b_cl = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
    T_b_ee_desired = T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
    T_b_ee_initial = se3.make_T(se3.exp_so3([0.2, 0.4, 0.3]) @ T_b_ee_desired[:3, :3], T_b_ee_desired[:3, 3] + [0.05, 0.05, -0.05])
    nominal = StereoRig.rectified(PinholeCamera(880.0, 880.0, 330.0, 230.0, 640, 480), 0.11)
    T_nominal = se3.make_T(T_b_cl[:3, :3] @ se3.exp_so3([0.0, math.radians(25.0), 0.0]), T_b_cl[:3, 3])

    def rig(r, T):
        return {"left": r.left.to_dict(), "right": r.right.to_dict(), "T_b_cl": T.tolist(), "T_cl_cr": r.T_cl_cr.tolist()}

    return parse_trial_set({
        "setup": "eye_to_hand_stereo",
        "rig": rig(StereoRig.rectified(cam, 0.12), T_b_cl),
        "nominal_rig": rig(nominal, T_nominal),
        "marker_points": (0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])).tolist(),
        "pixel_noise_px": 0.3,
        "seed": 7,
        "controller": {"gain": 3.0, "dt": 0.004, "max_steps": 120, "feature_tolerance_px": 0.5,
                       "on_features_lost": "continue", **controller},
        "trials": [{"id": "a", "T_b_ee_initial": T_b_ee_initial.tolist(), "T_b_ee_desired": T_b_ee_desired.tolist()}],
    })


def _trial_run(trial_set, method, settings, options=None, vision_period=None):
    from dataclasses import replace

    from stereo6d.trials import build_controller, make_plant

    trial = trial_set.trials[0]
    plant = make_plant(trial_set, trial, np.random.default_rng(trial_set.seed) if trial_set.pixel_noise_px > 0 else None)
    controller = build_controller(method, trial_set, trial, plant, {**trial_set.controller.options, **(options or {})})
    if hasattr(controller, "vision_period"):  # PBVS: held until the next frame of the loop's schedule
        controller = replace(controller, vision_period=vision_period)
    return run(plant, controller, settings, desired=plant.features_at(trial.T_desired), T_desired=trial.T_desired)


def _tracking_6d_run(settings):
    from stereo6d.control.sixd import SixDController
    from stereo6d.trials import make_plant
    from stereo6d.visual_space import VisualSpace

    trial_set = _eye_to_hand_trial_set()
    trial = trial_set.trials[0]
    plant = make_plant(trial_set, trial)
    space = VisualSpace(trial_set.nominal_rig)
    W_0 = space.pose(*(v.uv for v in plant.features_at(trial.T_desired).views))
    rate = np.array([20.0, -10.0, 5.0, 0.1, 0.05, -0.1])

    def trajectory(t):
        return W_0 + rate * t, rate, np.zeros(6)

    controller = SixDController(space, trial_set.T_b_cl_nominal[:3, :3], trajectory, gain=3.0, max_linear_speed=0.05)
    return run(plant, controller, settings, T_desired=trial.T_desired)


class _TorqueArm:
    """A pinocchio arm (aba at 1 kHz, torque commands) carrying the marker of an exact stereo rig."""

    command_kind = CommandKind.JOINT_TORQUE

    def __init__(self, arm, q0, eye_to_hand):
        self.arm, self.q, self.dq, self.time = arm, np.array(q0, float), np.zeros(arm.n_joints), 0.0
        self.eye_to_hand = eye_to_hand

    def features_at(self, T):
        return self.eye_to_hand.features_at(T)

    def observe(self):
        return self.features_at(self.true_pose())

    def joint_state(self):
        from stereo6d.plants import JointState

        return JointState(self.q.copy(), self.dq.copy())

    def apply(self, command, dt):
        for _ in range(round(dt / 0.001)):
            self.dq = self.dq + 0.001 * self.arm.forward_dynamics(self.q, self.dq, command)
            self.q = self.q + 0.001 * self.dq
        self.time += dt

    def true_pose(self):
        return self.arm.marker_pose(self.q)


def _torque_smc_run(settings):
    from stereo6d.control.sliding_mode import SlidingModeController
    from stereo6d.dynamics import default_xarm6_urdf, load_arm
    from stereo6d.plants import FreeFlyingEndEffector
    from stereo6d.stereo import StereoRig
    from stereo6d.visual_space import VisualSpace

    q0 = np.array([0.2, -0.5, -1.3, 0.3, 1.2, 0.2])
    q_goal = q0 + np.array([0.2, 0.1, -0.15, -0.3, 0.25, 0.3])
    T_b_cl = se3.look_at([1.2, -0.3, 0.6], [0.35, 0.0, 0.5])
    arm = load_arm(default_xarm6_urdf(), se3.make_T(se3.exp_so3([2.0, 0.3, -0.4]), [0.0, 0.0, 0.05]))
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    P_ee = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    plant = _TorqueArm(arm, q0, FreeFlyingEndEffector(rig, T_b_cl, P_ee, arm.marker_pose(q0)))
    goal = plant.features_at(arm.marker_pose(q_goal))
    space = VisualSpace(rig)
    R_assumed = se3.exp_so3([0.2, 0.2, 0.0]) @ T_b_cl[:3, :3]
    controller = SlidingModeController(arm, space, R_assumed, space.pose(goal.views[0].uv, goal.views[1].uv),
                                       theta_hat0=0.5 * arm.theta)
    return run(plant, controller, settings, desired=goal, T_desired=arm.marker_pose(q_goal))


def reference_runs() -> dict:
    """name -> RunResult of the pinned runs."""
    from stereo6d.trials import corke_ibvs_example

    held = LoopSettings(0.004, 120, vision_period=0.03, latency_frames=1, feature_tolerance_px=None, on_features_lost="continue")
    every_step = LoopSettings(0.004, 2000, feature_tolerance_px=0.5)
    gains = {"ibvs": 2.0, "pbvs": 0.02, "6d": 3.0, "6d-smc": 3.0}  # PBVS: a fraction of the error per step
    runs = {f"{m}_held": _trial_run(_eye_to_hand_trial_set(gain=g), m, held, vision_period=held.vision_period)
            for m, g in gains.items()}
    runs["6d_converging"] = _trial_run(_eye_to_hand_trial_set(), "6d", every_step, {"max_angular_speed": 0.5})
    runs["6d_tracking"] = _tracking_6d_run(LoopSettings(0.004, 120, vision_period=0.03, feature_tolerance_px=None))
    corke = corke_ibvs_example()
    for method in ("ibvs", "pbvs"):
        runs[f"{method}_eye_in_hand"] = _trial_run(corke, method, LoopSettings(1.0, 40, feature_tolerance_px=0.5))
    runs["torque_smc"] = _torque_smc_run(LoopSettings(0.004, 60, vision_period=0.03, feature_tolerance_px=None))
    return runs


def _flatten(runs: dict) -> dict:
    flat = {}
    for name, result in runs.items():
        flat[f"{name}/status"] = np.array(result.status.value)
        flat[f"{name}/steps"] = np.array(result.steps)
        flat.update({f"{name}/trace/{key}": _stored(np.asarray(column)) for key, column in result.trace.items()})
    return flat


def _comparable(key, column):
    # a rotation angle near zero amplifies the rounding of its cosine (arccos): compare the cosine
    return np.cos(np.radians(column)) if key.endswith("rotation_error_deg") else column


def test_every_controller_reproduces_its_pinned_trace():
    reference = dict(np.load(REFERENCE))
    now = _flatten(reference_runs())
    assert sorted(now) == sorted(reference)
    for key, expected in reference.items():
        assert now[key].dtype == expected.dtype and now[key].shape == expected.shape, key
        if expected.dtype.kind == "f" and expected.size:
            # one grid step: a value next to a rounding boundary may land on either side of it
            np.testing.assert_allclose(_comparable(key, now[key]), _comparable(key, expected), rtol=0,
                                       atol=1.5 * _grid(expected), err_msg=key)
        else:
            np.testing.assert_array_equal(now[key], expected, err_msg=key)


if __name__ == "__main__":
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **_flatten(reference_runs()))


def test_trace_poses_of_the_float_path_match_true_pose():
    # an end-effector plant hands the runner its pose as floats; a wrapper with its own true_pose()
    # takes the array path: both traces must agree exactly
    from stereo6d.bench import ideal_eye_to_hand_setup

    class ArrayPose:
        def __init__(self, plant):
            self.plant, self.command_kind = plant, plant.command_kind

        def __getattr__(self, name):
            return getattr(self.plant, name)

        def true_pose(self):
            return self.plant.true_pose().copy()

    settings = LoopSettings(0.004, 60, vision_period=0.03, feature_tolerance_px=None)
    traces = []
    for wrap in (lambda p: p, ArrayPose):
        plant, controller, T_desired = ideal_eye_to_hand_setup()
        traces.append(run(wrap(plant), controller, settings, desired=plant.features_at(T_desired), T_desired=T_desired).trace)
    for key in ("position_error_m", "rotation_error_deg", "command", "feature_error_px"):
        np.testing.assert_array_equal(traces[0][key], traces[1][key], err_msg=key)
    assert traces[0]["position_error_m"][-1] < traces[0]["position_error_m"][0]


# ------------------------------------------------------------- the runaway rule
class _ConstantTwist:
    """Commands the same twist every step (a law that has lost its way), logging ``saturated``."""

    command_kind = CommandKind.EE_TWIST

    def __init__(self, twist, saturated=lambda t: False):
        self.twist, self.saturated = np.asarray(twist, float), saturated

    def initial_state(self, obs, joints):
        return None

    def step(self, state, obs, joints, t, dt):
        from stereo6d.runner import ControlOutput

        return ControlOutput(self.twist, None, {"saturated": bool(self.saturated(t))})


def _runaway_plant():
    """The ideal eye-to-hand plant starting at its goal (the lowest feature error is 0)."""
    from stereo6d.bench import ideal_eye_to_hand_setup
    from stereo6d.plants import FreeFlyingEndEffector

    plant, _, T_desired = ideal_eye_to_hand_setup()
    return FreeFlyingEndEffector(plant.rig, plant.T_b_cl, plant.P_ee, T_desired), T_desired


def test_a_growing_error_is_stopped_after_runaway_s():
    from stereo6d.runner import RUNAWAY_GROWTH, RUNAWAY_MARGIN_PX, Status

    plant, T_desired = _runaway_plant()
    settings = LoopSettings(0.01, 500, feature_tolerance_px=None, on_features_lost="continue", runaway_s=0.3)
    result = run(plant, _ConstantTwist([0.02, 0.0, 0.0, 0.0, 0.0, 0.0]), settings,
                 desired=plant.features_at(T_desired), T_desired=T_desired)
    assert result.status is Status.RUNAWAY and "growing" in result.message
    err, t = result.trace["feature_error_px"], result.trace["t"]
    growing = err > RUNAWAY_GROWTH * np.minimum.accumulate(err) + RUNAWAY_MARGIN_PX
    first = t[np.argmax(growing)]
    assert t[-1] - first == pytest.approx(0.3, abs=0.011)  # stopped 0.3 s after the growth began
    assert growing.any() and result.steps < 500


def test_saturated_torques_are_stopped_only_when_they_last():
    from stereo6d.runner import Status

    plant, T_desired = _runaway_plant()
    settings = LoopSettings(0.01, 200, feature_tolerance_px=None, on_features_lost="continue", runaway_s=0.2)
    still = [0.0] * 6
    lasting = run(plant, _ConstantTwist(still, lambda t: t >= 0.5), settings)
    assert lasting.status is Status.RUNAWAY and "saturated" in lasting.message
    assert lasting.trace["t"][-1] == pytest.approx(0.7, abs=1e-9)
    plant, _ = _runaway_plant()
    flickering = run(plant, _ConstantTwist(still, lambda t: round(t / 0.01) % 10 != 0), settings)  # breaks every 0.1 s
    assert flickering.status is Status.COMPLETED and flickering.steps == 200


def test_a_converging_loop_is_not_a_runaway():
    from stereo6d.bench import ideal_eye_to_hand_setup
    from stereo6d.runner import Status

    results = []
    for runaway_s in (None, 0.05):
        plant, controller, T_desired = ideal_eye_to_hand_setup()
        settings = LoopSettings(0.004, 3000, vision_period=0.03, feature_tolerance_px=0.5, runaway_s=runaway_s)
        results.append(run(plant, controller, settings, desired=plant.features_at(T_desired), T_desired=T_desired))
    assert results[0].status is results[1].status is Status.CONVERGED
    assert results[0].steps == results[1].steps
    with pytest.raises(ConfigError, match="runaway_s"):
        LoopSettings(0.01, 10, runaway_s=0.0)


def test_a_run_never_ends_much_further_from_its_goal_than_it_started():
    from stereo6d.runner import Status

    plant, T_desired = _runaway_plant()
    start = se3.make_T(np.eye(3), [0.02, 0.0, 0.0]) @ T_desired
    from stereo6d.plants import FreeFlyingEndEffector

    for twist, bound, what in (([0.05, 0.0, 0.0, 0.0, 0.0, 0.0], {"max_error_growth_m": 0.03}, "position error"),
                               ([0.0] * 5 + [0.5], {"max_error_growth_deg": 10.0}, "rotation error")):
        plant = FreeFlyingEndEffector(plant.rig, plant.T_b_cl, plant.P_ee, start)
        settings = LoopSettings(0.01, 500, feature_tolerance_px=None, on_features_lost="continue", **bound)
        result = run(plant, _ConstantTwist(twist), settings, T_desired=T_desired)
        assert result.status is Status.RUNAWAY and what in result.message
        dp, dr = result.trace["position_error_m"], result.trace["rotation_error_deg"]
        growth = dp - dp[0] if "m" in next(iter(bound)).split("_")[-1] else dr - dr[0]
        limit = next(iter(bound.values()))
        # stopped at the first step beyond the bound: the step before was inside it
        assert growth[-1] > limit >= growth[-2]
    with pytest.raises(ConfigError, match="T_desired"):
        run(plant, _ConstantTwist([0.0] * 6), LoopSettings(0.01, 5, max_error_growth_m=0.1))


def test_a_joint_beyond_its_speed_limit_is_stopped_within_a_step():
    from stereo6d.dynamics import default_xarm6_urdf, load_arm
    from stereo6d.plants import FreeFlyingEndEffector
    from stereo6d.stereo import StereoRig

    class WristTorque:  # a saturated torque on the light wrist: it spins up within milliseconds
        command_kind = CommandKind.JOINT_TORQUE

        def initial_state(self, obs, joints):
            return None

        def step(self, state, obs, joints, t, dt):
            return ControlOutput(np.r_[arm.gravity(joints.q)[:5], 0.02], None, {})

    q0 = np.array([0.2, -0.5, -1.3, 0.3, 1.2, 0.2])
    arm = load_arm(default_xarm6_urdf(), np.eye(4))
    rig = StereoRig.rectified(PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480), 0.12)
    P_ee = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    T_b_cl = se3.look_at([1.2, -0.3, 0.6], [0.35, 0.0, 0.5])
    limit = 3.0
    for max_joint_speed in (limit, None):
        plant = _TorqueArm(arm, q0, FreeFlyingEndEffector(rig, T_b_cl, P_ee, arm.marker_pose(q0)))
        settings = LoopSettings(0.004, 100, feature_tolerance_px=None, on_features_lost="continue", max_joint_speed=max_joint_speed)
        result = run(plant, WristTorque(), settings)
        if max_joint_speed is None:
            assert result.status is Status.COMPLETED and abs(plant.dq[5]) > 10 * limit
        else:
            assert result.status is Status.RUNAWAY and "joint 5" in result.message and "speed limit" in result.message
            # caught at the first step beyond the limit: one 4 ms step of this acceleration (about
            # 250 rad/s^2, 1 rad/s a step) past it at most
            assert limit < abs(plant.dq[5]) < limit + 1.5 and result.steps < 100
