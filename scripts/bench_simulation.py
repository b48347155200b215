"""Benchmark of the simulated eye-in-hand camera: render, detector, real-time factors.

Measured in one run (``python -m uvs.bench_simulation --help``):

* render time per frame (median) for each supersampling factor at the scenario's
  resolution, split into the VTK render and the pixel-area binning;
* detector time per frame (median);
* the real-time factor (simulated s / wall s) of (a) the bare plant + its
  inverse-dynamics controller ("IDC") loop with no camera evaluated and (b) the plant +
  camera loop rendering and detecting at 20 Hz, both over a few simulated seconds
  with the arm moving under a constant small joint-velocity command.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem

from uvs.diagrams.scenario import Scenario, load_scenario
from uvs.diagrams.simulation import ArmCameraSimulation, build_simulation
from uvs.systems.feature_detector import FeatureDetector, FeatureExtractor


def _with_supersampling(scenario: Scenario, factor: int) -> Scenario:
    return scenario.with_changes(camera=dataclasses.replace(scenario.camera, supersampling=factor))


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def bench_render(scenario: Scenario, factor: int, frames: int, warmup: int = 3) -> dict:
    """Median render / binning / total time per frame, and the detector's, at one supersampling."""
    sim = build_simulation(_with_supersampling(scenario, factor))
    context = sim.diagram.CreateDefaultContext()
    sensor_context = sim.sensor.GetMyContextFromRoot(context)
    image_port = sim.diagram.GetOutputPort("color_image")
    extractor = FeatureExtractor(sim.target.appearance(), (scenario.camera.width, scenario.camera.height))
    q_desired = sim.desired_positions()
    render, total, detect, valid = [], [], [], []
    for k in range(warmup + frames):
        # A tiny different pose each frame, so no cached image is reused.
        sim.set_arm_positions(context, q_desired + 2e-3 * np.sin(k + np.arange(len(q_desired))))
        t0 = time.perf_counter()
        sim.sensor.color_image_output_port().Eval(sensor_context)
        t1 = time.perf_counter()
        image = np.asarray(image_port.Eval(context).data)
        t2 = time.perf_counter()
        features = extractor.detect(image)
        t3 = time.perf_counter()
        if k >= warmup:
            render.append(t1 - t0)
            total.append(t2 - t0)
            detect.append(t3 - t2)
            valid.append(int(features.point_valid.sum() + features.segment_valid.sum()))
    return {
        "supersampling": factor,
        "render_ms": _median_ms(render),
        "binning_ms": _median_ms(total) - _median_ms(render),
        "total_ms": _median_ms(total),
        "detect_ms": _median_ms(detect),
        "frames": frames,
        "valid_features_min": min(valid),
        "features": extractor.num_points + extractor.num_segments,
    }


class _FrameSampler(LeafSystem):
    """Evaluates the detected features at a fixed rate (what a servo would do)."""

    def __init__(self, model_value, period_s: float) -> None:
        super().__init__()
        self.frames = 0
        self.DeclareAbstractInputPort("features", model_value)
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._sample)

    def _sample(self, context: Context) -> None:
        self.get_input_port(0).Eval(context)
        self.frames += 1


def _run(diagram, sim: ArmCameraSimulation, command: np.ndarray, seconds: float, command_port) -> float:
    """Wall time of simulating ``seconds`` from rest at the desired pose under ``command``."""
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    sim.set_arm_positions(context, sim.desired_positions())  # finds its subsystems from any root
    command_port.FixValue(context, command)
    simulator.Initialize()
    t0 = time.perf_counter()
    simulator.AdvanceTo(seconds)
    return time.perf_counter() - t0


def bench_bare_loop(scenario: Scenario, command: np.ndarray, seconds: float) -> dict:
    """(a): the plant + controller loop, the camera never evaluated."""
    sim = build_simulation(scenario)
    wall = _run(sim.diagram, sim, command, seconds, sim.diagram.GetInputPort("joint_velocity_command"))
    return {"loop": "bare plant + IDC", "supersampling": None, "wall_s": wall, "rtf": seconds / wall, "frames": 0}


def bench_camera_loop(scenario: Scenario, command: np.ndarray, seconds: float, rate_hz: float) -> dict:
    """(b): the same loop with the camera rendered and the features detected at ``rate_hz``."""
    sim = build_simulation(scenario)
    builder = DiagramBuilder()
    world = builder.AddSystem(sim.diagram)
    size = (scenario.camera.width, scenario.camera.height)
    detector = builder.AddSystem(FeatureDetector(sim.target.appearance(), size))
    builder.Connect(world.GetOutputPort("color_image"), detector.get_input_port(0))
    sampler = builder.AddSystem(_FrameSampler(detector.get_output_port(0).Allocate(), 1.0 / rate_hz))
    builder.Connect(detector.get_output_port(0), sampler.get_input_port(0))
    builder.ExportInput(world.GetInputPort("joint_velocity_command"), "joint_velocity_command")
    diagram = builder.Build()
    wall = _run(diagram, sim, command, seconds, diagram.GetInputPort("joint_velocity_command"))
    return {
        "loop": f"plant + camera @ {rate_hz:g} Hz",
        "supersampling": scenario.camera.supersampling,
        "wall_s": wall,
        "rtf": seconds / wall,
        "frames": sampler.frames,
    }


def bench_full_loop(scenario: Scenario, method: str, seconds: float) -> dict:
    """(c): the whole servo Diagram (camera, detector, estimators, supervisor) on a task."""
    from uvs.diagrams.servo_diagram import build_servo_loop

    loop = build_servo_loop(scenario, method)
    simulator = Simulator(loop.diagram)
    context = simulator.get_mutable_context()
    loop.simulation.set_arm_positions(context, loop.simulation.start_positions())
    simulator.Initialize()
    t0 = time.perf_counter()
    simulator.AdvanceTo(seconds)
    wall = time.perf_counter() - t0
    phase = loop.supervisor.get_status(loop.supervisor.GetMyContextFromRoot(context)).phase
    return {
        "loop": f"full servo loop ({method})",
        "supersampling": scenario.camera.supersampling,
        "wall_s": wall,
        "rtf": seconds / wall,
        "frames": int(round(seconds * scenario.servo.rate_hz)),
        "phase_at_end": phase,
    }


class SystemSampler:
    """Samples the main thread's stack every ``interval_s`` and counts, per servo
    system, the samples whose innermost system frame is one of that system's
    methods (the cost of a system, exclusive of the systems it evaluates).

    A statistical profiler (like py-spy, in process): Drake's C++ between the
    Python callbacks counts as "simulator (C++), loggers, other".
    """

    def __init__(self, systems: dict, interval_s: float = 0.0005) -> None:
        self._by_id: dict[int, str] = {}
        self.label(systems)
        self.interval_s = interval_s
        self.counts: dict[str, int] = {}
        self.samples = 0
        self._stop = threading.Event()
        self._main = threading.main_thread().ident

    def label(self, systems: dict) -> None:
        """Counts the samples inside these {name: system} under their names."""
        self._by_id.update({id(system): name for name, system in systems.items()})

    def _who(self, frame) -> str:
        while frame is not None:
            owner = frame.f_locals.get("self") if frame.f_code.co_argcount else None
            if owner is not None and id(owner) in self._by_id:
                return self._by_id[id(owner)]
            frame = frame.f_back
        return "simulator (C++), loggers, other"

    def _loop(self) -> None:
        while not self._stop.is_set():
            frame = sys._current_frames().get(self._main)
            if frame is not None:
                who = self._who(frame)
                self.counts[who] = self.counts.get(who, 0) + 1
                self.samples += 1
            time.sleep(self.interval_s)

    def __enter__(self) -> "SystemSampler":
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(self.interval_s)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        sys.setswitchinterval(self._switch)

    def shares(self) -> dict[str, float]:
        return {k: v / max(self.samples, 1) for k, v in sorted(self.counts.items(), key=lambda kv: -kv[1])}


def _world_ticks(scenario: Scenario, num_ticks: int) -> list[float]:
    """Wall time per control tick of the fast-mode world alone (kinematic station, ideal
    camera evaluated every tick) under a constant command: what the servo does not cost."""
    from uvs.diagrams.servo_diagram import ideal_camera_for

    world = build_simulation(scenario, arm="kinematic", control_period_s=scenario.servo.period_s)
    builder = DiagramBuilder()
    sim = builder.AddSystem(world.diagram)
    camera = builder.AddSystem(ideal_camera_for(scenario, world))
    builder.Connect(sim.GetOutputPort("X_WC"), camera.GetInputPort("X_WC"))
    period = scenario.servo.period_s
    sampler = builder.AddSystem(_FrameSampler(camera.GetOutputPort("features").Allocate(), period))
    builder.Connect(camera.GetOutputPort("features"), sampler.get_input_port(0))
    builder.ExportInput(sim.GetInputPort("joint_velocity_command"), "joint_velocity_command")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    world.set_arm_positions(context, world.start_positions())
    diagram.GetInputPort("joint_velocity_command").FixValue(context, np.full(world.num_joints, 0.01))
    simulator.Initialize()
    ticks = []
    for k in range(1, num_ticks + 1):
        t0 = time.perf_counter()
        simulator.AdvanceTo(k * period)
        ticks.append(time.perf_counter() - t0)
    return ticks


def bench_servo_ticks(scenario: Scenario, method: str, seconds: float | None) -> dict:
    """The servo systems' own cost per control tick, in fast mode (ideal camera,
    kinematic arm: the world around the servo costs little).

    Each tick's wall time is measured (the Simulator advanced tick by tick); the
    world's own median cost per tick (the same station and ideal camera under a
    constant command, :func:`_world_ticks`) is subtracted from each tick. The split
    of the servo's cost over its systems comes from :class:`SystemSampler`.
    """
    from uvs.diagrams.servo_diagram import build_servo_loop

    def run_task(sampler: SystemSampler | None):
        loop = build_servo_loop(scenario, method, camera="ideal", arm="kinematic")
        period = loop.config.period_s
        simulator = Simulator(loop.diagram)
        context = simulator.get_mutable_context()
        loop.simulation.set_arm_positions(context, loop.simulation.start_positions())
        simulator.Initialize()
        supervisor_context = loop.supervisor.GetMyContextFromRoot(context)
        status = loop.supervisor.get_status(supervisor_context)
        systems = {s.get_name(): s for s in loop.servo.GetSystems()}
        if sampler is not None:
            sampler.label(systems)
            sampler.label({f"(world) {s.get_name()}": s for s in loop.simulation.diagram.GetSystems()})
            sampler.label({f"(loop) {s.get_name()}": s for s in loop.diagram.GetSystems() if s is not loop.servo
                           and s is not loop.simulation.diagram})
            if loop.camera is not None:
                sampler.label({f"(world) {loop.camera.get_name()}": loop.camera})
        ticks: list[float] = []
        limit = seconds if seconds is not None else loop.config.supervisor.time_limit_s
        k = 0
        while not status.stopped and k * period < limit:
            k += 1
            t0 = time.perf_counter()
            simulator.AdvanceTo(k * period)
            ticks.append(time.perf_counter() - t0)
            status = loop.supervisor.get_status(supervisor_context)
        return ticks, status, systems

    # Timed without the sampler (its GIL switching slows every tick), split with it.
    ticks, status, systems = run_task(None)
    with SystemSampler({}) as sampler:
        sampled_ticks, _, _ = run_task(sampler)
    world_ms = 1000.0 * statistics.median(_world_ticks(scenario, min(len(ticks), 200)))
    shares = sampler.shares()
    servo_share = sum(v for k, v in shares.items() if k in systems)
    sampled_ms = 1000.0 * statistics.fmean(sampled_ticks)
    servo_ms = [max(1000.0 * t - world_ms, 0.0) for t in ticks]
    return {
        "method": method,
        "ticks": len(ticks),
        "phase_at_end": status.phase,
        "tick_ms_median": 1000.0 * statistics.median(ticks),
        "world_ms_median": world_ms,
        "servo_ms_median": statistics.median(servo_ms),
        "servo_ms_p95": float(np.quantile(servo_ms, 0.95)),
        "servo_ms_max": max(servo_ms),
        # The servo systems' shares of the sampled run, scaled to the unsampled run's mean servo cost.
        "per_system_ms_mean": {name: share / max(servo_share, 1e-12) * statistics.fmean(servo_ms)
                               for name, share in shares.items() if name in systems},
        "sampled_tick_ms_mean": sampled_ms,
        "samples": sampler.samples,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m uvs.bench_simulation",
        description=(
            "Times the simulated eye-in-hand camera: render per frame for each supersampling, "
            "the feature detector, and the real-time factor of the bare plant loop and of the "
            "plant + camera loop (rendering and detecting at --rate-hz), in one run."
        ),
    )
    parser.add_argument("--scenario", default="case1", help="built-in name or YAML file (default: case1)")
    parser.add_argument("--frames", type=int, default=60, help="frames timed per supersampling (default: 60)")
    parser.add_argument("--supersampling", type=int, nargs="+", default=[1, 2, 3],
                        help="supersampling factors to time (default: 1 2 3)")
    parser.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per loop (default: 3)")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="camera + detector rate (default: 20)")
    parser.add_argument("--command", type=float, default=0.02,
                        help="constant joint speed commanded on every joint, rad/s (default: 0.02)")
    parser.add_argument("--full-loop", metavar="METHOD", default="ibuvs-c",
                        help="also time the whole servo loop of this method on the scenario from its start pose "
                             "(ibuvs, ibuvs-c, ibuvs-r; 'none' to skip; default ibuvs-c)")
    parser.add_argument("--servo-ticks", metavar="METHOD", default="ibuvs-r",
                        help="also time the servo systems' own cost per control tick over a whole task in fast "
                             "mode (ideal camera, kinematic arm), per system ('none' to skip; default ibuvs-r)")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.frames < 1 or args.seconds <= 0 or args.rate_hz <= 0:
        print("bench_simulation: --frames, --seconds and --rate-hz must be positive", file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    cam = scenario.camera
    command = np.full(scenario.robot.kinematics().num_joints, args.command)

    renders = [bench_render(scenario, s, args.frames) for s in args.supersampling]
    loops = [bench_bare_loop(scenario, command, args.seconds)]
    camera_factors = sorted({1, cam.supersampling} & set(args.supersampling)) or [cam.supersampling]
    for s in camera_factors:
        loops.append(bench_camera_loop(_with_supersampling(scenario, s), command, args.seconds, args.rate_hz))
    if args.full_loop != "none":
        loops.append(bench_full_loop(scenario, args.full_loop, args.seconds))

    base = renders[0]["total_ms"]
    print(f"uvs simulation benchmark: scenario {scenario.name!r}, {cam.width}x{cam.height}, "
          f"f = {cam.focal_px[0]:g} px (default supersampling {cam.supersampling})")
    print(f"\nper frame, median of {args.frames} frames (ms):")
    print(f"  {'supersampling':>13} {'render':>8} {'binning':>8} {'total':>8} {'detect':>8} {'total/first':>12} "
          f"{'features':>9}")
    for r in renders:
        print(f"  {r['supersampling']:>13} {r['render_ms']:8.1f} {r['binning_ms']:8.1f} {r['total_ms']:8.1f} "
              f"{r['detect_ms']:8.1f} {r['total_ms'] / base:12.2f} {r['valid_features_min']:>4}/{r['features']}")
    bare = loops[0]["rtf"]
    print(f"\nreal-time factor over {args.seconds:g} simulated s, every joint at {args.command:g} rad/s "
          f"(RTF = simulated / wall; > 1 is faster than real time):")
    print(f"  {'loop':>28} {'supersampling':>13} {'frames':>7} {'wall s':>8} {'RTF':>8} {'RTF/bare':>9}")
    for loop in loops:
        s = "-" if loop["supersampling"] is None else str(loop["supersampling"])
        print(f"  {loop['loop']:>28} {s:>13} {loop['frames']:>7} {loop['wall_s']:8.2f} {loop['rtf']:8.2f} "
              f"{loop['rtf'] / bare:9.3f}")
    frame_cost = {r["supersampling"]: (r["total_ms"] + r["detect_ms"]) / 1000.0 for r in renders}
    for loop in loops[1:]:
        s = loop["supersampling"]
        if s in frame_cost:
            predicted = 1.0 / (1.0 / bare + args.rate_hz * frame_cost[s])
            print(f"  (supersampling {s}: predicted from the per-frame medians, RTF {predicted:.2f})")
    ticks = None
    if args.servo_ticks != "none":
        ticks = bench_servo_ticks(scenario, args.servo_ticks, None)
        print(f"\nservo systems' own cost per control tick ({ticks['method']}, whole task in fast mode: "
              f"{ticks['ticks']} ticks, ended in {ticks['phase_at_end']}):")
        print(f"  tick median {ticks['tick_ms_median']:.2f} ms = servo median {ticks['servo_ms_median']:.2f} ms "
              f"(p95 {ticks['servo_ms_p95']:.2f}, max {ticks['servo_ms_max']:.1f}) + world {ticks['world_ms_median']:.2f} ms")
        print(f"  {'servo system':>44} {'ms per tick (mean)':>19}")
        for name, ms in ticks["per_system_ms_mean"].items():
            print(f"  {name:>44} {ms:19.3f}")
        print(f"  ({ticks['samples']} stack samples)")
    if args.json:
        args.json.write_text(json.dumps({"scenario": scenario.name, "render": renders, "loops": loops,
                                         "servo_ticks": ticks}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
