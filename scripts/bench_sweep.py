"""Benchmark of ``uvs sweep``'s fast mode: runs per minute with 1 and N workers.

Measured in one run (``uvs bench sweep --help``): the same study of Case-I-like
IBUVS-R tasks (case1 with the focal length drawn within +-3 px, so no two runs are
the same) through a LocalCluster of 1 worker, then of ``--workers`` workers;
runs/min counted from the first finished run to the last (the steady rate) and
from the sweep's start (cluster start-up and worker imports included), and the
speed-up between the two.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path


def _study(samples: int, seed: int):
    from uvs.diagrams.sweep_spec import spec_from_mapping

    return spec_from_mapping({
        "name": "bench", "methods": ["ibuvs-r"], "base": "case1", "samples": samples, "seed": seed,
        "vary": {"camera": {"focal_px": {"uniform": [277.0, 283.0]}}},
    })


def bench_workers(workers: int, samples: int, seed: int) -> dict:
    from uvs.diagrams.sweep import run_sweep

    finished: list[float] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        outcome = run_sweep(_study(samples, seed), Path(tmp) / "out", workers=workers,
                            on_row=lambda row, done, total: finished.append(time.perf_counter()))
    total_s = time.perf_counter() - t0
    rows = outcome.rows
    steady = (len(finished) - 1) / (finished[-1] - finished[0]) * 60.0 if len(finished) > 1 else float("nan")
    return {
        "workers": workers,
        "runs": len(rows),
        "converged": sum(r.get("status") == "converged" for r in rows),
        "steady_runs_per_min": steady,
        "runs_per_min_with_startup": len(rows) / total_s * 60.0,
        "wall_s": total_s,
        "run_wall_s_median": statistics.median(float(r["wall_time_s"]) for r in rows if r.get("wall_time_s")),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uvs bench sweep",
        description=(
            "Runs per minute of 'uvs sweep' in fast mode (ideal camera, kinematic arm) on Case-I-like "
            "IBUVS-R tasks, with 1 worker and with --workers workers, measured side by side in one run, "
            "and the speed-up."
        ),
    )
    parser.add_argument("--runs", type=int, default=24, help="tasks per measurement (default: 24)")
    parser.add_argument("--workers", type=int, default=2, help="workers of the second measurement (default: 2)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the drawn focal lengths (default: 1)")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.runs < 2 or args.workers < 1:
        print("uvs bench sweep: --runs must be at least 2 and --workers at least 1", file=sys.stderr)
        return 2
    results = [bench_workers(1, args.runs, args.seed)]
    if args.workers != 1:
        results.append(bench_workers(args.workers, args.runs, args.seed))
    base = results[0]["steady_runs_per_min"]
    print(f"uvs sweep benchmark: {args.runs} Case-I-like IBUVS-R runs per measurement, fast mode "
          "(ideal camera, kinematic arm)")
    print(f"  {'workers':>7} {'converged':>9} {'runs/min':>9} {'with start-up':>14} {'wall s':>7} "
          f"{'run s (median)':>15} {'speed-up':>9}")
    for r in results:
        print(f"  {r['workers']:>7} {r['converged']:>5}/{r['runs']:<3} {r['steady_runs_per_min']:9.1f} "
              f"{r['runs_per_min_with_startup']:14.1f} {r['wall_s']:7.1f} {r['run_wall_s_median']:15.2f} "
              f"{r['steady_runs_per_min'] / base:9.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
