"""PNG figures of a servo run: image trajectories, 3-D paths, errors over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from uvs.diagrams.metrics import pose_errors, servo_segment  # noqa: E402
from uvs.diagrams.runner import RunLog  # noqa: E402
from uvs.systems.phase import Phase  # noqa: E402

_PHASE_COLOURS = {
    Phase.TEACH: "#dddddd",
    Phase.PROBE: "#ffe0b0",
    Phase.CALIBRATE: "#f5c6e0",
    Phase.PLAN: "#e0e0ff",
    Phase.TRACK: "#d8f0d8",
    Phase.SETTLE: "#c8e8f8",
    Phase.REFINE: "#b8d8b0",
    Phase.DONE: "#ffffff",
    Phase.FAILED: "#ffb0b0",
}


def _shade_phases(ax, t: np.ndarray, phase: np.ndarray) -> None:
    p = np.rint(phase).astype(int)
    start = 0
    for i in range(1, len(p) + 1):
        if i == len(p) or p[i] != p[start]:
            ph = Phase(p[start])
            ax.axvspan(t[start], t[min(i, len(t) - 1)], color=_PHASE_COLOURS[ph], alpha=0.6, lw=0)
            if i - start > 2:
                ax.text((t[start] + t[min(i, len(t) - 1)]) / 2, 1.0, ph.name.lower(), transform=ax.get_xaxis_transform(),
                        ha="center", va="bottom", fontsize=7)
            start = i


def _mark_faults(ax, faults: list[dict], t_end: float, label: bool) -> None:
    """The injected faults' windows (hatched; a push, which has no duration, a line), named on top."""
    for f in faults:
        start, end = f.get("start_s"), f.get("end_s")
        if start is None:
            continue  # it never acted (its phase never came, or the run stopped first)
        end = t_end if end is None or not np.isfinite(end) else min(end, t_end)
        name = f["kind"] + (f" {', '.join(f['features'])}" if f.get("features") else "")
        if end - start > 1e-9:
            ax.axvspan(start, end, facecolor="none", edgecolor="tab:red", hatch="///", lw=0.8, alpha=0.8)
        else:
            ax.axvline(start, color="tab:red", lw=1.2)
        if label:
            ax.text(start, 0.98, name, transform=ax.get_xaxis_transform(), color="tab:red", fontsize=7,
                    ha="left", va="top", rotation=90)


def image_trajectories(
    log: RunLog, desired: np.ndarray, image_size: tuple[int, int], path: Path, title: str, num_marks: int
) -> None:
    """Executed feature paths (solid) and the planned reference (dashed), in the image plane.

    Points are the servo features: ``num_marks`` plane marks (P<i>) then rig-edge midpoints (E<j>).
    """
    fig, ax = plt.subplots(figsize=(8, 6.2))
    track = np.rint(log.phase).astype(int) == int(Phase.TRACK)
    servo = servo_segment(log.phase)
    colours = plt.cm.tab20(np.linspace(0, 1, max(desired.shape[0], 1)))
    for i, c in enumerate(colours):
        ax.plot(log.features[:, i, 0], log.features[:, i, 1], color=c, lw=0.6, alpha=0.35)
        if servo.size:
            ax.plot(log.features[servo, i, 0], log.features[servo, i, 1], color=c, lw=1.4,
                    label="executed" if i == 0 else None)
        if track.any():
            ax.plot(log.reference[track, i, 0], log.reference[track, i, 1], "--", color="k", lw=0.8,
                    label="planned" if i == 0 else None)
        first = np.flatnonzero(log.feature_valid[:, i])
        if first.size:
            ax.plot(*log.features[first[0], i], "o", color=c, ms=5)
        ax.plot(*desired[i], "*", color=c, ms=11, mec="k", mew=0.5)
        ax.annotate(f"P{i}" if i < num_marks else f"E{i - num_marks}", desired[i], textcoords="offset points",
                    xytext=(5, 5), fontsize=7)
    w, h = image_size
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title(f"{title}\nimage plane: o start, * desired; thin: probe/calibration")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paths_3d(log: RunLog, X_WF1, X_WC1, path: Path, title: str) -> None:
    """Tool and camera origin paths beside the straight lines to the goal."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    servo = servo_segment(log.phase)
    for poses, goal, colour, name in ((log.X_WF, X_WF1, "tab:blue", "tool F"), (log.X_WC, X_WC1, "tab:red", "camera C")):
        p = np.array([X.translation() for X in poses])
        ax.plot(*p.T, color=colour, lw=0.6, alpha=0.3)
        if servo.size:
            s = p[servo]
            ax.plot(*s.T, color=colour, lw=1.8, label=f"{name} path")
            line = np.array([s[0], goal.translation()])
            ax.plot(*line.T, "--", color=colour, lw=1.0, label=f"{name} straight line")
            ax.scatter(*s[0], color=colour, marker="o")
            ax.scatter(*goal.translation(), color=colour, marker="*", s=80)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    all_p = np.array([X.translation() for X in log.X_WF + log.X_WC])
    centre, half = all_p.mean(axis=0), max(np.ptp(all_p, axis=0).max() / 2, 0.05)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_title(f"{title}\n3-D paths (servo phases bold; probe/calibration thin)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def errors_over_time(log: RunLog, X_WF1, path: Path, title: str, faults: list[dict] | None = None) -> None:
    """Feature error and true tool pose errors against time, phases shaded, injected faults hatched."""
    errs = np.array([pose_errors(X, X_WF1) for X in log.X_WF]) if log.X_WF else np.zeros((0, 2))
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    series = (
        (np.abs(log.error_rms_px), "feature error RMS [px]\n(vs. reference)"),
        (errs[:, 0] * 1000 if len(errs) else [], "tool translation\nerror [mm]"),
        (errs[:, 1] if len(errs) else [], "tool rotation\nerror [deg]"),
    )
    for ax, (y, label) in zip(axes, series):
        _shade_phases(ax, log.t, log.phase)
        if faults and len(log.t):
            _mark_faults(ax, faults, float(log.t[-1]), label=ax is axes[0])
        ax.semilogy(log.t[: len(y)], np.maximum(y, 1e-6), color="k", lw=1.0)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(title, pad=14)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_run_figures(result, scenario, out: Path) -> list[Path]:
    """All figures of one run into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    log = result.log
    title = f"{scenario.name} / {result.report['method']}: " + (
        "converged" if result.report["converged"] else f"not converged ({result.report.get('failure') or result.report.get('note', '')})"
    )
    desired = np.asarray(result.loop.taught_servo_features.points)
    size = (scenario.camera.width, scenario.camera.height)
    paths = [out / "image_trajectories.png", out / "paths_3d.png", out / "errors.png"]
    if len(log.t) == 0:
        return []
    image_trajectories(log, desired, size, paths[0], title, result.loop.taught_features.num_points)
    paths_3d(log, scenario.X_WF_desired(), scenario.X_WC_desired(), paths[1], title)
    errors_over_time(log, scenario.X_WF_desired(), paths[2], title, result.report.get("faults"))
    return paths
