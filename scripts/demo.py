"""``uvs demo``: the main job: the paper's Case I and Case II with all three methods."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from uvs.systems.supervision import METHODS

SCENARIOS = ("case1", "case2")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the main job: Case I and Case II with ibuvs, ibuvs-c and ibuvs-r, compared",
        description=(
            "Runs the paper's Case I and Case II on the 6-DOF UR10e-class arm with classical IBUVS, "
            "IBUVS-C (shortest camera path) and IBUVS-R (shortest tool path), all with the rendered "
            "camera, the six runs in parallel (the machinery of 'uvs sweep': a LocalCluster of --workers "
            "processes), and prints a comparison table like the paper's: distance and rotation "
            "traveled by the camera and the tool, against the straight line and the geodesic, whether "
            "it converged, and the final errors. Each run's report, figures and replay go to "
            "<out>/<scenario>_<method>/; the table to <out>/summary.md and <out>/summary.json; the "
            "sweep's own files to <out>/sweep/. Add the 7-DOF arm with --scenarios case1 case2 "
            "case1_iiwa7 case2_iiwa7."
        ),
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS),
                        help="scenarios to run (default: case1 case2; the 7-DOF arm: case1_iiwa7 case2_iiwa7)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS, help="methods to run (default: all)")
    parser.add_argument("--no-replay", action="store_true", help="skip the Meshcat replays")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument("--workers", type=int, default=None, help="runs in parallel (default: the cores)")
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


@dataclass(frozen=True)
class SaveDemoRun:
    """Saves a finished run's report, figures, time series and replay (in the worker)."""

    out: str
    replay: bool

    @property
    def wants_meshcat(self) -> bool:
        return self.replay

    def __call__(self, result, scenario, meshcat) -> dict:
        from uvs.run import save_run

        folder = Path(self.out) / f"{scenario.name}_{result.report['method']}"
        save_run(result, scenario, folder, None, meshcat)
        return {"run_folder": str(folder)}


def run(args: argparse.Namespace) -> int:
    from uvs.diagrams.sweep import run_sweep
    from uvs.diagrams.sweep_spec import spec_from_mapping
    from uvs.sweep import ProgressLine

    t0 = time.perf_counter()
    spec = spec_from_mapping({"name": "demo", "methods": list(args.methods), "scenarios": list(args.scenarios)})
    args.out.mkdir(parents=True, exist_ok=True)
    sweep_dir = args.out / "sweep"
    if sweep_dir.exists():
        shutil.rmtree(sweep_dir)  # the demo runs the whole job again
    for name in args.scenarios:
        for method in args.methods:
            (args.out / f"{name}_{method}" / "report.json").unlink(missing_ok=True)
    arm = "kinematic" if args.camera == "ideal" else "dynamic"
    runs = len(args.scenarios) * len(args.methods)
    print(f"uvs demo: {runs} runs ({', '.join(args.scenarios)} x {', '.join(args.methods)}), camera {args.camera}, "
          f"in parallel", flush=True)
    outcome = run_sweep(
        spec, sweep_dir, workers=args.workers, camera=args.camera, arm=arm,
        on_row=None if args.quiet else ProgressLine(every_s=10.0),
        after_run=SaveDemoRun(str(args.out), replay=not args.no_replay),
    )
    reports = []
    for name in args.scenarios:
        for method in args.methods:
            row = next((r for r in outcome.rows if r["method"] == method and r.get("vary.file") == name), None)
            report_path = args.out / f"{name}_{method}" / "report.json"
            if row is not None and row.get("status") != "refused" and report_path.exists():
                reports.append(json.loads(report_path.read_text()))
            else:
                reason = (row or {}).get("failure") or outcome.interrupted
                reports.append({"scenario": name, "method": method, "converged": False,
                                "failure": f"no report: {reason or 'not run'}"})
    (args.out / "summary.json").write_text(json.dumps(reports, indent=2))
    table = comparison_table(reports)
    (args.out / "summary.md").write_text(table)
    print()
    print(table)
    print(f"reports and figures in {args.out}/ ({time.perf_counter() - t0:.0f} s)")
    if outcome.interrupted:
        print(f"uvs demo: {outcome.interrupted}; the finished runs are kept in {args.out}/")
        return 130
    return 0
