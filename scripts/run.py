"""``uvs run``: one servo task with the rendered camera, measured."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from uvs.diagrams.runner import RunResult, run_servo_task
from uvs.diagrams.scenario import Scenario, load_scenario
from uvs.systems.supervision import METHODS


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run one servo task (a scenario and a method) and measure it",
        description=(
            "Runs one uncalibrated servo task in the Drake simulation with the rendered "
            "eye-in-hand camera: teach (the desired image) -> probe (initial image Jacobian) "
            "-> calibrate (two pure tool rotations: ibuvs-r's hand-eye term, samples for ibuvs-c's camera model) -> plan -> track -> settle. "
            "Methods: ibuvs (classical regulation, the baseline), ibuvs-c (shortest camera "
            "path, eq. 12), ibuvs-r (shortest tool path, eq. 20). Prints progress; writes a "
            "JSON report (--json) and, with --out, PNG figures, the time series (log.npz) and "
            "a Meshcat replay (replay.html). A failed run still writes everything and says why "
            "it stopped."
        ),
    )
    parser.add_argument("--scenario", required=True, help="built-in name (case1, case2 on the 6-DOF arm; case1_iiwa7, case2_iiwa7 on the 7-DOF arm) or a YAML file")
    parser.add_argument("--method", required=True, choices=METHODS)
    parser.add_argument("--json", type=Path, help="write the report here (default: <out>/report.json with --out)")
    parser.add_argument("--out", type=Path, help="folder for figures, time series and the Meshcat replay")
    parser.add_argument("--no-replay", action="store_true", help="skip the Meshcat replay (faster, no web server)")
    parser.add_argument(
        "--camera", choices=("rendered", "ideal"), default="rendered",
        help="rendered: RenderEngineVtk image + feature detector (the product, default); ideal: exact "
             "projections plus the scenario's noise, a labelled stand-in for quick studies (~10x faster)",
    )
    parser.add_argument(
        "--arm", choices=("dynamic", "kinematic"), default="dynamic",
        help="dynamic: MultibodyPlant + inverse-dynamics control (the product, default); kinematic: the "
             "integrated command is the joint state, a labelled stand-in for fast studies (needs --camera "
             "ideal; no Meshcat replay). --camera ideal --arm kinematic is the fast mode of 'uvs sweep'",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def save_run(result: RunResult, scenario: Scenario, out: Path | None, json_path: Path | None, meshcat=None) -> None:
    """Writes the report, figures, time series and replay of a finished run."""
    from uvs.figures import write_run_figures

    report = dict(result.report)
    report["scenario_config"] = scenario.to_mapping()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        try:
            report["figures"] = [str(p) for p in write_run_figures(result, scenario, out)]
        except Exception as exc:  # noqa: BLE001 - figures must not cost the report
            report["figures_error"] = f"{type(exc).__name__}: {exc}"
        log = result.log
        np.savez_compressed(
            out / "log.npz", t=log.t, q=log.q, v=log.v, features=log.features, feature_valid=log.feature_valid,
            reference=log.reference, phase=log.phase, error_rms_px=log.error_rms_px, command=log.command,
            p_WF=np.array([X.translation() for X in log.X_WF]), p_WC=np.array([X.translation() for X in log.X_WC]),
        )
        if meshcat is not None:
            (out / "replay.html").write_text(meshcat.StaticHtml())
            report["replay"] = str(out / "replay.html")
        json_path = json_path or out / "report.json"
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2))


def summary_line(report: dict) -> str:
    def f(key: str, scale: float = 1.0, fmt: str = ".3f") -> str:
        v = report.get(key)
        return "n/a" if v is None else format(v * scale, fmt)

    state = "converged" if report["converged"] else ("FAILED: " + report["failure"] if report["failure"] else
                                                     "not converged: " + report.get("note", ""))
    return (
        f"{report['scenario']} {report['method']}: {state}\n"
        f"  tool   path {f('ee_path_length_m')} m (straight {f('straight_line_m')} m, ratio {f('ee_path_ratio')}), "
        f"rotation {f('ee_rotation_traveled_deg', fmt='.2f')} deg (geodesic {f('geodesic_deg', fmt='.2f')}, "
        f"ratio {f('ee_rotation_ratio')})\n"
        f"  camera path {f('camera_path_length_m')} m (straight {f('camera_straight_line_m')} m, ratio "
        f"{f('camera_path_ratio')}), rotation {f('camera_rotation_traveled_deg', fmt='.2f')} deg (geodesic "
        f"{f('camera_geodesic_deg', fmt='.2f')}, ratio {f('camera_rotation_ratio')})\n"
        f"  final error {f('final_translation_error_m', 1000, '.3f')} mm, {f('final_rotation_error_deg', fmt='.4f')} deg; "
        f"{f('sim_time_s', fmt='.1f')} s simulated in {f('wall_time_s', fmt='.1f')} s"
    )


def check_outputs(out: Path | None, json_path: Path | None) -> None:
    """Fails fast, before any simulation, on an --out or --json the run could not write."""
    from uvs.diagrams.config_io import ConfigError, writable_folder

    if out is not None:
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out}: exists and is not a folder")
        writable_folder(out, "--out")
    if json_path is not None:
        if json_path.is_dir():
            raise ConfigError(f"--json {json_path}: is a folder, expected a file name")
        writable_folder(json_path.parent, "--json")


def run(args: argparse.Namespace) -> int:
    if args.arm == "kinematic" and args.camera != "ideal":
        raise ValueError("--arm kinematic renders nothing: use it with --camera ideal")
    check_outputs(args.out, args.json)
    scenario = load_scenario(args.scenario)
    meshcat = None
    if args.out is not None and not args.no_replay and args.arm == "dynamic":
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
    progress = None if args.quiet else (lambda line: print(line, flush=True))
    result = run_servo_task(scenario, args.method, meshcat=meshcat, progress=progress, camera=args.camera,
                            arm=args.arm)
    save_run(result, scenario, args.out, args.json, meshcat)
    print(summary_line(result.report))
    if result.report.get("interrupted"):
        print("uvs run: interrupted (Ctrl-C); what it measured is written", file=sys.stderr)
        return 130
    return 0 if result.report["converged"] else 1
