"""``uvs demo``: the main job: the paper's Case I and Case II with all three methods."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from uvs.diagrams.runner import run_servo_task
from uvs.diagrams.scenario import load_scenario
from uvs.systems.supervision import METHODS

SCENARIOS = ("case1", "case2", "case1_iiwa7", "case2_iiwa7")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the main job: Case I and Case II on both arms with ibuvs, ibuvs-c and ibuvs-r, compared",
        description=(
            "Runs the paper's Case I and Case II, on the 6-DOF UR10e-class arm and on the 7-DOF "
            "iiwa-class arm (case1_iiwa7, case2_iiwa7), with classical IBUVS, IBUVS-C (shortest camera "
            "path) and IBUVS-R (shortest tool path), all with the rendered camera, and prints a "
            "comparison table like the paper's: distance and rotation traveled by the camera and "
            "the tool, against the straight line and the geodesic, whether it converged, and the "
            "final errors. Each run's report, figures and replay go to <out>/<scenario>_<method>/; "
            "the table to <out>/summary.md and <out>/summary.json."
        ),
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), help="scenarios to run (default: case1 case2 case1_iiwa7 case2_iiwa7)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS, help="methods to run (default: all)")
    parser.add_argument("--no-replay", action="store_true", help="skip the Meshcat replays")
    parser.add_argument("--quiet", action="store_true", help="no per-second progress lines")
    parser.add_argument("--camera", choices=("rendered", "ideal"), default="rendered",
                        help="rendered (the product, default) or ideal (exact projections, a quick stand-in)")
    parser.set_defaults(func=run)


def _fmt(value, spec: str = ".3f") -> str:
    return "—" if value is None else format(value, spec)


def comparison_table(reports: list[dict]) -> str:
    """A markdown table of the runs, one row per scenario and method."""
    head = (
        "| scenario | arm | method | converged | camera path m (straight) | camera rot deg (geodesic) | "
        "tool path m (straight) | tool rot deg (geodesic) | final error mm / deg | stop reason |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in reports:
        reason = r.get("failure") or r.get("note") or ""
        rows.append(
            f"| {r['scenario']} | {r.get('robot', '')} | {r['method']} | {'yes' if r['converged'] else 'no'} | "
            f"{_fmt(r.get('camera_path_length_m'))} ({_fmt(r.get('camera_straight_line_m'))}) | "
            f"{_fmt(r.get('camera_rotation_traveled_deg'), '.1f')} ({_fmt(r.get('camera_geodesic_deg'), '.1f')}) | "
            f"{_fmt(r.get('ee_path_length_m'))} ({_fmt(r.get('straight_line_m'))}) | "
            f"{_fmt(r.get('ee_rotation_traveled_deg'), '.1f')} ({_fmt(r.get('geodesic_deg'), '.1f')}) | "
            f"{_fmt(1000 * r['final_translation_error_m'] if r.get('final_translation_error_m') is not None else None, '.2f')}"
            f" / {_fmt(r.get('final_rotation_error_deg'), '.3f')} | {reason} |"
        )
    return head + "\n".join(rows) + "\n"


def run(args: argparse.Namespace) -> int:
    from uvs.run import save_run, summary_line

    args.out.mkdir(parents=True, exist_ok=True)
    reports = []
    t0 = time.perf_counter()
    for name in args.scenarios:
        scenario = load_scenario(name)
        for method in args.methods:
            out = args.out / f"{scenario.name}_{method}"
            meshcat = None
            if not args.no_replay:
                from pydrake.geometry import Meshcat

                meshcat = Meshcat()
            print(f"== {scenario.name} / {method} ({time.perf_counter() - t0:.0f} s so far)", flush=True)
            progress = None if args.quiet else (lambda line: print("   " + line, flush=True))
            result = run_servo_task(scenario, method, meshcat=meshcat, progress=progress, camera=args.camera)
            save_run(result, scenario, out, None, meshcat)
            print(summary_line(result.report), flush=True)
            reports.append(result.report)
            (args.out / "summary.json").write_text(json.dumps(reports, indent=2))
    table = comparison_table(reports)
    (args.out / "summary.md").write_text(table)
    print()
    print(table)
    print(f"reports and figures in {args.out}/ ({time.perf_counter() - t0:.0f} s)")
    return 0
