"""The ``stereo6d`` command. Subcommands import what they need lazily (``sim`` only when simulating)."""

from __future__ import annotations

import argparse
import json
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
    if args.command == "sweep":
        if not isinstance(config.get("sweep"), dict):
            raise ConfigError(f"sweep: expected a [sweep] table, {args.config} has no [sweep] table")
        config["sweep"].update(workers=args.workers, backend=args.backend, address=args.address or "")
        if args.finished_only:
            config["sweep"]["finished_only"] = True
        if args.batch_size is not None:
            config["sweep"]["batch_size"] = args.batch_size
    out = results_root(config, args.out)
    with _recorded(getattr(args, "record", None)):
        summary = run_experiment(config, out, progress=not args.no_progress)
    _print_summary(out)
    return _study_exit_code(summary)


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
    from stereo6d.errors import ConfigError
    from stereo6d.fiducial import FiducialSpec
    from stereo6d.measure import StereoMeasurer, csv_text
    from stereo6d.results import write_text
    from stereo6d.rig_file import load_rig
    from stereo6d.sources import StereoSource, open_source

    source = recording = None
    try:
        spec = FiducialSpec.parse(args.marker)
        measurer = StereoMeasurer(load_rig(args.rig), spec)
        if args.record:
            from stereo6d.recording import Recording

            recording = Recording(args.record)
        source = StereoSource(open_source(args.left), open_source(args.right))
        space, T_b_cl = measurer.space, measurer.calibration.T_b_cl
        rows = measurer.measure(source, None if recording is None else lambda f: recording.measured_frame(f, space, T_b_cl))
    except ConfigError as exc:
        print(f"stereo6d measure: {exc}", file=sys.stderr)
        if recording is not None:
            recording.close(keep=False)
        return 2
    finally:
        if source is not None:
            source.close()
    text = csv_text(rows)
    # only once every frame is measured: an error leaves nothing behind
    if args.out:
        write_text(args.out, text)
    else:
        sys.stdout.write(text)
    if recording is not None:
        recording.close()
    print(f"stereo6d measure: {len(rows)} frame pairs, marker visible in {sum(r['visible'] for r in rows)}", file=sys.stderr)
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


def _method_options(texts: list[str]) -> dict:
    """``--option KEY=VALUE`` arguments as a method's options (VALUE read as TOML, bare words as strings)."""
    from stereo6d.experiment import parse_assignment

    options: dict = {}
    for text in texts:
        options.update(parse_assignment(text))
    return options


def _cmd_trials_run(args: argparse.Namespace) -> int:
    from stereo6d.trials import load_trial_set, run_trials

    options = {**_method_options(args.option),
               **{k: v for k, v in (("interaction", args.interaction), ("depth", args.depth)) if v is not None}}
    summary = run_trials(load_trial_set(args.trials), args.method, args.out, options, save_traces=not args.no_traces)
    print(json.dumps({k: summary[k] for k in ("method", "n", "converged", "success_rate")}))
    return 0


METHOD_HELP = ("a built-in method (ibvs, ibvs-est, ibvs-mean, ibvs-partitioned, 2.5d, pbvs, 6d, 6d-smc: stereo6d.trials.METHODS), a factory 'package.module:function', "
               "or the name of an installed 'stereo6d.methods' entry point")


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from pathlib import Path

    from stereo6d.benchmark import benchmark_config
    from stereo6d.errors import ConfigError, Stereo6dError
    from stereo6d.experiment import parse_assignment, run_experiment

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
    try:
        config = benchmark_config(args.method, gain=args.gain, options=_method_options(args.option) if args.option else None,
                                  baselines=args.baselines, suites=args.suites, rendered=args.rendered, quick=args.quick, overrides=[parse_assignment(s) for s in args.set])
        config["sweep"].update(workers=args.workers)
        out = Path(args.out or f"results/benchmark_{args.method.replace(':', '_')}")
        summary = run_experiment(config, out, progress=not args.no_progress)
    except Stereo6dError as exc:
        print(f"stereo6d benchmark: {exc}", file=sys.stderr)
        return 2
    if summary["status"] != "completed":
        print(f"benchmark: {summary['status']} after {summary['wall_time_s']:.1f} s; the finished trials are kept in {out} "
              "and the same command resumes", file=sys.stderr)
        return _study_exit_code(summary)
    from paper_figures import make_figures

    files = make_figures(out)
    print((out / "benchmark.md").read_text(), end="")
    print(f"benchmark: {summary['status']} in {summary['wall_time_s']:.1f} s; table {out / 'benchmark.md'}, "
          f"{out / 'benchmark.csv'}; {len(files)} figure files in {out / 'figures'}", file=sys.stderr)
    return _study_exit_code(summary)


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
    parser = argparse.ArgumentParser(prog="stereo6d", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench", help="print performance figures as one JSON object")
    p.add_argument("keys", nargs="*", help="benchmark keys (default: all)")
    p.set_defaults(func=_cmd_bench)
    p = sub.add_parser("trials", help="replay trial sets")
    trials_sub = p.add_subparsers(dest="trials_command", required=True)
    p = trials_sub.add_parser("run", help="run a trial file; write DIR/trials.csv, DIR/summary.json, DIR/traces/")
    p.add_argument("--method", required=True, help=METHOD_HELP)
    p.add_argument("--trials", required=True, help="trial file (JSON)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--interaction", choices=["current", "desired", "mean"], help="IBVS interaction matrix (default: current)")
    p.add_argument("--depth", choices=["true", "constant", "desired", "estimated"], help="IBVS depths (default: true)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a method option, e.g. --option damping=0.05 (repeatable; overrides the file's)")
    p.add_argument("--no-traces", action="store_true", help="do not write DIR/traces/<id>.npz")
    p.set_defaults(func=_cmd_trials_run)
    p = sub.add_parser("measure", help="the 6D visual pose of every frame pair of recorded stereo images (CSV)")
    p.add_argument("--rig", required=True, help="stereo calibration: OpenCV FileStorage (YAML/XML: K1 D1 K2 D2 R T "
                   "image_width image_height) or the project's JSON rig")
    p.add_argument("--left", required=True, help="left images: a folder (sorted file names), a video file, or device:<index>")
    p.add_argument("--right", required=True, help="right images, paired with the left ones by index")
    p.add_argument("--marker", required=True, metavar="SPEC", help="aruco:<DICTIONARY>:<id>:<side_m>, e.g. aruco:DICT_4X4_50:7:0.08")
    p.add_argument("--out", metavar="CSV", help="CSV file (default: standard output); columns "
                   "frame, visible, x_s, y_s, z_s, alpha_s, beta_s, gamma_s, cos_beta_s")
    p.add_argument("--record", metavar="FILE.rrd", help="also write a rerun recording (needs the [viz] extra): both images, "
                   "the detected corners, W_s, the rig and marker frames")
    p.set_defaults(func=_cmd_measure)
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
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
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
    p.add_argument("--workers", type=int, default=1, help="worker processes / Ray tasks in flight (default 1)")
    p.add_argument("--backend", choices=("process", "ray"), default="process", help="default: process")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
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
    print(message, file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run a command. Exit codes: 0 done, 2 refused input (any :class:`~stereo6d.errors.Stereo6dError`,
    its message on one line), 1 an unexpected error (one line; the traceback with ``--debug``), 130
    interrupted; a study's own status decides the rest (``_study_exit_code``)."""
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
        text = str(exc).strip().splitlines()
        first = text[0][:300] if text else ""
        _fail(args, f"stereo6d {command}: unexpected {type(exc).__name__}: {first}"
                    + ("" if args.debug else " (run with --debug for the traceback)"))
        return 1


if __name__ == "__main__":
    sys.exit(main())
