"""The ``stereo6d`` command. Subcommands import what they need lazily (``sim`` only when simulating)."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_bench(args: argparse.Namespace) -> int:
    from stereo6d.bench import BENCHMARKS, run_benchmarks

    keys = args.keys or list(BENCHMARKS)
    unknown = [k for k in keys if k not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark keys {unknown}; known: {sorted(BENCHMARKS)}", file=sys.stderr)
        return 2
    print(json.dumps(run_benchmarks(keys), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereo6d", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench", help="print performance figures as one JSON object")
    p.add_argument("keys", nargs="*", help="benchmark keys (default: all)")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
