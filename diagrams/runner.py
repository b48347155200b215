"""Runs one servo task to its end and measures it (the engine of ``uvs run``)."""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import EventStatus

from uvs.diagrams.metrics import (
    PREPARATION_PHASES,
    REFINE_PHASES,
    frame_path_metrics,
    phase_mask,
    pose_errors,
    servo_segment,
)
from uvs.diagrams.scenario import Scenario
from uvs.systems.servo_config import ServoConfig
from uvs.diagrams.servo_diagram import ServoLoop, build_servo_loop


@dataclass(frozen=True)
class Tolerances:
    """When a run counts as converged (final pose errors, eq. 21 and 22)."""

    translation_m: float = 0.5e-3
    rotation_deg: float = 0.05


@dataclass
class RunLog:
    """Time series of one run, sampled at the control rate."""

    t: np.ndarray
    q: np.ndarray  # (T, n)
    v: np.ndarray  # (T, n)
    features: np.ndarray  # (T, N, 2), NaN where invalid
    feature_valid: np.ndarray  # (T, N)
    reference: np.ndarray  # (T, N, 2)
    phase: np.ndarray  # (T,)
    error_rms_px: np.ndarray  # (T,)
    command: np.ndarray  # (T, n)
    X_WF: list[RigidTransform] = field(default_factory=list)
    X_WC: list[RigidTransform] = field(default_factory=list)


@dataclass
class RunResult:
    """What a run measured, the JSON report and the logs behind it."""

    report: dict
    log: RunLog
    loop: ServoLoop
    context: object = None  # the root context at the end of the run

    def final_command(self) -> np.ndarray:
        """The joint-velocity command the controller gives in the final state."""
        controller_context = self.loop.controller.GetMyContextFromRoot(self.context)
        return np.asarray(self.loop.controller.GetOutputPort("joint_velocity_command").Eval(controller_context))


def _read_log(loop: ServoLoop, context) -> RunLog:
    logs = {name: logger.FindLog(context) for name, logger in loop.loggers.items()}
    n = loop.simulation.num_joints
    N = loop.taught_servo_features.num_points
    t = logs["joint_state"].sample_times()
    T = len(t)

    def data(name: str, rows: int) -> np.ndarray:
        d = logs[name].data().T
        return d[:T] if len(d) >= T else np.vstack([d, np.full((T - len(d), rows), np.nan)])

    js = data("joint_state", 2 * n)
    feats = data("features", 3 * N)
    sim = loop.simulation
    plant_context = sim.plant.CreateDefaultContext()
    X_WF, X_WC = [], []
    for q in js[:, :n]:
        sim.plant.SetPositions(plant_context, sim.arm, q)
        X_WF.append(sim.tool_frame.CalcPoseInWorld(plant_context))
        X_WC.append(sim.camera_frame.CalcPoseInWorld(plant_context))
    return RunLog(
        t=t,
        q=js[:, :n],
        v=js[:, n:],
        features=feats[:, : 2 * N].reshape(T, N, 2),
        feature_valid=feats[:, 2 * N :] > 0.5,
        reference=data("reference", 2 * N).reshape(T, N, 2),
        phase=data("phase", 1)[:, 0],
        error_rms_px=data("error_rms_px", 1)[:, 0],
        command=data("command", n),
        X_WF=X_WF,
        X_WC=X_WC,
    )


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def measure(loop: ServoLoop, log: RunLog, scenario: Scenario, tolerances: Tolerances) -> dict:
    """The run's metrics (path lengths and ratios, final errors) from its log (ground truth side)."""
    X_WF1 = scenario.X_WF_desired()
    X_WC1 = scenario.X_WC_desired()
    out: dict = {}
    if len(log.t) == 0:
        return out
    servo = servo_segment(log.phase)
    prep = np.flatnonzero(phase_mask(log.phase, PREPARATION_PHASES))
    tool = frame_path_metrics([log.X_WF[i] for i in servo], X_WF1)
    camera = frame_path_metrics([log.X_WC[i] for i in servo], X_WC1)
    prep_tool = frame_path_metrics([log.X_WF[i] for i in prep], X_WF1)
    prep_camera = frame_path_metrics([log.X_WC[i] for i in prep], X_WC1)
    refine = np.flatnonzero(phase_mask(log.phase, REFINE_PHASES))
    refine_tool = frame_path_metrics([log.X_WF[i] for i in refine], X_WF1)
    t_err, r_err = pose_errors(log.X_WF[-1], X_WF1)
    ct_err, cr_err = pose_errors(log.X_WC[-1], X_WC1)
    # Where the path ratios stop counting (REFINE's start, or the end): what is left to REFINE.
    settled_t, settled_r = pose_errors(log.X_WF[servo[-1]], X_WF1) if servo.size else (math.nan, math.nan)
    start_t, start_r = pose_errors(scenario.X_WF_start(), X_WF1)
    v_limit = loop.simulation.plant.GetVelocityUpperLimits()
    out.update(
        ee_path_length_m=_finite(tool.path_length_m),
        ee_rotation_traveled_deg=_finite(tool.rotation_traveled_deg),
        camera_path_length_m=_finite(camera.path_length_m),
        camera_rotation_traveled_deg=_finite(camera.rotation_traveled_deg),
        straight_line_m=_finite(tool.straight_line_m),
        geodesic_deg=_finite(tool.geodesic_deg),
        camera_straight_line_m=_finite(camera.straight_line_m),
        camera_geodesic_deg=_finite(camera.geodesic_deg),
        ee_path_ratio=_finite(tool.path_ratio),
        ee_rotation_ratio=_finite(tool.rotation_ratio),
        camera_path_ratio=_finite(camera.path_ratio),
        camera_rotation_ratio=_finite(camera.rotation_ratio),
        scenario_straight_line_m=start_t,
        scenario_geodesic_deg=start_r,
        final_translation_error_m=t_err,
        final_rotation_error_deg=r_err,
        final_camera_translation_error_m=ct_err,
        final_camera_rotation_error_deg=cr_err,
        settled_translation_error_m=_finite(settled_t),
        settled_rotation_error_deg=_finite(settled_r),
        final_feature_error_rms_px=_finite(float(log.error_rms_px[-1])),
        # The fastest joint, measured and commanded, against its speed limit (1: at it), at
        # the control ticks: exact on the kinematic arm (its speed is linear between ticks);
        # the MultibodyPlant between ticks is checked every 1 ms by tests/test_simulation.py.
        max_joint_speed_ratio=_finite(float(np.max(np.abs(log.v) / v_limit))),
        max_command_speed_ratio=_finite(float(np.nanmax(np.abs(log.command) / v_limit, initial=0.0))),
        preparation_motion={
            "ee_path_length_m": _finite(prep_tool.path_length_m),
            "ee_rotation_traveled_deg": _finite(prep_tool.rotation_traveled_deg),
            "camera_path_length_m": _finite(prep_camera.path_length_m),
            "camera_rotation_traveled_deg": _finite(prep_camera.rotation_traveled_deg),
        },
        refine_motion={
            "ee_path_length_m": _finite(refine_tool.path_length_m),
            "ee_rotation_traveled_deg": _finite(refine_tool.rotation_traveled_deg),
        },
    )
    return out


def _push_arm(loop: ServoLoop, context, offsets: np.ndarray) -> tuple[float, np.ndarray]:
    """Displaces the arm's joints by ``offsets`` now (a push, no further than the joints'
    limits: a real arm cannot be pushed through its end stops), at rest; returns the time
    and the offsets applied."""
    sim = loop.simulation
    sim_context = sim.diagram.GetMyMutableContextFromRoot(context)
    q = np.array(sim.diagram.GetOutputPort("joint_state").Eval(sim_context)[: sim.num_joints])
    lower, upper, _ = sim.joint_limits()
    margin = np.radians(0.5)  # stops short of the end stop (at the stop the servo fails: "joint limit reached")
    q_new = np.clip(q + offsets, np.minimum(q, lower + margin), np.maximum(q, upper - margin))
    sim.set_arm_positions(context, q_new)
    return float(context.get_time()), q_new - q


def _merged_events(supervisor_events, loop: ServoLoop, context) -> list[str]:
    """The Supervisor's events and the feature gate's (outliers rejected), by time."""
    gate = loop.subsystem("feature_gate")
    events = list(supervisor_events)
    if gate is not None:
        events += list(gate.events(gate.GetMyContextFromRoot(context)))

    def when(e: str) -> float:
        try:
            return float(e.split("s ", 1)[0])
        except ValueError:
            return math.inf

    return sorted(events, key=when)


def _fault_report(loop: ServoLoop, context, scenario: Scenario,
                  push_times: dict[int, tuple[float, np.ndarray]]) -> list[dict]:
    """Each injected fault and when it acted (None: it never did: its phase never came, or
    the run stopped before its delay ran out)."""
    injector = loop.fault_injector
    windows = iter(injector.windows(injector.GetMyContextFromRoot(context))) if injector is not None else iter(())
    out = []
    for i, fault in enumerate(scenario.faults):
        entry = {"kind": fault.kind, "features": list(fault.features), "phase": fault.phase}
        if fault.kind == "push":
            t, applied = push_times.get(i, (None, None))
            entry.update(joint_offsets_deg=list(fault.joint_offsets_deg), start_s=t, end_s=t,
                         applied_offsets_deg=None if applied is None else [float(v) for v in np.degrees(applied)])
        else:
            w = next(windows)
            end = float(context.get_time())
            acted = math.isfinite(w.start) and w.start <= end - 1e-9  # the run may stop before it starts
            entry.update(start_s=_finite(w.start) if acted else None,
                         end_s=_finite(min(w.end, end)) if acted else None)
            if fault.kind == "outlier":
                entry["offset_px"] = list(fault.offset_px)
        out.append(entry)
    return out


def run_servo_task(
    scenario: Scenario,
    method: str,
    config: ServoConfig | None = None,
    meshcat=None,
    tolerances: Tolerances = Tolerances(),
    progress: Callable[[str], None] | None = None,
    progress_every_s: float = 1.0,
    camera: str = "rendered",
    arm: str = "dynamic",
) -> RunResult:
    """Builds the closed loop, runs it until the Supervisor stops it, and measures it.

    A run that raises inside the simulation, or is interrupted (Ctrl-C), still
    returns (its report says why it stopped; ``interrupted`` is true for Ctrl-C):
    nothing measured is lost.

    Args:
        scenario: the task.
        method: "ibuvs", "ibuvs-c" or "ibuvs-r".
        config: servo settings (default: the scenario's ``servo`` section).
        meshcat: a Meshcat to visualise and record into, or None.
        tolerances: the pose errors below which a done run counts as converged.
        progress: called with a one-line status now and then (e.g. print).
        progress_every_s: simulated seconds between progress lines.
        camera: "rendered" or "ideal" (the exact-projection stand-in, see build_servo_loop).
        arm: "dynamic" or "kinematic" (the perfect-tracking stand-in, ideal camera only).
    """
    wall0 = time.perf_counter()
    loop = build_servo_loop(scenario, method, config, meshcat=meshcat, camera=camera, arm=arm)
    context = loop.diagram.CreateDefaultContext()
    loop.simulation.set_arm_positions(context, loop.simulation.start_positions())
    supervisor_context = loop.supervisor.GetMyContextFromRoot(context)

    simulator = Simulator(loop.diagram, context)

    def monitor(root_context) -> EventStatus:
        status = loop.supervisor.get_status(loop.supervisor.GetMyContextFromRoot(root_context))
        if status.stopped:
            return EventStatus.ReachedTermination(loop.supervisor, f"supervisor: {status.phase}")
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    visualizer = None
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        visualizer = next(
            (s for s in loop.simulation.diagram.GetSystems() if isinstance(s, MeshcatVisualizer)), None
        )
        if visualizer is not None:
            visualizer.StartRecording(False)
    error: str | None = None
    interrupted = False
    time_limit = loop.config.supervisor.time_limit_s + 1.0
    last_phase = None
    build_s = time.perf_counter() - wall0
    run_wall0 = time.perf_counter()
    pushes = {i: f for i, f in enumerate(scenario.faults) if f.kind == "push"}
    push_times: dict[int, tuple[float, np.ndarray]] = {}
    period = loop.config.period_s
    try:
        simulator.Initialize()
        while context.get_time() < time_limit:
            now = context.get_time()
            stop = min(now + progress_every_s, time_limit)
            if len(push_times) < len(pushes):
                # Half a period past each tick until every push is done: a push there is in the next
                # frame and the next joint state alike (the servo takes its frame just before the tick).
                stop = min(stop, (math.floor((now + 1e-9 - 0.5 * period) / period) + 1.5) * period)
            result = simulator.AdvanceTo(stop)
            status = loop.supervisor.get_status(supervisor_context)
            for i, fault in pushes.items():
                started = next((t for name, t in status.history if name == fault.phase), None)
                if i not in push_times and started is not None and context.get_time() >= started + fault.after_s - 1e-9:
                    push_times[i] = _push_arm(loop, context, np.radians(fault.joint_offsets_deg))
            if progress is not None:
                rms = float(loop.controller.GetOutputPort("feature_error_rms_px").Eval(
                    loop.controller.GetMyContextFromRoot(context))[0])
                phase = status.phase
                mark = "" if phase == last_phase else " <-"
                progress(f"{method:>7} t={context.get_time():6.2f} s  {phase:<9} feature error {rms:8.3f} px{mark}")
                last_phase = phase
            if result.reason() == result.ReturnReason.kReachedTerminationCondition or status.stopped:
                break
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # noqa: BLE001 - any failure must still produce a report
        error = f"{type(exc).__name__}: {exc}"
        traceback.print_exc()
    run_wall_s = time.perf_counter() - run_wall0
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()

    status = loop.supervisor.get_status(supervisor_context)
    log = _read_log(loop, context)
    sim_time = float(context.get_time())
    report = {
        "method": method,
        "scenario": scenario.name,
        "converged": False,
        "failure": None,
        "phase": status.phase,
        "camera": camera,
        "arm": arm,
        "robot": scenario.robot.model,
        "num_joints": loop.simulation.num_joints,
        "interrupted": interrupted,
    }
    report.update(measure(loop, log, scenario, tolerances))
    report["faults"] = _fault_report(loop, context, scenario, push_times)
    generator = loop.subsystem("trajectory_generator")
    if generator is not None:
        plan = generator.GetOutputPort("plan_status").Eval(generator.GetMyContextFromRoot(context))
        report.update(
            plan=plan.kind or None,  # "shortest" | "visibility" (the detour that keeps the features in view)
            plan_retreat=plan.retreat if plan.kind else None,
            plan_rotation_lag=plan.rotation_lag if plan.kind else None,
            plan_turn_deg=plan.turn_deg if plan.kind else None,
            plan_margin_px=_finite(plan.view_margin_px),
            plan_shortest_margin_px=_finite(plan.shortest_margin_px),
            # The last plan's image speed bound and the feature noise measured when it was made.
            plan_image_speed_px_per_s=_finite(plan.image_speed_px_per_s),
            plan_feature_noise_px=_finite(plan.feature_noise_px),
        )
    if interrupted:
        report["failure"] = f"interrupted (Ctrl-C) at t = {sim_time:.2f} s in {status.phase}"
    elif error is not None:
        report["failure"] = f"simulation error: {error}"
    elif status.failed:
        report["failure"] = status.failure
    elif not status.done:
        report["failure"] = f"stopped in {status.phase} at the time limit ({time_limit:g} s)"
    if report["failure"] is None:
        report["converged"] = bool(
            report.get("final_translation_error_m", math.inf) <= tolerances.translation_m
            and report.get("final_rotation_error_deg", math.inf) <= tolerances.rotation_deg
        )
        if not report["converged"]:
            report["failure"] = None
            report["note"] = (
                "the image converged but the pose error is above tolerance "
                f"({tolerances.translation_m * 1000:g} mm, {tolerances.rotation_deg:g} deg)"
            )
    report.update(
        tolerances={"translation_m": tolerances.translation_m, "rotation_deg": tolerances.rotation_deg,
                    "feature_rms_px": loop.config.supervisor.converged_rms_px},
        sim_time_s=sim_time,
        wall_time_s=time.perf_counter() - wall0,
        build_time_s=build_s,
        real_time_factor=sim_time / run_wall_s if run_wall_s > 0 else None,
        phase_durations_s=status.phase_durations(sim_time),
        calibration_angles_deg=list(status.calibration_angles_deg),
        hand_eye_rank=status.hand_eye_rank or None,
        hand_eye_source=status.hand_eye_source or None,
        refine_cycles=status.refine_cycles,
        refine_error_px=_finite(status.refine_error_px),
        plan_requests=status.plan_requests,
        events=_merged_events(status.events, loop, context),
        control_rate_hz=loop.config.rate_hz,
    )
    return RunResult(report=report, log=log, loop=loop, context=context)
