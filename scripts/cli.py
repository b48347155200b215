"""The ``uvs`` console command."""

from __future__ import annotations

import argparse
import sys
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
    parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
