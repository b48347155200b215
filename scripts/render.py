"""``uvs render``: the desired and start views of a scenario, with the detected features."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from uvs.diagrams.scenario import load_scenario
from uvs.diagrams.simulation import build_simulation
from uvs.diagrams.views import check_views, ground_truth_features
from uvs.drawing import annotate_features, write_png
from uvs.systems.feature_detector import FeatureExtractor


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "render",
        help="render the desired and start views of a scenario with the detected features",
        description=(
            "Places the arm at the scenario's desired (taught) and start poses by inverse "
            "kinematics, renders the eye-in-hand camera, detects the target's marks and "
            "writes <out>/<scenario>_<view>.png (features drawn and labelled) and "
            "<out>/<scenario>_views.json (pixel features, validity, error against the true "
            "projection, bounding box, render time)."
        ),
    )
    parser.add_argument("--scenario", required=True, action="append",
                        help="built-in name (case1, case2, case1_iiwa7, case2_iiwa7) or YAML file; repeat for several")
    parser.add_argument("--out", required=True, type=Path, help="output folder (created if missing)")
    parser.set_defaults(func=run)


def _px(value, fmt: str = ".3f", unit: str = " px") -> str:
    """A pixel figure, or 'n/a' where there is none (no valid point in the view)."""
    return "n/a" if value is None or value != value else f"{value:{fmt}}{unit}"


def render_views(scenario_name: str, out: Path) -> dict:
    """Renders and annotates the desired and start views of one scenario; returns the report."""
    scenario = load_scenario(scenario_name)
    sim = build_simulation(scenario)
    context = sim.diagram.CreateDefaultContext()
    size = (scenario.camera.width, scenario.camera.height)
    extractor = FeatureExtractor(sim.target.appearance(), size)
    reports = {r.name: r for r in check_views(scenario, sim.target)}
    result: dict = {"scenario": scenario.name, "views": {}}
    for view, q in (("desired", sim.desired_positions()), ("start", sim.start_positions())):
        sim.set_arm_positions(context, q)
        t0 = time.perf_counter()
        image = np.asarray(sim.diagram.GetOutputPort("color_image").Eval(context).data)
        render_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        features = extractor.detect(image)
        detect_s = time.perf_counter() - t0
        truth = ground_truth_features(
            scenario.camera.intrinsics(), sim.diagram.GetOutputPort("X_WC").Eval(context), scenario.X_WT(),
            sim.target, size,
        )
        err = np.linalg.norm(features.points - truth.points, axis=1)[features.point_valid]
        png = out / f"{scenario.name}_{view}.png"
        write_png(png, annotate_features(image, features, title=f"{scenario.name}: {view} view"))
        result["views"][view] = {
            "png": str(png),
            "joint_positions_deg": np.degrees(q).round(4).tolist(),
            "points_px": np.where(features.point_valid[:, None], features.points, None).tolist(),
            "point_valid": features.point_valid.tolist(),
            "segments_px": [s.tolist() if ok else None for s, ok in zip(features.segments, features.segment_valid)],
            "segment_valid": features.segment_valid.tolist(),
            "segment_direction": features.segment_direction.tolist(),
            "point_error_vs_truth_px": {
                "rms": float(np.sqrt(np.mean(err**2))) if err.size else None,
                "max": float(err.max()) if err.size else None,
            },
            "feature_bbox_px": list(reports[view].bbox_px),
            "border_margin_px": reports[view].margin_px,
            "render_ms": 1000 * render_s,
            "detect_ms": 1000 * detect_s,
        }
        print(
            f"{scenario.name:>8} {view:>7}: {int(features.point_valid.sum())}/{features.num_points} points, "
            f"{int(features.segment_valid.sum())}/{features.num_segments} edges, error vs truth "
            f"rms {_px(result['views'][view]['point_error_vs_truth_px']['rms'])}, bbox "
            f"[{', '.join(_px(b, '.0f', '') for b in reports[view].bbox_px)}] px -> {png}"
        )
    return result


def run(args: argparse.Namespace) -> int:
    from uvs.run import check_outputs

    check_outputs(args.out, None)
    for name in args.scenario:
        report = render_views(name, args.out)
        path = args.out / f"{report['scenario']}_views.json"
        path.write_text(json.dumps(report, indent=2))
    return 0
