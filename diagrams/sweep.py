"""Runs a sweep study on dask.distributed and writes what each run measured as it finishes.

The engine of ``uvs sweep`` (simulator side: it reads ground truth to measure).
Every (scenario, method) pair is one task: :func:`run_case` builds the closed loop,
runs it and returns one row of ``results.csv``. Tasks run on a dask.distributed
cluster: a LocalCluster of worker processes started here, or an existing scheduler
(``dask scheduler`` + ``dask worker`` started by the user, with ``uvs`` installed
where the workers run).

Nothing finished is lost: each row is appended to ``results.csv`` (and flushed) as
its run finishes, so a crash or Ctrl-C keeps every finished run, and ``resume``
skips them. A run that raises is a ``failed`` row with the error; a worker that
dies loses only its run: it is retried once on another worker, then recorded as
``failed`` with the reason ``worker died``.
"""

from __future__ import annotations

import csv
import gc
import json
import math
import os
import re
import statistics
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uvs.diagrams.baselines import BASELINE_METHODS
from uvs.diagrams.config_io import ConfigError, writable_folder
from uvs.diagrams.sweep_spec import SweepCase, SweepSpec, study_cases

#: Columns of every row, in order (the drawn parameters follow ``scenario``'s).
BASE_COLUMNS = ("scenario", "method", "status", "failure", "note", "camera", "arm")
START_COLUMNS = ("start_rotation_deg", "start_translation_m", "focal_px", "feature_noise_px")
METRIC_COLUMNS = (
    "ee_path_ratio", "ee_rotation_ratio", "camera_path_ratio", "camera_rotation_ratio",
    "final_translation_error_m", "final_rotation_error_deg", "settled_translation_error_m",
    "settled_rotation_error_deg", "ee_path_length_m", "straight_line_m",
    "ee_rotation_traveled_deg", "geodesic_deg", "camera_path_length_m", "camera_straight_line_m",
    "final_feature_error_rms_px", "phase", "refine_cycles", "plan_requests", "plan", "plan_retreat",
    "plan_rotation_lag", "plan_turn_deg", "plan_margin_px", "plan_shortest_margin_px",
    "plan_image_speed_px_per_s", "plan_feature_noise_px", "faults_acted", "max_joint_speed_ratio",
    "max_command_speed_ratio", "min_margin_px", "sim_time_s", "wall_time_s",
    "build_time_s", "worker", "after_run_error",
)
STATUSES = ("converged", "failed", "refused")
RATIO_KEYS = ("ee_path_ratio", "ee_rotation_ratio", "camera_path_ratio", "camera_rotation_ratio")
WORKER_DIED = "worker died"

#: The dask configuration our workers run with (set for the LocalCluster; a user's own
#: workers take it as ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``). The worker's
#: statistical profiler takes the running task's frames (``sys._current_frames()``) every
#: 10 ms in the worker's event-loop thread; a frame it holds while the task returns from it
#: is freed there, and with it the frame's locals: a rendering Context's RenderEngineVtk,
#: whose EGL context is current in the task thread, then fails to make it current ("Unable
#: to eglMakeCurrent: 12290", EGL_BAD_ACCESS, once per GL resource: 279 lines when the
#: teach-by-showing scratch context went that way, in about 1 of 4 demos). Traced with a
#: libEGL shim logging each call's thread and the Python stack of the thread that
#: destroyed the context: the event loop's profile callback.
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


def run_case(case: SweepCase, method: str, camera: str, arm: str, after_run: Callable | None = None) -> dict:
    """Runs one (scenario, method) and returns its row (never raises for a bad run).

    With the rendered camera, the run's Drake objects are freed before it returns, in
    this thread (see ``_collect_render_garbage``), however the run ended.

    This is what a dask worker executes; it imports the simulator lazily so that
    the function pickles by reference.

    Args:
        after_run: called in the worker as ``after_run(result, scenario, meshcat)``
            with the finished run (a RunResult), e.g. to save its figures; it must
            pickle (a module-level function or class instance). When it has a true
            ``wants_meshcat`` attribute, the run is recorded into a Meshcat of the
            worker's (dynamic arm only; otherwise ``meshcat`` is None). What it
            returns (a dict) is added to the row; an error in it is the row's
            ``after_run_error``, the run's row is kept.
    """
    try:
        return _run_case(case, method, camera, arm, after_run)
    finally:
        if camera == "rendered":
            _collect_render_garbage()


def _run_case(case: SweepCase, method: str, camera: str, arm: str, after_run: Callable | None) -> dict:
    row = _row_head(case, method, camera, arm)
    if case.refused is not None:
        return dict(row, status="refused", failure=case.refused)
    wall0 = time.perf_counter()
    try:
        from uvs.diagrams.runner import run_servo_task
        from uvs.diagrams.scenario import scenario_from_mapping

        scenario = scenario_from_mapping(case.scenario, name=case.name)
        if method in BASELINE_METHODS:  # a calibrated free camera: no servo, no arm
            from uvs.diagrams.baselines import run_baseline

            report = run_baseline(scenario, method)
            row.update({k: report.get(k) for k in METRIC_COLUMNS if k in report})
            return dict(row, status="converged" if report["converged"] else "failed", failure=report["failure"],
                        wall_time_s=time.perf_counter() - wall0, worker=os.getpid())
        meshcat = None
        if after_run is not None and getattr(after_run, "wants_meshcat", False) and arm == "dynamic":
            from pydrake.geometry import Meshcat

            meshcat = Meshcat()
        result = run_servo_task(scenario, method, camera=camera, arm=arm, meshcat=meshcat)
        report = result.report
        if camera == "rendered":
            _collect_render_garbage()  # what the run left, before after_run allocates
    except ConfigError as err:  # e.g. the start pose is out of the arm's reach
        return dict(row, status="refused", failure=str(err), wall_time_s=time.perf_counter() - wall0)
    except Exception as err:  # noqa: BLE001 - a run that raises is a failed row, never a dead sweep
        return dict(row, status="failed", failure=f"{type(err).__name__}: {err}", wall_time_s=time.perf_counter() - wall0)
    row.update({k: report.get(k) for k in METRIC_COLUMNS if k in report})
    if report.get("faults"):  # how many of the injected faults acted (a fault whose phase ended first did not)
        row["faults_acted"] = sum(1 for f in report["faults"] if f.get("start_s") is not None)
    row["status"] = "converged" if report.get("converged") else "failed"
    row["failure"] = report.get("failure")
    row["note"] = report.get("note")
    row["worker"] = os.getpid()
    if after_run is not None:
        try:
            row.update(after_run(result, scenario, meshcat) or {})
        except Exception as err:  # noqa: BLE001 - saving must not cost the measured row
            row["after_run_error"] = f"{type(err).__name__}: {err}"
    return row


def _collect_render_garbage() -> None:
    """Frees the run's unreachable Drake objects now, in the thread that rendered them.

    A rendering Context holds its own RenderEngineVtk, whose EGL context is current in the
    thread that rendered; freed from another thread, VTK cannot make it current ("Unable
    to eglMakeCurrent"), so a run's cyclic garbage is collected here rather than wherever
    the collector next runs (the other way such objects ended in the event-loop thread, the
    worker's profiler, is off: ``WORKER_CONFIG``). A collection costs 20-40 ms, so
    fast-mode runs, which render nothing, skip it.
    """
    gc.collect()


def _row_head(case: SweepCase, method: str, camera: str, arm: str) -> dict:
    offset = case.scenario.get("initial_offset", {})
    rotvec = np.asarray(offset.get("rotvec_deg", (0.0, 0.0, 0.0)), dtype=float)
    xyz = np.asarray(offset.get("xyz_mm", (0.0, 0.0, 0.0)), dtype=float)
    focal = case.scenario.get("camera", {}).get("focal_px", (math.nan, math.nan))
    row = dict(
        scenario=case.name, method=method, camera=camera, arm=arm,
        start_rotation_deg=float(np.linalg.norm(rotvec)), start_translation_m=float(np.linalg.norm(xyz)) / 1000.0,
        focal_px=float(focal[0]), feature_noise_px=float(case.scenario.get("feature_noise_px", 0.0)),
    )
    row.update({f"vary.{k}": v for k, v in case.params.items()})
    return row


def row_key(row: dict) -> tuple[str, str]:
    return str(row["scenario"]), str(row["method"])


def columns_for(cases: list[SweepCase]) -> list[str]:
    """The CSV header: base, start figures, the drawn parameters, the metrics."""
    params: list[str] = []
    for case in cases:
        for k in case.params:
            if f"vary.{k}" not in params:
                params.append(f"vary.{k}")
    return [*BASE_COLUMNS, *START_COLUMNS, *params, *METRIC_COLUMNS]


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


class ResultsFile:
    """``results.csv``: appended row by row, flushed at each row."""

    def __init__(self, path: Path, columns: list[str], resume: bool) -> None:
        self.path = path
        self.columns = columns
        self.done: dict[tuple[str, str], dict] = {}
        if resume and path.exists():
            rows = read_results(path)
            with path.open(newline="") as fh:
                header = next(csv.reader(fh), [])
            if header != columns:
                missing = [c for c in columns if c not in header]
                extra = [c for c in header if c not in columns]
                parts = ([f"this study adds {', '.join(missing)}"] if missing else []) + (
                    [f"the folder has {', '.join(extra)}"] if extra else [])
                differ = "; ".join(parts) or "in another order"
                raise ConfigError(
                    f"{path}: its columns are not this study's ({differ}: another spec, or a folder written by "
                    "another version of uvs); resume with the same spec and version or use another --out"
                )
            self.done = {row_key(r): r for r in rows}
            self._fh = path.open("a", newline="")
            self._writer = csv.DictWriter(self._fh, columns, extrasaction="ignore")
        else:
            self._fh = path.open("w", newline="")
            self._writer = csv.DictWriter(self._fh, columns, extrasaction="ignore")
            self._writer.writeheader()
            self._fh.flush()

    def write(self, row: dict) -> None:
        self._writer.writerow({c: _cell(row.get(c)) for c in self.columns})
        self._fh.flush()
        self.done[row_key(row)] = row

    def close(self) -> None:
        self._fh.close()


def read_results(path: Path) -> list[dict]:
    """The rows of a results.csv, numbers as floats (empty cells as None)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results.csv there (run 'uvs sweep SPEC --out DIR' first)")
    rows = []
    with path.open(newline="") as fh:
        for raw in csv.DictReader(fh):
            row: dict = {}
            for k, v in raw.items():
                if v is None or v == "":
                    row[k] = None
                    continue
                try:
                    row[k] = float(v)
                except ValueError:
                    row[k] = v
            rows.append(row)
    return rows


# --------------------------------------------------------------------------
# Summary


def failure_reason(text: str | None) -> str:
    """A failure grouped by its cause: numbers and parenthesised details dropped."""
    if not text:
        return "unknown"
    text = re.sub(r"\([^)]*\)", "", str(text))
    text = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", text)
    return re.sub(r"\s+", " ", text).strip(" :;,") or "unknown"


def _ratio_applies(row: dict, key: str) -> bool:
    """A ratio is summarised only where it means something (see uvs.diagrams.metrics:
    null below a 5 mm straight line or a 1 deg geodesic; older rows are judged here)."""
    from uvs.diagrams.metrics import MIN_GEODESIC_DEG, MIN_STRAIGHT_LINE_M

    value = row.get(key)
    if value is None or not math.isfinite(float(value)):
        return False
    if "rotation" in key:
        optimum, floor = row.get("geodesic_deg"), MIN_GEODESIC_DEG
    else:
        optimum = row.get("camera_straight_line_m" if key.startswith("camera") else "straight_line_m")
        floor = MIN_STRAIGHT_LINE_M
    return optimum is None or float(optimum) >= floor


def _quantile(values: list[float], q: float) -> float | None:
    return float(np.quantile(values, q)) if values else None


def summarize(rows: list[dict], methods: tuple[str, ...] | list[str]) -> dict:
    """Per method: runs, converged / failed (by reason) / refused, median and 95th
    percentile path and rotation ratios of the converged runs, median wall time."""
    out: dict = {}
    for method in methods:
        mine = [r for r in rows if r.get("method") == method]
        converged = [r for r in mine if r.get("status") == "converged"]
        failed = [r for r in mine if r.get("status") == "failed"]
        reasons: dict[str, int] = {}
        for r in failed:
            why = failure_reason(r.get("failure") or r.get("note"))
            reasons[why] = reasons.get(why, 0) + 1
        entry: dict = {
            "runs": len(mine),
            "converged": len(converged),
            "failed": len(failed),
            "refused": sum(r.get("status") == "refused" for r in mine),
            "convergence_rate": (len(converged) / (len(converged) + len(failed))) if (converged or failed) else None,
            "failed_by_reason": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        }
        for key in RATIO_KEYS:
            values = [float(r[key]) for r in converged if _ratio_applies(r, key)]
            entry[f"{key}_median"] = _quantile(values, 0.5)
            entry[f"{key}_p95"] = _quantile(values, 0.95)
            entry[f"{key}_max"] = max(values) if values else None
        # The planned frame (camera for ibuvs-c, tool for ibuvs-r) by plan kind: where the
        # shortest path stayed in view, and where the visibility detour was needed.
        planned = "camera_path_ratio" if method in ("ibuvs-c",) + BASELINE_METHODS else "ee_path_ratio"
        for kind in ("shortest", "visibility"):
            values = [float(r[planned]) for r in converged if r.get("plan") == kind and _ratio_applies(r, planned)]
            entry[f"plans_{kind}"] = sum(r.get("plan") == kind for r in mine)
            entry[f"planned_path_ratio_{kind}_median"] = _quantile(values, 0.5)
            entry[f"planned_path_ratio_{kind}_p95"] = _quantile(values, 0.95)
            entry[f"planned_path_ratio_{kind}_max"] = max(values) if values else None
        # Finished: the image converged (no failure), whatever the pose error (e.g. under noise).
        finished = [r for r in mine if r.get("status") in ("converged", "failed") and not r.get("failure")]
        entry["finished"] = len(finished)
        fin_errors = [1000 * float(r["final_translation_error_m"]) for r in finished
                      if r.get("final_translation_error_m") is not None]
        entry["finished_error_mm_median"] = _quantile(fin_errors, 0.5)
        entry["finished_error_mm_p95"] = _quantile(fin_errors, 0.95)
        fin_rot = [float(r["final_rotation_error_deg"]) for r in finished if r.get("final_rotation_error_deg") is not None]
        entry["finished_rotation_error_deg_median"] = _quantile(fin_rot, 0.5)
        for key in ("ee_path_ratio", "camera_path_ratio", "ee_rotation_ratio"):
            values = [float(r[key]) for r in finished if _ratio_applies(r, key)]
            entry[f"finished_{key}_median"] = _quantile(values, 0.5)
            entry[f"finished_{key}_p95"] = _quantile(values, 0.95)
        errors = [float(r["final_translation_error_m"]) for r in converged if r.get("final_translation_error_m") is not None]
        entry["final_translation_error_mm_median"] = _quantile([1000 * e for e in errors], 0.5)
        entry["final_translation_error_mm_p95"] = _quantile([1000 * e for e in errors], 0.95)
        speeds = [float(r["max_joint_speed_ratio"]) for r in mine if r.get("max_joint_speed_ratio") is not None]
        entry["max_joint_speed_ratio"] = max(speeds) if speeds else None  # over every run: <= 1 is within limits
        walls = [float(r["wall_time_s"]) for r in mine if r.get("wall_time_s") is not None and r.get("status") != "refused"]
        entry["wall_time_s_median"] = statistics.median(walls) if walls else None
        out[method] = entry
    return out


def _fmt(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def summary_markdown(summary: dict, meta: dict) -> str:
    """summary.md: the table a README quotes, and the failures by reason."""
    lines = [
        f"# Sweep `{meta.get('name')}`: {meta.get('runs_done')} of {meta.get('runs_total', '?')} runs"
        + (" (INTERRUPTED: " + meta["interrupted"] + ")" if meta.get("interrupted") else ""),
        "",
        f"camera {meta.get('camera')}, arm {meta.get('arm')}; {meta.get('cases')} scenarios"
        + (f" ({meta.get('redraws')} inadmissible draws redrawn)" if meta.get("redraws") else "")
        + (f"; wall time {meta['wall_time_s']:.0f} s" if meta.get("wall_time_s") else "")
        + f" on {meta.get('workers')} workers.",
        "",
        "| method | runs | converged | failed | refused | path ratio median | p95 | rotation ratio median | p95 "
        "| camera path ratio median | p95 | camera rotation ratio median | p95 | max | final error mm median "
        "| wall s median |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method, s in summary.items():
        lines.append(
            f"| {method} | {s['runs']} | {s['converged']} | {s['failed']} | {s['refused']} "
            f"| {_fmt(s['ee_path_ratio_median'])} | {_fmt(s['ee_path_ratio_p95'])} "
            f"| {_fmt(s['ee_rotation_ratio_median'])} | {_fmt(s['ee_rotation_ratio_p95'])} "
            f"| {_fmt(s['camera_path_ratio_median'])} | {_fmt(s['camera_path_ratio_p95'])} "
            f"| {_fmt(s['camera_rotation_ratio_median'])} | {_fmt(s['camera_rotation_ratio_p95'])} "
            f"| {_fmt(s['camera_rotation_ratio_max'])} "
            f"| {_fmt(s['final_translation_error_mm_median'])} | {_fmt(s['wall_time_s_median'], 2)} |"
        )
    planned = [(m, s) for m, s in summary.items() if s.get("plans_shortest") or s.get("plans_visibility")]
    if planned:
        lines += ["", "Plans (planned frame: camera for ibuvs-c, tool for ibuvs-r; converged runs):", "",
                  "| method | shortest plans | path ratio median | p95 | max | visibility plans | path ratio median "
                  "| p95 | max |", "|---|---|---|---|---|---|---|---|---|"]
        for method, s in planned:
            lines.append(
                f"| {method} | {s['plans_shortest']} | {_fmt(s['planned_path_ratio_shortest_median'])} "
                f"| {_fmt(s['planned_path_ratio_shortest_p95'])} | {_fmt(s['planned_path_ratio_shortest_max'])} "
                f"| {s['plans_visibility']} | {_fmt(s['planned_path_ratio_visibility_median'])} "
                f"| {_fmt(s['planned_path_ratio_visibility_p95'])} | {_fmt(s['planned_path_ratio_visibility_max'])} |"
            )
    lines += ["", "Finished at the taught image (no failure), whatever the pose error:", "",
              "| method | finished | final error mm median | p95 | rotation error deg median | tool path ratio median "
              "| p95 | camera path ratio median | p95 | rotation ratio median | p95 |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for method, s in summary.items():
        lines.append(
            f"| {method} | {s['finished']} | {_fmt(s['finished_error_mm_median'], 2)} | {_fmt(s['finished_error_mm_p95'], 2)} "
            f"| {_fmt(s['finished_rotation_error_deg_median'], 3)} "
            f"| {_fmt(s['finished_ee_path_ratio_median'])} | {_fmt(s['finished_ee_path_ratio_p95'])} "
            f"| {_fmt(s['finished_camera_path_ratio_median'])} | {_fmt(s['finished_camera_path_ratio_p95'])} "
            f"| {_fmt(s['finished_ee_rotation_ratio_median'])} | {_fmt(s['finished_ee_rotation_ratio_p95'])} |"
        )
    lines += ["", "Failures by reason:", ""]
    for method, s in summary.items():
        if s["failed_by_reason"]:
            for why, n in s["failed_by_reason"].items():
                lines.append(f"- {method}: {n} × {why}")
    if not any(s["failed_by_reason"] for s in summary.values()):
        lines.append("- none")
    speeds = [f"{m} {_fmt(s.get('max_joint_speed_ratio'))}" for m, s in summary.items()]
    lines += ["", "Fastest measured joint of all runs, against its speed limit (<= 1: within): " + ", ".join(speeds)]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------
# The sweep


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did (the files hold the rest)."""

    out: Path
    rows: list[dict]
    summary: dict
    meta: dict
    interrupted: str | None = None


#: The planned and classical methods by the work a run does before it tracks, most first:
#: IBUVS-R probes, calibrates and plans; IBUVS-C probes and plans; IBUVS only probes.
PREPARATION_ORDER = ("ibuvs-r", "ibuvs-c", "ibuvs")


def submission_order(pending: list[tuple[SweepCase, str]]) -> list[tuple[SweepCase, str]]:
    """The runs in the order they go to the workers: case by case (a sweep stopped part
    way has whole cases), and each case's methods the most preparation first (then the
    baselines, which move no arm). The runs that start last are then the short ones, so
    a few runs on few workers end close together (longest-processing-time first): the
    demo's six runs on two workers, each taking the next when free, keep the slower one
    busy for 58.2 s of simulated time in the spec's method order (IBUVS, IBUVS-C,
    IBUVS-R) and 46.6 s in this one, the best split of the six."""
    rank = {m: i for i, m in enumerate(PREPARATION_ORDER)}
    first = {}
    for case, _ in pending:
        first.setdefault(case.name, len(first))
    return sorted(pending, key=lambda p: (first[p[0].name], rank.get(p[1], len(rank))))


def prepare_out(out: Path, resume: bool) -> None:
    """Fails fast (before any run) on an --out that cannot hold the results."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if (out / "results.csv").exists() and not resume:
        raise ConfigError(f"--out {out}: holds a results.csv already; add --resume to go on with it, or use another folder")
    writable_folder(out, "--out")


def _client(workers: int, scheduler: str | None):
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="20s"), None
    # A worker that dies mid-run: its run is retried once, then KilledWorker. No statistical
    # profiler in the workers (WORKER_CONFIG).
    with dask.config.set({"distributed.scheduler.allowed-failures": 1, "distributed.worker.daemon": False,
                          **WORKER_CONFIG}), warnings.catch_warnings():
        # The scheduler's HTTP endpoint takes another port when 8787 is busy: not our concern.
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
            silence_logs=40, host="127.0.0.1",
        )
        return Client(cluster), cluster


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    camera: str = "ideal",
    arm: str | None = None,
    resume: bool = False,
    on_row: Callable[[dict, int, int], None] | None = None,
    after_run: Callable | None = None,
) -> SweepOutcome:
    """Runs the study and writes results.csv, summary.json, summary.md and the figures.

    Args:
        spec: the study.
        out: the folder for its files (created; refused if it holds results and not ``resume``).
        workers: worker processes of the LocalCluster (default: the cores); ignored with ``scheduler``.
        scheduler: address of an existing dask scheduler (tcp://HOST:PORT), or None.
        camera: "ideal" (fast mode, with the kinematic arm by default) or "rendered".
        arm: "kinematic" or "dynamic" (default: kinematic with the ideal camera, dynamic rendered).
        resume: skip the (scenario, method) pairs results.csv already holds.
        on_row: called as ``on_row(row, done, total)`` for every finished run.
        after_run: run in the worker after each run (see :func:`run_case`).

    Returns:
        The outcome; ``interrupted`` says why it stopped early (Ctrl-C), the files
        then hold every run finished before.
    """
    if camera not in ("ideal", "rendered"):
        raise ConfigError(f"--camera: must be 'ideal' or 'rendered', got {camera!r}")
    arm = arm or ("kinematic" if camera == "ideal" else "dynamic")
    if arm not in ("kinematic", "dynamic"):
        raise ConfigError(f"--arm: must be 'kinematic' or 'dynamic', got {arm!r}")
    if arm == "kinematic" and camera != "ideal":
        raise ConfigError("--arm kinematic renders nothing: use it with --camera ideal")
    workers = int(workers or os.cpu_count() or 1)
    if workers < 1:
        raise ConfigError(f"--workers: must be at least 1, got {workers}")
    prepare_out(out, resume)
    cases, redraws = study_cases(spec)
    meta_path = out / "sweep.json"
    meta = {
        "name": spec.name, "fingerprint": spec.fingerprint(), "methods": list(spec.methods), "camera": camera,
        "arm": arm, "cases": len(cases), "redraws": redraws, "workers": workers if not scheduler else scheduler,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if resume and meta_path.exists():
        old = json.loads(meta_path.read_text())
        for key in ("fingerprint", "camera", "arm"):
            if old.get(key) != meta[key]:
                raise ConfigError(f"--resume: {out} holds another study ({key} {old.get(key)!r}, now {meta[key]!r})")
    meta_path.write_text(json.dumps(meta, indent=2))
    (out / "cases.json").write_text(json.dumps([c.__dict__ for c in cases], indent=1, default=str))
    columns = columns_for(cases)
    results = ResultsFile(out / "results.csv", columns, resume)
    pending = [(c, m) for c in cases for m in spec.methods if (c.name, m) not in results.done]
    total = len(cases) * len(spec.methods)
    done = total - len(pending)
    t0 = time.perf_counter()
    interrupted: str | None = None
    client = cluster = None

    def record(row: dict) -> None:
        nonlocal done
        results.write(row)
        done += 1
        if on_row is not None:
            on_row(row, done, total)

    try:
        for case, method in [p for p in pending if p[0].refused is not None]:
            record(run_case(case, method, camera, arm, after_run))
        runnable = [p for p in pending if p[0].refused is None]
        if runnable:
            from dask.distributed import as_completed
            from distributed.scheduler import KilledWorker

            client, cluster = _client(workers, scheduler)
            # On our LocalCluster one run per worker in flight, the next submitted as one
            # finishes: each free worker takes the next run in submission_order. (Handed all at
            # once, dask places a few tasks on workers up front by its own estimates: the demo's
            # six then ran 4 + 2, 154 s against 124 s of runs on the two workers.) A user's
            # cluster gets every run at once: it may be adaptive, growing with its queue.
            queue = deque(submission_order(runnable))
            futures: dict = {}
            running = as_completed(loop=client.loop)
            slots = workers if scheduler is None else len(queue)

            def submit_more() -> None:
                while queue and len(futures) < slots:
                    case, method = queue.popleft()
                    fut = client.submit(run_case, case, method, camera, arm, after_run, pure=False,
                                        key=f"uvs-{case.name}-{method}-{time.monotonic_ns()}")
                    futures[fut] = (case, method)
                    running.add(fut)

            submit_more()
            for fut in running:
                case, method = futures.pop(fut)
                try:
                    row = fut.result()
                except KilledWorker:
                    row = dict(_row_head(case, method, camera, arm), status="failed", failure=WORKER_DIED)
                except Exception as err:  # noqa: BLE001 - the run's own error, recorded
                    row = dict(_row_head(case, method, camera, arm), status="failed",
                               failure=f"{type(err).__name__}: {err}")
                record(row)
                fut.release()
                submit_more()
    except KeyboardInterrupt:
        interrupted = "interrupted (Ctrl-C)"
    finally:
        results.close()
        if client is not None:
            try:
                client.close(timeout=10)
            except Exception:  # noqa: BLE001 - closing must not cost the summary
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=10)
            except Exception:  # noqa: BLE001
                pass
    rows = read_results(out / "results.csv")
    meta.update(runs_total=total, runs_done=len(rows), wall_time_s=time.perf_counter() - t0, interrupted=interrupted)
    summary = summarize(rows, spec.methods)
    (out / "summary.json").write_text(json.dumps({"meta": meta, "methods": summary}, indent=2))
    (out / "summary.md").write_text(summary_markdown(summary, meta))
    return SweepOutcome(out, rows, summary, meta, interrupted)
