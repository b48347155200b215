"""Time per call of the vision-geometry functions and systems (issue 3), and
optionally the plan error under pixel noise.

    python -m uvs.bench_geometry            # timings, median of repeats, us
    python -m uvs.bench_geometry --noise    # plan error statistics, both frames
    python -m uvs.bench_geometry --memory   # peak memory against the point count

The timings use one fixed synthetic view pair (8 plane marks, 6 rig
directions with 4 edges each, a 100 deg rotation). The noise statistics come
from the ground-truth experiment of the test suite (tests/synthetic.py, so
they need the repository checkout).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from uvs.systems import vision_geometry as vg


def _rot(w: np.ndarray) -> np.ndarray:
    t = float(np.linalg.norm(w))
    k = w / t
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(t) * Kx + (1.0 - np.cos(t)) * (Kx @ Kx)


def _project(K: np.ndarray, R_CW: np.ndarray, p_CW: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    p_C = p_W @ R_CW.T + p_CW
    uvw = p_C @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def _fixture(seed: int = 0) -> dict:
    """One view pair and two calibration views of a fixed synthetic target."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 3.0, 320.0], [0.0, 590.0, 240.0], [0.0, 0.0, 1.0]])
    plane = np.c_[rng.uniform(-0.1, 0.1, (8, 2)), np.zeros(8)]
    dirs = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 0.6], [-0.7, 1, -1]], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    segs = []
    for v in dirs:
        for _ in range(4):
            c = rng.uniform([-0.12, -0.12, 0.0], [0.12, 0.12, 0.1])
            segs.append([c - 0.12 * v, c + 0.12 * v])
    segs = np.array(segs)
    # Cameras C1 (desired) and C0 (current) looking down at the target.
    R_C1W = np.diag([1.0, -1.0, -1.0])
    p_C1W = np.array([0.0, 0.0, 0.9])
    R_C0W = _rot(np.radians(100.0) * np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])) @ R_C1W
    p_C0W = np.array([0.05, -0.08, 1.0])

    def view(R_CW, p_CW):
        pts = _project(K, R_CW, p_CW, plane)
        ends = _project(K, R_CW, p_CW, segs.reshape(-1, 3)).reshape(-1, 2, 2)
        van = np.array([vg.vanishing_point(ends[4 * d : 4 * d + 4]) for d in range(6)])
        return pts, ends, van

    v0, v1 = view(R_C0W, p_C0W), view(R_C1W, p_C1W)
    calib = [view(_rot(np.radians(30.0) * a) @ R_C0W, p_C0W) for a in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))]
    return dict(v0=v0, v1=v1, calib=calib, dirs=dirs)


def _median_us(fn: Callable[[], object], repeats: int, number: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return 1e6 * float(np.median(times))


def timings(repeats: int = 7, number: int = 200) -> list[tuple[str, float]]:
    """(name, median us per call) of each public function and system output."""
    from pydrake.systems.analysis import Simulator

    from uvs.systems import HomographyEstimator, TrajectoryGenerator, estimate_homographies
    from uvs.systems.features import ImageFeatures

    f = _fixture()
    (p0, e0, van0), (p1, e1, van1) = f["v0"], f["v1"]
    H_raw = vg.estimate_homography(p1, p0)
    H_inf = vg.estimate_infinite_homography(van1, van0, image_points_from=e1.reshape(-1, 2), image_points_to=e0.reshape(-1, 2))
    H = vg.scale_homography(H_raw, H_inf, p1)
    rotations = [
        (vg.estimate_homography(p0, pr), vg.estimate_infinite_homography(van0, vr)) for pr, _, vr in f["calib"]
    ]
    x = vg.estimate_hand_eye_term(H, rotations, p1)
    s21 = np.linspace(0.0, 1.0, 21)
    plan_c = vg.make_trajectory_plan(H, H_inf, p1)
    plan_t = vg.make_trajectory_plan(H, H_inf, p1, x)
    seg_dir = np.repeat(np.arange(6), 4)

    def feats(p, e):
        return ImageFeatures(p, np.ones(8, bool), e, np.ones(24, bool), seg_dir)

    cur, des = feats(p0, e0), feats(p1, e1)
    rows: list[tuple[str, float]] = []

    def add(name: str, fn: Callable[[], object], n: int = number) -> None:
        rows.append((name, _median_us(fn, repeats, n)))

    add("estimate_homography (8 points)", lambda: vg.estimate_homography(p1, p0))
    add("vanishing_point (4 segments)", lambda: vg.vanishing_point(e0[:4]))
    add("estimate_infinite_homography (6 directions)", lambda: vg.estimate_infinite_homography(van1, van0))
    add("scale_homography (eigenvalue)", lambda: vg.scale_homography(H_raw, H_inf))
    add("scale_homography (+ rank-1 refinement)", lambda: vg.scale_homography(H_raw, H_inf, p1))
    add("infinite_homography_power (one s)", lambda: vg.infinite_homography_power(H_inf, 0.4))
    add("estimate_hand_eye_term (2 rotations, 8 points)", lambda: vg.estimate_hand_eye_term(H, rotations, p1))
    add("make_trajectory_plan (camera)", lambda: vg.make_trajectory_plan(H, H_inf, p1))
    add("plan_camera_trajectory (21 s, 8 points)", lambda: vg.plan_camera_trajectory(H, H_inf, p1, s21))
    add("plan_tool_trajectory (21 s, 8 points)", lambda: vg.plan_tool_trajectory(H, H_inf, p1, x, s21))
    add("ImageTrajectoryPlan.evaluate_at (one s, 8 points)", lambda: plan_t.evaluate_at(0.4), 2000)
    add("ImageTrajectoryPlan.evaluate_with_derivative_at", lambda: plan_t.evaluate_with_derivative_at(0.4), 2000)
    add("max_image_speed", lambda: vg.max_image_speed(plan_c), 20)
    add("estimate_homographies (estimator, pure)", lambda: estimate_homographies(cur, des), 50)

    est = HomographyEstimator()
    ec = est.CreateDefaultContext()
    est.GetInputPort("desired_features").FixValue(ec, des)
    port_H = est.GetOutputPort("homography")
    cur_port = est.GetInputPort("current_features")

    def eval_estimator() -> None:
        cur_port.FixValue(ec, cur)  # a new input value: the cache recomputes
        port_H.Eval(ec)

    add("HomographyEstimator homography output (new input)", eval_estimator, 50)

    gen = TrajectoryGenerator(8, "tool")
    sim = Simulator(gen)
    gc = sim.get_mutable_context()
    gen.GetInputPort("homography").FixValue(gc, H)
    gen.GetInputPort("infinite_homography").FixValue(gc, H_inf)
    gen.GetInputPort("desired_features").FixValue(gc, des)
    gen.GetInputPort("hand_eye_term").FixValue(gc, x)
    gen.GetInputPort("plan_request").FixValue(gc, [1.0])
    sim.Initialize()
    ref = gen.GetOutputPort("reference_features")
    vel = gen.GetOutputPort("reference_velocity")
    t = [0.1]

    def eval_reference() -> None:
        t[0] += 1e-6  # a new time: the output cache recomputes
        gc.SetTime(t[0])
        ref.Eval(gc)

    def eval_both() -> None:
        t[0] += 1e-6
        gc.SetTime(t[0])
        ref.Eval(gc)
        vel.Eval(gc)

    add("TrajectoryGenerator reference_features (8 features)", eval_reference, 2000)
    add("TrajectoryGenerator reference_features + velocity", eval_both, 2000)
    return rows


def _many_points(n: int, seed: int = 0) -> dict:
    """n plane marks seen from the fixture's two cameras, and n directions' vanishing points."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 3.0, 320.0], [0.0, 590.0, 240.0], [0.0, 0.0, 1.0]])
    R1 = np.diag([1.0, -1.0, -1.0])
    R0 = _rot(np.radians(60.0) * np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])) @ R1
    p1, p0 = np.array([0.0, 0.0, 0.9]), np.array([0.05, -0.08, 1.0])
    plane = np.c_[rng.uniform(-0.1, 0.1, (n, 2)), np.zeros(n)]
    dirs = rng.normal(size=(n, 3))
    van1, van0 = dirs @ (K @ R1).T, dirs @ (K @ R0).T
    return dict(p0=_project(K, R0, p0, plane), p1=_project(K, R1, p1, plane), van0=van0, van1=van1)


def memory(counts: Sequence[int] = (1000, 2000, 4000, 8000)) -> list[tuple[str, list[float]]]:
    """(name, peak MiB per count) of the geometry functions that take every point."""
    import tracemalloc

    rows: dict[str, list[float]] = {}
    for n in counts:
        f = _many_points(n)
        H = vg.estimate_homography(f["p1"], f["p0"])
        H_inf = vg.estimate_infinite_homography(f["van1"][:8], f["van0"][:8])
        plan = vg.make_trajectory_plan(H, H_inf, f["p1"])
        calls = {
            "fit_homography": lambda: vg.fit_homography(f["p1"], f["p0"]),
            "fit_infinite_homography": lambda: vg.fit_infinite_homography(f["van1"], f["van0"]),
            "make_trajectory_plan": lambda: vg.make_trajectory_plan(H, H_inf, f["p1"]),
            "plan_view_margin": lambda: vg.plan_view_margin(plan, (640, 480)),
            "ImageTrajectoryPlan.evaluate_at": lambda: plan.evaluate_at(0.4),
        }
        for name, fn in calls.items():
            tracemalloc.start()
            fn()
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            rows.setdefault(name, []).append(peak / 2**20)
    return list(rows.items())


def _load_synthetic():
    path = Path(__file__).resolve().parents[1] / "tests" / "synthetic.py"
    if not path.exists():
        raise SystemExit(f"--noise needs the repository checkout ({path} not found)")
    spec = importlib.util.spec_from_file_location("uvs_bench_synthetic", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


RIGS = {
    "default": None,  # the test suite's NOISE_SCENE: 6 directions x 4 edges of 0.2-0.3 m
    "short": dict(num_points=8, segments_per_direction=3, num_directions=6, edge_length=(0.08, 0.15)),
    "sparse": dict(num_points=8, segments_per_direction=2, num_directions=6, edge_length=(0.065, 0.065)),
}


def noise(trials: int, sigma: float, seed: int, rig: str, calibration_deg: float, max_angle_deg: float) -> dict:
    syn = _load_synthetic()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = syn.run_noise_trials(
            num_trials=trials,
            sigma=sigma,
            seed=seed,
            max_angle_deg=max_angle_deg,
            calibration_deg=calibration_deg,
            scene_kwargs=RIGS[rig],
        )
    out = r.summary()
    out["angle_median_deg"] = float(np.median(r.angles_deg))
    out["angle_max_deg"] = float(np.max(r.angles_deg))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m uvs.bench_geometry", description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7, help="timing repeats (the median is printed)")
    p.add_argument("--number", type=int, default=200, help="calls per repeat for the fast functions")
    p.add_argument("--noise", action="store_true", help="print plan error statistics under pixel noise instead")
    p.add_argument("--memory", action="store_true",
                   help="print the peak memory (tracemalloc) of the functions that take every point, for "
                        "1000-8000 points, and its growth (8x the points: 8x is linear, 64x quadratic)")
    p.add_argument("--trials", type=int, default=200, help="noise trials (>= 200 for the reported figures)")
    p.add_argument("--sigma", type=float, default=0.5, help="pixel noise standard deviation")
    p.add_argument("--seed", type=int, default=20240603)
    p.add_argument("--rig", choices=sorted(RIGS), default="default", help="edge rig of the synthetic target")
    p.add_argument("--calibration-deg", type=float, default=30.0, help="angle of each of the 2 calibration rotations")
    p.add_argument("--max-angle-deg", type=float, default=150.0, help="largest start/desired rotation")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.noise:
        t0 = time.perf_counter()
        out = noise(args.trials, args.sigma, args.seed, args.rig, args.calibration_deg, args.max_angle_deg)
        print(
            f"plan error under sigma = {args.sigma} px, {int(out['trials'])} trials, rig '{args.rig}', "
            f"2 calibration rotations of {args.calibration_deg:g} deg, rotations up to {args.max_angle_deg:g} deg "
            f"(median {out['angle_median_deg']:.0f}, max {out['angle_max_deg']:.0f}); max over s and points, px:"
        )
        for frame in ("camera", "tool"):
            print(
                f"  {frame:6s} (eq. {12 if frame == 'camera' else 20}): median {out[f'{frame}_median_px']:7.2f}   "
                f"p95 {out[f'{frame}_p95_px']:7.2f}   refused {int(out[f'{frame}_refused'])}"
            )
        print(f"  hand-eye term relative error: median {out['hand_eye_rel_median']:.3f}")
        print(f"({time.perf_counter() - t0:.1f} s)")
        return 0
    if args.memory:
        counts = (1000, 2000, 4000, 8000)
        rows = memory(counts)
        width = max(len(n) for n, _ in rows)
        print("peak memory per call (MiB) for " + ", ".join(f"{n}" for n in counts) + " points; growth 1000 -> 8000")
        for name, peaks in rows:
            print(f"  {name:{width}s}  " + "  ".join(f"{p:8.2f}" for p in peaks) + f"   x{peaks[-1] / peaks[0]:.1f}")
        return 0
    rows = timings(args.repeats, args.number)
    width = max(len(n) for n, _ in rows)
    print(f"median time per call over {args.repeats} repeats (us)")
    for name, us in rows:
        print(f"  {name:{width}s}  {us:9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
