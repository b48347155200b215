"""The ``uvs`` console command."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uvs",
        description=(
            "Uncalibrated visual servoing of a 6-DOF eye-in-hand arm in Drake: "
            "homography-based planning of the shortest camera (IBUVS-C) or tool "
            "(IBUVS-R) path, compared with classical IBUVS."
        ),
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    from uvs import bench, demo, render, run, sweep

    render.add_parser(subparsers)
    run.add_parser(subparsers)
    demo.add_parser(subparsers)
    sweep.add_parser(subparsers)
    bench.add_parser(subparsers)
    return parser


def _terminate(signum, frame) -> None:
    # A polite kill (SIGTERM: a batch system, `kill`) ends a run like Ctrl-C: what ran is written.
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as err:
        # Config and input errors name the bad field or file; show them without a traceback.
        print(f"uvs {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"uvs {args.command}: interrupted (Ctrl-C or SIGTERM)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
