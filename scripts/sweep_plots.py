"""PNG figures of a sweep: the convergence domain and the path-ratio distributions."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

_COLOURS = {"ibuvs": "#d62728", "ibuvs-c": "#1f77b4", "ibuvs-r": "#2ca02c"}


def _rate_curve(rows: list[dict], key: str, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin centres, convergence rate, runs) of the runs that ran (refused ones left out)."""
    x = np.array([float(r[key]) for r in rows])
    ok = np.array([r.get("status") == "converged" for r in rows])
    centres, rates, counts = [], [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (x >= lo) & (x < hi) if hi < edges[-1] else (x >= lo) & (x <= hi)
        if inside.any():
            centres.append((lo + hi) / 2)
            rates.append(100.0 * ok[inside].mean())
            counts.append(int(inside.sum()))
    return np.array(centres), np.array(rates), np.array(counts)


def domain_figure(rows: list[dict], methods: Sequence[str], path: Path) -> Path:
    """Convergence rate against the start rotation angle and the start translation."""
    ran = [r for r in rows if r.get("status") in ("converged", "failed") and r.get("start_rotation_deg") is not None]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, key, label, scale in (
        (axes[0], "start_rotation_deg", "start rotation angle (deg)", 1.0),
        (axes[1], "start_translation_m", "start translation (mm)", 1000.0),
    ):
        values = [float(r[key]) for r in ran]
        hi = max(values) if values else 1.0
        edges = np.linspace(0.0, hi if hi > 0 else 1.0, 9)
        for method in methods:
            mine = [r for r in ran if r.get("method") == method]
            if not mine:
                continue
            c, rate, n = _rate_curve(mine, key, edges)
            ax.plot(c * scale, rate, "o-", color=_COLOURS.get(method), label=f"{method} ({len(mine)} runs)")
            for xi, yi, ni in zip(c * scale, rate, n):
                ax.annotate(str(ni), (xi, yi), textcoords="offset points", xytext=(0, 5), fontsize=6,
                            ha="center", color=_COLOURS.get(method))
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("converged (%)")
    axes[0].set_ylim(-5, 108)
    axes[1].legend(loc="lower left", fontsize=8)
    fig.suptitle("Convergence domain (runs per bin annotated; refused starts left out)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def path_ratio_figure(rows: list[dict], methods: Sequence[str], path: Path) -> Path:
    """Distributions (empirical CDFs) of the converged runs' tool and camera path ratios."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, key, label in ((axes[0], "ee_path_ratio", "tool path / straight line"),
                           (axes[1], "camera_path_ratio", "camera path / straight line")):
        any_data = False
        for method in methods:
            values = np.sort([float(r[key]) for r in rows if r.get("method") == method
                              and r.get("status") == "converged" and r.get(key) is not None
                              and math.isfinite(float(r[key]))])
            if values.size == 0:
                continue
            any_data = True
            ax.step(values, np.arange(1, values.size + 1) / values.size * 100.0, where="post",
                    color=_COLOURS.get(method), label=f"{method} (median {np.median(values):.3f})")
        if any_data:
            ax.set_xscale("log")
            ax.legend(loc="lower right", fontsize=8)
        else:
            ax.text(0.5, 0.5, "no converged run", transform=ax.transAxes, ha="center", va="center")
        ax.set_xlabel(label + " (log)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("converged runs at or below (%)")
    fig.suptitle("Path ratios of the converged runs")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_sweep_figures(rows: list[dict], out: Path, methods: Sequence[str]) -> list[Path]:
    """domain.png and path_ratios.png in ``out``."""
    return [domain_figure(rows, methods, out / "domain.png"), path_ratio_figure(rows, methods, out / "path_ratios.png")]
