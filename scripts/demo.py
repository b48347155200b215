"""``uvs demo``: the main job."""

from __future__ import annotations

import argparse
from pathlib import Path

from uvs import render


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the main job: the paper's Case I and Case II",
        description="Renders the start and desired views of the paper's Case I and Case II with the detected features.",
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return render.run(argparse.Namespace(scenario=["case1", "case2"], out=args.out))
