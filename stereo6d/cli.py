"""The ``stereo6d`` command. Subcommands import what they need lazily (``sim`` only when simulating)."""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
import traceback


def _cmd_bench(args: argparse.Namespace) -> int:
    from stereo6d.bench import BENCHMARKS, run_benchmarks

    keys = args.keys or list(BENCHMARKS)
    unknown = [k for k in keys if k not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark keys {unknown}; known: {sorted(BENCHMARKS)}", file=sys.stderr)
        return 2
    print(json.dumps(run_benchmarks(keys), indent=2))
    return 0


def _study_exit_code(summary: dict) -> int:
    return {"completed": 0, "interrupted": 130}.get(summary["status"], 1)


def _print_summary(out) -> None:
    from pathlib import Path

    # the file, not the in-memory dict: its non-finite floats are already JSON nulls
    summary = json.loads((Path(out) / "summary.json").read_text())
    print(json.dumps({k: summary.get(k) for k in ("name", "status", "wall_time_s", "metrics")} | {"out": str(out)}, indent=2))


def _load_study(args: argparse.Namespace) -> dict:
    from stereo6d.experiment import load_config, parse_assignment

    return load_config(args.config, quick=args.quick, overrides=[parse_assignment(s) for s in args.set])


@contextmanager
def _recorded(path: str | None) -> Iterator[None]:
    """Record every closed-loop run of the block into the rerun file ``path`` (none when None)."""
    if not path:
        yield
        return
    from stereo6d.recording import Recording
    from stereo6d.runner import observed

    with Recording(path) as recording, observed(recording):
        yield


def _cmd_run(args: argparse.Namespace) -> int:
    from stereo6d.errors import ConfigError
    from stereo6d.experiment import results_root, run_experiment

    config = _load_study(args)
    ray_session = None
    if args.command == "sweep":
        if not isinstance(config.get("sweep"), dict):
            raise ConfigError(f"sweep: expected a [sweep] table, {args.config} has no [sweep] table")
        ray_session = _sweep_arguments(config["sweep"], args)
    out = results_root(config, args.out)
    try:
        with _recorded(getattr(args, "record", None)):
            summary = run_experiment(config, out, progress=not args.no_progress)
    finally:
        _end_ray(ray_session)
    _print_summary(out)
    if summary["status"] == "interrupted" and args.command == "sweep":
        print(f"stereo6d sweep: interrupted; the finished trials are kept in {out}: rerun the same command to resume",
              file=sys.stderr)
    return _study_exit_code(summary)


def _sweep_arguments(sweep: dict, args: argparse.Namespace) -> dict | None:
    """Apply ``stereo6d sweep``'s options to the config's ``[sweep]`` (those given; the others keep
    the config's values) and, on Ray, connect before any work (a bad address is refused here);
    returns the Ray session (:func:`stereo6d.sweep.connect_ray`) or None."""
    from stereo6d.errors import ConfigError

    if args.address is not None:
        if args.backend == "process":
            raise ConfigError("--address: a Ray cluster's address, for --backend ray (given --backend process)")
        sweep.update(backend="ray", address=args.address)  # an address implies Ray
    elif args.backend is not None:
        sweep["backend"] = args.backend
    if args.workers is not None:
        sweep["workers"] = args.workers
    if args.finished_only:
        sweep["finished_only"] = True
    if args.batch_size is not None:
        sweep["batch_size"] = args.batch_size
    return _ray_session(sweep, args.workers is not None, "sweep")


def _ray_session(sweep: dict, workers_given: bool, command: str) -> dict | None:
    """On Ray (``sweep.backend = "ray"``, not ``finished_only``), connect before any work (a bad
    address is refused here) and, unless ``--workers`` was given, keep as many tasks in flight as
    the cluster joined has CPUs; returns the Ray session (:func:`stereo6d.sweep.connect_ray`) or None."""
    from stereo6d.sweep import SweepSettings, connect_ray

    if sweep.get("backend") != "ray" or sweep.get("finished_only"):
        return None
    session = connect_ray(SweepSettings.from_config({"sweep": sweep}))
    if not workers_given and session["existing"]:  # a cluster: as many tasks in flight as it has CPUs
        sweep["workers"] = max(1, session["cpus"])
    print(f"stereo6d {command}: Ray: {session['where']} ({session['cpus']} CPUs), {sweep.get('workers', 1)} tasks in flight",
          file=sys.stderr)
    return session


def _end_ray(session: dict | None) -> None:
    """Shut down the Ray connection a command made (:func:`_ray_session`)."""
    if session is not None and session["started"]:
        import ray

        ray.shutdown()


def _cmd_figures(args: argparse.Namespace) -> int:
    from pathlib import Path

    from paper_figures import make_figures

    roots = [Path(r) for r in args.results]
    dirs = [d for r in roots for d in ([r] if (r / "summary.json").exists() else sorted(p.parent for p in r.glob("*/summary.json")))]
    if not dirs:
        print(f"no summary.json in {args.results} or their subfolders", file=sys.stderr)
        return 2
    for d in dirs:
        files = make_figures(d, None if args.out is None else Path(args.out) / d.name)
        print(f"{d}: {len(files)} figure files")
    return 0


def _cmd_measure(args: argparse.Namespace) -> int:
    from stereo6d.fiducial import FiducialSpec
    from stereo6d.measure import StereoMeasurer, csv_header, csv_line
    from stereo6d.results import LineFile
    from stereo6d.rig_file import BASELINE_RANGE_M, load_rig
    from stereo6d.sources import StereoSource, open_source

    # each row written (flushed) as measured: Ctrl-C keeps the finished rows and closes the recording;
    # refused input (any error) removes what was written
    source = recording = None
    out = LineFile(args.out, csv_header())
    visible, interrupted = 0, False
    try:
        spec = FiducialSpec.parse(args.marker)
        measurer = StereoMeasurer(load_rig(args.rig, baseline_range_m=None if args.any_baseline else BASELINE_RANGE_M), spec,
                                  refinement=args.corners)
        if args.record:
            from stereo6d.recording import Recording

            recording = Recording(args.record)
        rig, T_b_cl = measurer.calibration.rig, measurer.calibration.T_b_cl
        source = StereoSource(*(open_source(s, (c.width, c.height)) for s, c in ((args.left, rig.left), (args.right, rig.right))))
        try:
            for frame in measurer.frames(source, args.frames, args.duration):
                if recording is not None:
                    recording.measured_frame(frame, measurer.space, T_b_cl)
                out.write(csv_line(frame.row()))
                visible += frame.measurement is not None
        except KeyboardInterrupt:
            interrupted = True
    except BaseException:
        out.close(keep=False)
        if recording is not None:
            recording.close(keep=False)
        raise
    finally:
        if source is not None:
            source.close()
    out.close(keep=out.lines > 0)
    if recording is not None:
        recording.close(keep=out.lines > 0)
    print(f"stereo6d measure: {out.lines} frame pairs, marker visible in {visible}"
          + (" (interrupted; the finished rows are kept)" if interrupted else ""), file=sys.stderr)
    return 130 if interrupted else 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from stereo6d.calibration import CharucoBoardSpec, calibrate_stereo
    from stereo6d.errors import ConfigError
    from stereo6d.sources import StereoSource, open_source

    board = CharucoBoardSpec.parse(args.board)
    if any(str(spec).startswith("device:") for spec in (args.left, args.right)):
        raise ConfigError("calibrate: expected recorded pairs (--left, --right: folders or video files), got a live camera")
    source = StereoSource(open_source(args.left), open_source(args.right))
    files = getattr(source.left, "files", None)  # a folder's: the views named by their left image
    try:
        calibration = calibrate_stereo(((files[k].name if files else f"frame {k}", left, right)
                                        for k, (left, right) in enumerate(source)), board)
    finally:
        source.close()
    calibration.write(args.out)  # only now: a refused set leaves nothing
    print(calibration.report(), file=sys.stderr)
    print(f"stereo6d calibrate: wrote {args.out}", file=sys.stderr)
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from experiments import STUDIES, config_path
    from paper_figures import make_figures
    from paper_figures.readme import results_section, update_readme
    from stereo6d.experiment import load_config, resolve, run_experiment, validate

    t0, code = time.perf_counter(), 0
    names = args.only or list(STUDIES)
    configs = [load_config(config_path(n), quick=args.quick) for n in names]
    for config in configs:  # every config refused before any study runs
        resolve(config["experiment"]["entry"])
        validate(config)
    for name, config in zip(names, configs):
        summary = run_experiment(config, Path(args.results) / name, progress=not args.no_progress)
        print(f"{name}: {summary['status']} in {summary['wall_time_s']:.1f} s", file=sys.stderr)
        code = code or _study_exit_code(summary)
        if summary["status"] == "interrupted":
            return 130
    for name in names:
        files = make_figures(Path(args.results) / name)
        print(f"{name}: {len(files)} figure files", file=sys.stderr)
    if args.readme:
        readme = Path(args.readme)
        # every study with saved results, so that re-running a few (--only) keeps the others
        update_readme(readme, results_section(args.results, list(STUDIES), readme.parent))
    print(f"reproduce{' --quick' if args.quick else ''}: {len(names)} studies in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return code


def _add_study_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="study config (TOML)")
    p.add_argument("--quick", action="store_true", help="apply the config's [quick] overrides")
    p.add_argument("--out", help="results folder (default: results/<experiment.name>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set sweep.n_trials=10 (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1 (else argparse names the flag, exit 2)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, found {text!r}")
    return value


def _method_options(texts: list[str], method: str, flags: dict | None = None) -> dict:
    """``--option KEY=VALUE`` arguments (VALUE read as TOML, bare words as strings) and the options
    given by flags of their own (``flags``: option name -> value, ``--NAME``) as ``method``'s
    options; one that a built-in method does not take is refused (:func:`stereo6d.trials.check_options`)."""
    from stereo6d.experiment import parse_assignment
    from stereo6d.trials import check_options

    options: dict = {}
    for text in texts:
        options.update(parse_assignment(text, "--option"))
    if "gain" in options:
        from stereo6d.errors import ConfigError

        raise ConfigError("--option gain: the gain is not a method option but controller.gain: set it with --gain")
    check_options(method, {**{k: f"--option {k}" for k in options}, **{k: f"--{k}" for k in flags or {}}})
    return {**options, **(flags or {})}


def _cmd_trials_run(args: argparse.Namespace) -> int:
    from stereo6d.errors import ConfigError
    from stereo6d.trials import load_trial_set, run_trials, trial_set_to_dict, with_controller

    options = _method_options(args.option, args.method, {k: v for k, v in (("interaction", args.interaction),
                                                                            ("depth", args.depth)) if v is not None})
    if (args.trials is None) == (args.suite is None) or (args.suite is None) != (args.case is None):
        raise ConfigError("expected either --trials FILE or --suite SUITE --case ID")
    method = args.method
    if args.suite is not None:
        from stereo6d.benchmark import case_trial_set

        trial_set, method = case_trial_set(args.suite, args.case, args.method, gain=args.gain, options=options)
    else:
        trial_set = load_trial_set(args.trials)
        if args.gain is not None:
            trial_set = with_controller(trial_set, {**trial_set_to_dict(trial_set)["controller"], "gain": args.gain})
    summary = run_trials(trial_set, method, args.out, options, save_traces=not args.no_traces)
    print(json.dumps({k: summary[k] for k in ("method", "n", "converged", "success_rate")}))
    return 0


METHOD_HELP = ("a built-in method (ibvs, ibvs-est, ibvs-mean, ibvs-partitioned, 2.5d, pbvs, 6d, 6d-smc: stereo6d.trials.METHODS), a factory 'package.module:function', "
               "or the name of an installed 'stereo6d.methods' entry point")


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from pathlib import Path

    from stereo6d.benchmark import benchmark_config, trials_csv_name
    from stereo6d.errors import ConfigError
    from stereo6d.experiment import parse_assignment, validate
    from stereo6d.sweep import machine_cpus

    if args.write_suites is not None:
        from stereo6d.trial_suites import SUITES_DIR, write_suites

        try:
            for path in write_suites(args.write_suites or SUITES_DIR):
                print(path)
        except ConfigError as exc:
            print(f"stereo6d benchmark --write-suites: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.list:
        from stereo6d.benchmark import catalogue

        print(json.dumps(catalogue(), indent=2))
        return 0
    if args.method is None:
        print("stereo6d benchmark: expected --method NAME (or --list, --write-suites)", file=sys.stderr)
        return 2
    # a refusal or a method that failed on some cases: main prints it (the traceback with --debug), exit 2
    config = benchmark_config(args.method, gain=args.gain, options=_method_options(args.option, args.method) if args.option else None,
                              baselines=args.baselines, suites=args.suites, rendered=args.rendered, quick=args.quick, overrides=[parse_assignment(s) for s in args.set])
    sweep = config["sweep"]
    if args.workers is not None:
        sweep["workers"] = args.workers
    elif "workers" not in sweep:  # a config of its own may say; the benchmark's: a worker per CPU
        sweep["workers"] = machine_cpus()
        if sweep.get("backend") != "ray":
            print(f"benchmark: {sweep['workers']} worker processes (this machine's CPUs; --workers N to choose)",
                  file=sys.stderr)
    # everything is checked before anything is touched (--fresh forgets the finished cases only then)
    validate(config)
    out = Path(args.out or f"results/benchmark_{args.method.replace(':', '_')}")
    ray_session = _ray_session(sweep, args.workers is not None, "benchmark")
    try:
        summary = _run_benchmark(args, config, out)
    finally:
        _end_ray(ray_session)
    if summary["status"] != "completed":
        print(f"benchmark: {summary['status']} after {summary['wall_time_s']:.1f} s; the finished trials are kept in {out} "
              "and the same command resumes", file=sys.stderr)
        return _study_exit_code(summary)
    from paper_figures import make_figures

    files = make_figures(out)
    print((out / "benchmark.md").read_text(), end="")
    print(f"benchmark: {summary['status']} in {summary['wall_time_s']:.1f} s; table {out / 'benchmark.md'}, "
          f"{out / 'benchmark.csv'}; {len(files)} figure files in {out / 'figures'}", file=sys.stderr)
    for suite, s in summary["metrics"]["suites"].items():  # a bug rather than a control failure: said aloud
        n = s["methods"][args.method]["failures"].get("invalid_command", 0)
        if n:
            print(f"benchmark: {args.method} gave an invalid command (non-finite, or beyond stereo6d.runner.MAX_COMMAND) on "
                  f"{n} of {s['n_cases']} cases of {suite}: see the message column of "
                  f"{out / trials_csv_name(suite, args.method)}", file=sys.stderr)
    return _study_exit_code(summary)


def _run_benchmark(args: argparse.Namespace, config: dict, out) -> dict:
    """Forget the finished cases (``--fresh``) or say why they are not reused, then run the benchmark."""
    from stereo6d.benchmark import forget_finished, rerun_reasons
    from stereo6d.experiment import run_experiment

    if args.fresh:
        n = forget_finished(out)
        if n:
            print(f"benchmark: --fresh: {n} finished cases in {out} forgotten, every case runs", file=sys.stderr)
    else:
        reasons = rerun_reasons(out, config)
        if reasons:
            print(f"benchmark: the finished cases in {out} are not reused, they run again: {'; '.join(reasons)}", file=sys.stderr)
    return run_experiment(config, out, progress=not args.no_progress)


DESCRIPTION = ("Uncalibrated stereo 6D visual servoing: run the studies, sweeps and the benchmark, replay trial sets, "
               "measure recorded stereo images, draw figures. 'stereo6d COMMAND --help' describes a command.")

#: Per command: what it does, in plain words, and one example (``stereo6d COMMAND --help``).
USAGE = {
    "bench": ("Time the library's hot paths and print the figures as one JSON object.",
              "stereo6d bench ibvs_step_us sixd_step_us"),
    "trials": ("Replay trial sets: JSON files that pin down exact trials.",
               "stereo6d trials run --trials my_trials.json --method 6d --out results/my_trials"),
    "trials run": ("Run every trial of a trial file, or one case of a benchmark suite, with one method; write DIR/trials.csv "
                   "(one row per trial), DIR/summary.json and DIR/traces/<id>.npz. A suite case runs with the benchmark's "
                   "gain and options for a built-in method (PBVS's fraction per step among them).",
                   "stereo6d trials run --suite e2_v1 --case mc0007 --method pbvs --out results/replay"),
    "measure": ("Measure the 6D visual pose of the marker in every frame pair of recorded stereo images and write it as CSV.",
                "stereo6d measure --rig rig.yaml --left left/ --right right/ --marker aruco:DICT_4X4_50:7:0.08 --out poses.csv"),
    "calibrate": ("Calibrate a stereo pair from image pairs of a printed ChArUco board and write the rig file that "
                  "--rig reads (OpenCV FileStorage), with the RMS reprojection error overall and per view, the rejected "
                  "views and why, and the baseline.",
                  "stereo6d calibrate --left left/ --right right/ --board charuco:DICT_5X5_100:9:6:0.03:0.022 --out stereo.yml"),
    "benchmark": ("Run a controller method on the versioned trial suites beside the built-in methods and write the "
                  "comparison: DIR/benchmark.md (also printed), DIR/benchmark.csv, one CSV per suite and method, figures. "
                  "Finished cases in DIR are reused only when the method, its code, gain and options are those that "
                  "produced them; a method that fails on any case fails the run, naming the cases.",
                  "stereo6d benchmark --method my_servo:make_controller --quick"),
    "run": ("Run one study from its config (TOML) into its results folder.",
            "stereo6d run experiments/configs/e1_pi_rotation.toml --quick"),
    "sweep": ("Run a study's trials over worker processes or a Ray cluster; rerunning the same command resumes it.",
              "stereo6d sweep experiments/configs/e2_monte_carlo.toml --workers 2"),
    "reproduce": ("Run every study, then draw every figure.", "stereo6d reproduce --quick"),
    "figures": ("Draw the figures of saved results (PNG and PDF).", "stereo6d figures results/e2_monte_carlo"),
    "teach": ("Record a goal for servo: the marker's corners and W_s averaged over frame pairs of the rig, refused when "
              "they vary too much (the marker or the rig moved).",
              "stereo6d teach --rig rig.json --left device:0 --right device:2 --marker aruco:DICT_4X4_50:7:0.08 --out goal.json"),
    "servo": ("Servo a real arm (Franka, xArm) or the simulated xArm6 to a taught goal: a method at velocity level behind "
              "the safety envelope, in a real-time loop that stops the arm on every way out; writes a session folder "
              "(steps.csv, summary.json).",
              "stereo6d servo --rig rig.json --left device:0 --right device:2 --marker aruco:DICT_4X4_50:7:0.08 "
              "--goal goal.json --robot franka:172.16.0.2 --method 6d"),
}


def _describe(parser: argparse.ArgumentParser, name: str = "") -> None:
    """Set the description and the example of every (sub)command of :data:`USAGE`."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command, sub in action.choices.items():
                full = f"{name} {command}".strip()
                if full in USAGE:
                    sub.description, example = USAGE[full]
                    sub.epilog = f"example: {example}"
                _describe(sub, full)


def _cmd_teach(args: argparse.Namespace) -> int:
    from stereo6d.servo_cli import cmd_teach

    return cmd_teach(args)


def _hil_cameras(driver, calibration, spec, T_flange_marker):
    from sim.hil_cameras import arm_cameras  # PyBullet, at the edge

    return arm_cameras(driver, calibration, spec, T_flange_marker)


def _cmd_servo(args: argparse.Namespace) -> int:
    from stereo6d.servo_cli import cmd_servo

    return cmd_servo(args, drivers={"sim": "sim.robot_driver:connect"}, hil_cameras=_hil_cameras)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereo6d", description=DESCRIPTION,
                                     epilog="examples: stereo6d benchmark --method 6d --quick; stereo6d reproduce --quick")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench", help="print performance figures as one JSON object")
    p.add_argument("keys", nargs="*", help="benchmark keys (default: all)")
    p.set_defaults(func=_cmd_bench)
    p = sub.add_parser("trials", help="replay trial sets")
    trials_sub = p.add_subparsers(dest="trials_command", required=True)
    p = trials_sub.add_parser("run", help="run a trial file, or one case of a benchmark suite; write DIR/trials.csv, "
                                           "DIR/summary.json, DIR/traces/")
    p.add_argument("--method", required=True, help=METHOD_HELP)
    p.add_argument("--trials", help="trial file (JSON)")
    p.add_argument("--suite", help="instead of --trials: a benchmark suite (e2, e2_v1 or a .json suite file), with --case")
    p.add_argument("--case", metavar="ID", help="the suite case to replay, run with the benchmark's gain and options for a "
                                                "built-in method (the case's gain for any other)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--gain", type=float, help="the method's controller.gain (default: the file's, or the benchmark's with --suite)")
    p.add_argument("--interaction", choices=["current", "desired", "mean"],
                   help="IBVS methods only: the interaction matrix (default: current)")
    p.add_argument("--depth", choices=["true", "constant", "desired", "estimated"], help="IBVS methods only: the depths "
                                                                                         "(default: true)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a method option, e.g. --option damping=0.05 (repeatable; overrides the file's)")
    p.add_argument("--no-traces", action="store_true", help="do not write DIR/traces/<id>.npz")
    p.set_defaults(func=_cmd_trials_run)
    p = sub.add_parser("measure", help="the 6D visual pose of every frame pair of recorded or live stereo images (CSV)")
    p.add_argument("--rig", required=True, help="stereo calibration: OpenCV FileStorage (YAML/XML: K1 D1 K2 D2 R T "
                   "image_width image_height) or the project's JSON rig")
    p.add_argument("--left", required=True, help="left images: a folder (file names in natural order), a video file, or "
                   "device:<index> (opened at the rig file's image size)")
    p.add_argument("--right", required=True, help="right images, paired with the left ones by index")
    p.add_argument("--marker", required=True, metavar="SPEC", help="aruco:<DICTIONARY>:<id>:<side_m> (an ArUco marker, "
                   "side_m its black square's side) or discs:<DICTIONARY>:<id>:<side_m> (a disc board, side_m between its discs' centres; "
                   "stereo6d.fiducial.disc_board_image), e.g. discs:DICT_4X4_50:7:0.08")
    p.add_argument("--out", metavar="CSV", help="CSV file, each row written as measured (default: standard output); columns "
                   "frame, visible, x_s, y_s, z_s, alpha_s, beta_s, gamma_s, cos_beta_s")
    p.add_argument("--record", metavar="FILE.rrd", help="also write a rerun recording (needs the [viz] extra): both images, "
                   "the detected corners, W_s, the rig and marker frames")
    p.add_argument("--frames", type=int, metavar="N", help="stop after N frame pairs (default: the end of the sources)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (a live camera; Ctrl-C also stops, "
                   "keeping every finished row)")
    p.add_argument("--corners", default="subpix", metavar="REFINEMENT", help="corner refinement (stereo6d.fiducial.REFINEMENTS): "
                   "subpix (default), ecc (the whole marker fitted: corners about 20 times closer on synthetic images), contour, "
                   "apriltag, none")
    p.add_argument("--any-baseline", action="store_true", help="accept a rig file whose baseline |T| lies outside "
                   "1 cm - 5 m (refused by default: T is in metres)")
    p.set_defaults(func=_cmd_measure)
    p = sub.add_parser("calibrate", help="a stereo rig file (for --rig) from image pairs of a ChArUco board")
    p.add_argument("--left", required=True, help="left images: a folder (file names in natural order) or a video file")
    p.add_argument("--right", required=True, help="right images, paired with the left ones by index")
    p.add_argument("--board", required=True, metavar="SPEC", help="charuco:<DICTIONARY>:<squares_x>:<squares_y>:<square_m>:"
                   "<marker_m>, e.g. charuco:DICT_5X5_100:9:6:0.03:0.022 (sides as printed, in metres)")
    p.add_argument("--out", required=True, metavar="RIG.yml", help="the rig file (OpenCV FileStorage, YAML or XML by the "
                   "suffix), with the RMS error per view, the rejected views and the baseline")
    p.set_defaults(func=_cmd_calibrate)
    from stereo6d.servo_cli import add_servo_arguments, add_teach_arguments

    p = sub.add_parser("teach", help="record a goal: the marker's corners and W_s averaged over frame pairs (JSON)")
    add_teach_arguments(p)
    p.set_defaults(func=_cmd_teach)
    p = sub.add_parser("servo", help="servo a real arm to a taught goal: a method at velocity level behind the safety "
                                     "envelope, in a real-time loop; writes a session folder")
    add_servo_arguments(p, METHOD_HELP)
    p.set_defaults(func=_cmd_servo)
    p = sub.add_parser("benchmark", help="run a method on the versioned trial suites beside the built-in methods; "
                                         "write the comparison table (Markdown, CSV) and figures")
    p.add_argument("--method", help=METHOD_HELP)
    p.add_argument("--quick", action="store_true", help="a few cases of each group (the suites' [quick] selection)")
    p.add_argument("--rendered", action="store_true", help="also E2's rendered subset on the PyBullet arm (the method at "
                                                          "velocity level, EE twist)")
    p.add_argument("--out", help="results folder (default: results/benchmark_<method>)")
    p.add_argument("--gain", type=float, help="the method's controller.gain (default 3)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="a method option (repeatable)")
    p.add_argument("--baselines", nargs="+", metavar="NAME", help="built-in methods to compare with (default: all)")
    p.add_argument("--suites", nargs="+", metavar="SUITE",
                   help="suites to run: names of the config's [suites] or suite files (.json) (default: every [suites] entry)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of stereo6d/suites/benchmark.toml, e.g. --set suites.e2.cases_per_group=5")
    p.add_argument("--workers", type=_positive_int, metavar="N", help="worker processes (default: one per CPU of this "
                   "machine); on Ray (--set sweep.backend=ray) tasks in flight (default: one per CPU of the cluster)")
    p.add_argument("--fresh", action="store_true", help="rerun every case, even those finished in --out by the same "
                                                       "method, code (its modules and the modules of your own they "
                                                       "import), gain and options (which are otherwise reused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--list", action="store_true", help="print the methods (built-in and installed entry points) and the "
                                                      "suites as JSON and exit")
    p.add_argument("--write-suites", nargs="?", const="", metavar="DIR",
                   help="write every suite file from its recipe (stereo6d/suites/*_v*.toml) into DIR "
                        "(default: stereo6d/suites) and exit")
    p.set_defaults(func=_cmd_benchmark)
    p = sub.add_parser("run", help="run one study from its config into its results folder")
    _add_study_arguments(p)
    p.add_argument("--record", metavar="FILE.rrd", help="also write a rerun recording of every closed-loop run (needs the "
                   "[viz] extra): images with detected and desired points, W_s and W_sd, ground-truth errors, joint "
                   "torques, rig and marker frames, on the simulation clock")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("sweep", help="run a study's trials over worker processes or a Ray cluster (resumes)")
    _add_study_arguments(p)
    p.add_argument("--workers", type=_positive_int, metavar="N", help="worker processes / Ray tasks in flight (default: the config's "
                                                 "sweep.workers; on a Ray cluster given by --address, its CPUs)")
    p.add_argument("--backend", choices=("process", "ray"), help="default: the config's sweep.backend (process), ray "
                                                                 "with --address")
    p.add_argument("--address", help="Ray cluster address, implies --backend ray: HEAD_IP:6379 on a node of the cluster, "
                                     "auto (the head running on this machine), ray://HEAD_IP:10001 (needs ray[client]); "
                                     "default: a Ray instance already running on this machine, else a new local one")
    p.add_argument("--finished-only", action="store_true",
                   help="run no trial: the study reports the trials already finished in its results folder")
    p.add_argument("--batch-size", type=int, help="trials per task of a sweep with a batch_task (default: sweep.batch_size)")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("reproduce", help="run every study, then draw every figure")
    p.add_argument("--quick", action="store_true", help="short versions of every study (about 2 min on 2 cores)")
    p.add_argument("--results", default="results", help="results root (default: results)")
    p.add_argument("--readme", help="regenerate the results section of this README from the summaries")
    p.add_argument("--only", nargs="+", metavar="STUDY", help="only these studies")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_reproduce)
    p = sub.add_parser("figures", help="draw the figures of saved results (PNG + PDF)")
    p.add_argument("results", nargs="+", help="results folders, or roots holding them")
    p.add_argument("--out", help="figure root (default: <results>/figures)")
    p.set_defaults(func=_cmd_figures)
    _add_debug_option(parser)
    _describe(parser)
    return parser


def _add_debug_option(parser: argparse.ArgumentParser, top: bool = True) -> None:
    """``--debug`` on the command and every subcommand (``stereo6d --debug run ...`` or ``stereo6d run
    ... --debug``); a subcommand's default never overrides the command's."""
    parser.add_argument("--debug", action="store_true", default=False if top else argparse.SUPPRESS,
                        help="print the traceback of an error")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in {id(p): p for p in action.choices.values()}.values():
                _add_debug_option(sub, top=False)


def _fail(args: argparse.Namespace, message: str) -> None:
    if args.debug:
        traceback.print_exc()
        detail = getattr(sys.exc_info()[1], "detail", None)  # the traceback of a failure in a worker
        if detail:
            print(f"The failure, where it happened:\n{detail}", end="", file=sys.stderr)
    print(message, file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run a command. Exit codes: 0 done, 2 refused input (any :class:`~stereo6d.errors.Stereo6dError`,
    its message on one line), 1 an unexpected error (one line; the traceback with ``--debug``), 130
    interrupted, 141 (128 + SIGPIPE, as a Unix tool killed by it) standard output closed by its reader
    (``stereo6d benchmark --list | head``), quietly; a study's own status decides the rest
    (``_study_exit_code``)."""
    try:
        try:
            return _run_command(argv)
        finally:
            sys.stdout.flush()  # what is still buffered meets a closed pipe here, not at the interpreter's exit
    except BrokenPipeError:  # standard output's (the flush, or _run_command's check)
        # the interpreter flushes standard output again at exit: into nothing now
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE


def _stdout_closed() -> bool:
    """Whether standard output is a pipe (or socket) whose reader has gone: its end polls as an error
    or hang-up. Tells a reader that stopped reading from a broken pipe of anything else (a worker's
    connection), which stays an unexpected error."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a file (a test's capture): not a closed pipe
        return False
    if not hasattr(select, "poll"):  # Windows: no way to tell, taken for standard output's (the usual recipe)
        return True
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


def _run_command(argv: list[str] | None) -> int:
    """Parse ``argv`` and run its command (:func:`main`)."""
    from stereo6d.errors import Stereo6dError

    args = build_parser().parse_args(argv)
    command = " ".join(c for c in (args.command, getattr(args, "trials_command", None)) if c)
    try:
        return args.func(args)
    except Stereo6dError as exc:
        _fail(args, f"stereo6d {command}: {exc}")
        return 2
    except KeyboardInterrupt:
        _fail(args, f"stereo6d {command}: interrupted")
        return 130
    except Exception as exc:
        if isinstance(exc, BrokenPipeError) and _stdout_closed():
            raise  # a reader that stopped reading, not an error: main's
        text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", str(exc)).strip().splitlines()  # Ray colours its messages
        first = text[0][:300] if text else ""
        _fail(args, f"stereo6d {command}: unexpected {type(exc).__name__}: {first}"
                    + ("" if args.debug else " (run with --debug for the traceback)"))
        return 1


if __name__ == "__main__":
    sys.exit(main())
