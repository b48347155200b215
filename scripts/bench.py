"""``uvs bench``: the benchmarks, from the console command.

The figures and ratios come from ``uvs.bench_geometry`` (time per call of the
planner's functions; ``--noise`` for plan error statistics) and
``uvs.bench_simulation`` (render and detect time per frame, real-time factors of
the bare plant, the plant + camera and the full servo loop, measured in one run,
and the servo's own cost per tick) and ``uvs.bench_sweep`` (runs/min of a sweep
with 1 and N workers).
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="benchmarks: planner timings and noise statistics, simulation real-time factors",
        description=(
            "Runs one benchmark and prints its figures and ratios measured side by side in one run. "
            "'geometry': time per call of each planner function and of one TrajectoryGenerator "
            "output evaluation (add --noise for the plan error statistics at 0.5 px). 'simulation': "
            "render / detect time per frame and the real-time factor of the bare plant, the plant + "
            "camera loop and the full servo loop, and the servo systems' own cost per control tick, per "
            "system. 'sweep': runs/min of 'uvs sweep' in fast mode with 1 and 2 workers, and the speed-up. "
            "Options after the name go to the benchmark; "
            "'uvs bench NAME --help' lists them."
        ),
    )
    parser.add_argument("name", choices=("geometry", "simulation", "sweep"), help="which benchmark")
    parser.add_argument("options", nargs=argparse.REMAINDER, help="the benchmark's own options")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.name == "geometry":
        from uvs import bench_geometry as bench
    elif args.name == "sweep":
        from uvs import bench_sweep as bench
    else:
        from uvs import bench_simulation as bench
    return int(bench.main(args.options) or 0)
