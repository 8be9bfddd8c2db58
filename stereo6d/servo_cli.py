"""``stereo6d teach`` and ``stereo6d servo``: their arguments and what they do (:mod:`stereo6d.teach`,
:mod:`stereo6d.servo`). The command line (:mod:`stereo6d.cli`) registers them and supplies what
lives outside the library (the ``sim`` driver, the hardware-in-the-loop cameras).

``servo`` refuses every bad input before it connects to the arm (rig, marker, goal, method, session
folder), so none of them moves it; a driver that cannot connect, or an arm that fails mid-run, ends
with a one-line error and exit code 2, the arm stopped. The session folder (``--out``) is made
whole or not at all: written in a temporary sibling folder and renamed when complete.

Exit codes of ``servo``: 0 converged or completed (``--duration``), 1 held too long or the source
ended, 2 a refused input or a robot error, 130 stopped by SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

#: ``servo``'s exit code per final status.
EXIT_CODES = {"converged": 0, "completed": 0, "held-too-long": 1, "source-ended": 1, "robot-error": 2, "stopped": 130}


def _source_args(p: argparse.ArgumentParser, hil: bool) -> None:
    p.add_argument("--rig", required=True, help="stereo calibration file (as for measure); servo also needs the left "
                   "camera's pose in the robot base: the JSON rig's T_b_cl or --camera-pose")
    extra = "; 'hil': rendered from the arm's measured joints (the simulator's hardware-in-the-loop cameras)" if hil else ""
    p.add_argument("--left", required=True, help=f"left images: a folder, a video file or device:<index>{extra}")
    p.add_argument("--right", required=True, help=f"right images, paired with the left ones{extra}")
    p.add_argument("--marker", required=True, metavar="SPEC", help="aruco:<DICTIONARY>:<id>:<side_m> (an ArUco marker, "
                   "side_m its black square's side) or discs:<DICTIONARY>:<id>:<side_m> (a disc board, side_m between its discs' centres; "
                   "stereo6d.fiducial.disc_board_image), e.g. discs:DICT_4X4_50:7:0.08")


def add_teach_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``stereo6d teach``."""
    _source_args(p, hil=False)
    p.add_argument("--out", required=True, metavar="GOAL.json", help="the goal file to write")
    p.add_argument("--frames", type=int, default=30, help="frame pairs to average (default 30)")
    p.add_argument("--max-spread-px", type=float, default=1.0, help="refuse the goal when a corner's standard deviation over "
                   "the frames exceeds this [px] (default 1)")
    p.add_argument("--max-spread-deg", type=float, default=1.0, help="refuse the goal when an angle of W_s varies more [deg] "
                   "(default 1)")


def add_servo_arguments(p: argparse.ArgumentParser, method_help: str) -> None:
    """The arguments of ``stereo6d servo``."""
    _source_args(p, hil=True)
    p.add_argument("--goal", required=True, metavar="GOAL.json", help="a goal taught with stereo6d teach")
    p.add_argument("--robot", required=True, metavar="DRIVER:ADDRESS", help="franka:<IP> (franky), xarm:<IP> "
                   "(xarm-python-sdk), sim:<anything> (the PyBullet xArm6)")
    p.add_argument("--method", default="6d", help=f"{method_help} (default 6d)")
    p.add_argument("--gain", type=float, default=1.0, help="the method's gain [1/s] (default 1)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="a method option (repeatable)")
    p.add_argument("--max-speed", metavar="V[,W]", help="marker speed bound for the methods that take it: V m/s and W rad/s "
                   "(options max_linear_speed, max_angular_speed)")
    p.add_argument("--max-joint-speed", type=float, default=0.5, help="the envelope's bound on every joint [rad/s] (default "
                   "0.5, never above the arm's own)")
    p.add_argument("--rate", type=float, default=30.0, help="control rate [Hz] (default 30)")
    p.add_argument("--duration", type=float, help="end after this long [s] (default: when converged)")
    p.add_argument("--vision-timeout", type=float, default=0.25, help="hold when the newest frame is older [s] (default 0.25)")
    p.add_argument("--hold-timeout", type=float, default=1.0, help="stop when held longer [s] (default 1)")
    p.add_argument("--tolerance-px", type=float, default=3.0, help="converged below this error of x_s, y_s, z_s [px] (default 3)")
    p.add_argument("--tolerance-deg", type=float, default=0.5, help="and of each angle [deg] (default 0.5)")
    p.add_argument("--settle", type=float, default=0.5, help="for this long [s] (default 0.5)")
    p.add_argument("--flange-marker", metavar="X,Y,Z,RX,RY,RZ", help="the marker frame in the flange frame: position [m], "
                   "rotation vector [rad] (default: at the flange)")
    p.add_argument("--camera-pose", metavar="X,Y,Z,RX,RY,RZ", help="the left camera's pose in the robot base: position [m], "
                   "rotation vector [rad] (default: the rig file's T_b_cl; an OpenCV calibration file has none)")
    p.add_argument("--lock-joint", type=int, action="append", default=[], metavar="J",
                   help="keep joint J (1-based) still: the twist is resolved on the others (repeatable)")
    p.add_argument("--arm-urdf", help="the arm's URDF (default: the driver's: the Franka's own, the xArm6 of pybullet_data)")
    p.add_argument("--out", help="session folder (default results/servo/<UTC time>): steps.csv, summary.json, provenance.json")
    p.add_argument("--record", metavar="FILE.rrd", help="also write a rerun recording of every frame (needs the [viz] extra)")


def _floats(text: str, n: tuple[int, ...], key: str) -> list[float]:
    from stereo6d.errors import ConfigError

    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in n or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{key}: expected {' or '.join(map(str, n))} comma-separated numbers, got {text!r}")
    return values


def _pose(text: str, key: str):
    """``X,Y,Z,RX,RY,RZ`` (position [m], rotation vector [rad]) as a transform (4, 4)."""
    from stereo6d import se3

    x = _floats(text, (6,), key)
    return se3.make_T(se3.exp_so3(x[3:]), x[:3])


def cmd_teach(args: argparse.Namespace) -> int:
    """``stereo6d teach``: write the goal file (nothing on any error)."""
    from stereo6d.fiducial import FiducialSpec
    from stereo6d.measure import StereoMeasurer
    from stereo6d.rig_file import load_rig
    from stereo6d.sources import StereoSource, open_source
    from stereo6d.teach import teach, write_goal

    measurer = StereoMeasurer(load_rig(args.rig), FiducialSpec.parse(args.marker))
    source = StereoSource(open_source(args.left), open_source(args.right))
    try:
        goal = teach(measurer, source, args.frames, max_spread_px=args.max_spread_px, max_spread_deg=args.max_spread_deg,
                     rig_name=str(args.rig))
    finally:
        source.close()
    write_goal(args.out, goal)
    print(f"stereo6d teach: {args.out} from {goal.frames} frame pairs; corner spread {goal.uv_std_px.max():.3g} px, "
          f"W_s = {', '.join(f'{w:.4g}' for w in goal.W_s)}", file=sys.stderr)
    return 0


def _method_options(args: argparse.Namespace) -> dict:
    from stereo6d.experiment import parse_assignment
    from stereo6d.trials import check_options

    options: dict = {}
    for text in args.option:
        options.update(parse_assignment(text, "--option"))
    check_options(args.method, {k: f"--option {k}" for k in options})  # --max-speed: for the methods that take it
    if args.max_speed:
        speeds = _floats(args.max_speed, (1, 2), "--max-speed")
        options["max_linear_speed"] = speeds[0]
        if len(speeds) == 2:
            options["max_angular_speed"] = speeds[1]
    return options


def cmd_servo(args: argparse.Namespace, drivers: Mapping[str, str], hil_cameras: Callable | None) -> int:
    """``stereo6d servo`` (module docstring). ``drivers``: drivers beyond the library's (the command
    line's ``sim``); ``hil_cameras(driver, calibration, spec, T_flange_marker) -> StereoSource`` for
    ``--left hil --right hil``."""
    import datetime

    import numpy as np

    from stereo6d.errors import ConfigError
    from stereo6d.fiducial import FiducialSpec
    from stereo6d.measure import StereoMeasurer
    from stereo6d.plugins import method_kind
    from stereo6d.results import provenance, write_csv, write_json
    from stereo6d.rig_file import load_rig
    from stereo6d.robots import connect, parse_robot_spec
    from stereo6d.robots.driver import DRIVERS, RobotError
    from stereo6d.servo import (
        FrameFeed,
        ServoSettings,
        build_controller,
        envelope_for,
        joint_velocity_controller,
        servo,
        step_columns,
    )
    from stereo6d.sources import StereoSource, open_source
    from stereo6d.teach import load_goal
    from stereo6d.trials import METHODS

    # ------------------------------------------------------------ everything refused before the arm is touched
    settings = ServoSettings(rate_hz=args.rate, vision_timeout_s=args.vision_timeout, hold_timeout_s=args.hold_timeout,
                             duration_s=args.duration, tolerance_px=args.tolerance_px, tolerance_deg=args.tolerance_deg,
                             settle_s=args.settle, max_joint_speed=args.max_joint_speed)
    calibration = load_rig(args.rig)
    if args.camera_pose:
        calibration = dataclasses.replace(calibration, T_b_cl=_pose(args.camera_pose, "--camera-pose"))
    if calibration.T_b_cl is None:
        raise ConfigError(f"--rig {args.rig}: servo needs the left camera's pose in the robot base: --camera-pose, or T_b_cl "
                          "in a JSON rig (an OpenCV calibration file has none)")
    spec = FiducialSpec.parse(args.marker)
    goal = load_goal(args.goal)
    if goal.marker != str(spec):
        raise ConfigError(f"--goal {args.goal}: taught with the marker {goal.marker}, not {spec}")
    cam = calibration.rig.left
    if goal.image_size != (cam.width, cam.height):
        raise ConfigError(f"--goal {args.goal}: taught on {goal.image_size[0]}x{goal.image_size[1]} px images, the rig file "
                          f"has {cam.width}x{cam.height}")
    hil = args.left == "hil" or args.right == "hil"
    if hil and not (args.left == args.right == "hil" and hil_cameras is not None):
        raise ConfigError("--left/--right: 'hil' is for both cameras together")
    method_kind(args.method, METHODS)
    options = _method_options(args)
    T_flange_marker = _pose(args.flange_marker, "--flange-marker") if args.flange_marker else np.eye(4)
    parse_robot_spec(args.robot, {**DRIVERS, **drivers})
    out = Path(args.out or Path("results") / "servo" / datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S"))
    if out.exists():
        raise ConfigError(f"--out {out}: exists already; a session folder is never overwritten")
    recording = None
    if args.record:
        from stereo6d.recording import Recording

        recording = Recording(args.record)

    # ------------------------------------------------------------ the arm
    try:
        driver = connect(args.robot, T_flange_marker, args.arm_urdf, extra_drivers=drivers)
    except BaseException:
        if recording is not None:
            recording.close(keep=False)
        raise
    measurer = StereoMeasurer(calibration, spec)
    stop = threading.Event()
    handlers = {}
    feed = None
    try:
        controller = build_controller(args.method, goal, measurer.space, calibration.T_b_cl, spec, gain=args.gain,
                                      period_s=settings.period_s, options=options)
        envelope = envelope_for(joint_velocity_controller(controller, driver, [j - 1 for j in args.lock_joint]), driver, settings)
        if hil:
            source = hil_cameras(driver, calibration, spec, T_flange_marker)
        else:
            source = StereoSource(open_source(args.left), open_source(args.right))
        t0 = time.monotonic()

        def clock() -> float:
            return time.monotonic() - t0

        on_frame = None
        if recording is not None:
            def on_frame(m):
                recording.measured_frame(m, measurer.space, calibration.T_b_cl)
        feed = FrameFeed(measurer, source, clock, on_frame).start()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                handlers[sig] = signal.signal(sig, lambda *_: stop.set())
        print(f"stereo6d servo: {driver.name} connected; servoing with {args.method} at {settings.rate_hz:g} Hz "
              "(Ctrl-C stops the arm)", file=sys.stderr, flush=True)
        result = servo(driver, feed, envelope, goal, measurer.space, settings, stop, clock)
    except BaseException:
        # refused or failed before or around the loop: the arm is stopped, nothing is written
        try:
            driver.stop(settings.stop_timeout_s)
        except RobotError:
            pass
        if feed is not None:
            feed.close()
        if recording is not None:
            recording.close(keep=False)
        raise
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        driver.close()

    # ------------------------------------------------------------ the session folder, whole or not at all
    summary = {**result.summary, "method": args.method, "robot": args.robot, "goal": str(args.goal), "rig": str(args.rig),
               "marker": str(spec), "record": args.record}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        write_csv(tmp / "steps.csv", result.rows, step_columns(driver.arm.n_joints))
        write_json(tmp / "summary.json", summary)
        write_json(tmp / "provenance.json", provenance())
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if recording is not None:
            recording.close(keep=False)
        raise
    if recording is not None:
        recording.close()
    timing = result.summary["timing"]
    status = result.status.value
    line = (f"stereo6d servo: {status} after {result.summary['duration_s']:.2f} s, {result.summary['steps']} steps; "
            f"period jitter p50 {timing['period_jitter_ms']['p50'] or 0:.2f} ms, p99 {timing['period_jitter_ms']['p99'] or 0:.2f} ms, "
            f"{timing['late_frames']} late frames, {timing['skipped_commands']} skipped commands; session {out}")
    if result.error:
        rest = result.summary["rest_speed_rad_s"]
        at_rest = "arm stopped" if math.isfinite(rest) else "the arm's rest could not be confirmed: check it"  # the stop failed
        line = f"stereo6d servo: {result.error} ({at_rest}; session {out})"
    print(line, file=sys.stderr)
    return EXIT_CODES[status]
