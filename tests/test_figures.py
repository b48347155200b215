"""The run figures (uvs.figures) on a synthetic run log: no simulation.

Each PNG must decode, have its figure's pixel size and not be blank; and what is
drawn must be the data: the plotted lines (intercepted before the figure is
closed) equal the log's series, computed here independently, and two different
logs give different images.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pydrake.math import RigidTransform, RotationMatrix  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

from uvs import figures  # noqa: E402
from uvs.diagrams.runner import RunLog  # noqa: E402
from uvs.systems.phase import Phase  # noqa: E402

WIDTH, HEIGHT = 640, 480
NUM_MARKS, NUM_FEATURES = 4, 6
# The phase layout of the synthetic run: (phase, samples).
LAYOUT = ((Phase.TEACH, 2), (Phase.PROBE, 12), (Phase.PLAN, 2), (Phase.TRACK, 36), (Phase.SETTLE, 12), (Phase.DONE, 6))
FIRST_PLAN = 14  # the first PLAN sample: the servo segment starts one sample earlier
T = sum(n for _, n in LAYOUT)
# (figure file, figsize in inches) at the 110 dpi figures.py saves with.
PNGS = {"image_trajectories.png": (8.0, 6.2), "paths_3d.png": (8.0, 6.5), "errors.png": (8.0, 7.0)}
DPI = 110


def _pose(R: np.ndarray, p: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(R), np.asarray(p, dtype=float))


def synthetic_run(seed: int, converged: bool = True):
    """A run log, its scenario and result stand-ins, with known series.

    Features move from a random start towards random desired pixels (feature 1
    invalid, NaN, for the first 3 samples); the tool moves along a straight line
    and a slerp to its goal, the camera rides on it.
    """
    rng = np.random.default_rng(seed)
    phase = np.concatenate([np.full(n, float(ph)) for ph, n in LAYOUT])
    t = 0.05 * np.arange(T)
    desired = rng.uniform([80.0, 60.0], [WIDTH - 80.0, HEIGHT - 60.0], size=(NUM_FEATURES, 2))
    start = desired + rng.normal(scale=60.0, size=desired.shape)
    alpha = np.clip((np.arange(T) - FIRST_PLAN) / (T - FIRST_PLAN - 10), 0.0, 1.0)
    reference = start + alpha[:, None, None] * (desired - start)
    features = reference + rng.normal(scale=2.0, size=reference.shape)
    features[:FIRST_PLAN] += rng.normal(scale=5.0, size=(FIRST_PLAN, NUM_FEATURES, 2))  # probing wiggles
    valid = np.ones((T, NUM_FEATURES), dtype=bool)
    valid[:3, 1] = False
    features[:3, 1] = np.nan
    error = np.sqrt(np.nanmean(np.sum((features - reference) ** 2, axis=2), axis=1)) + 0.1
    R0, R1 = Rotation.random(2, random_state=seed)
    p0, p1 = rng.uniform(-0.5, 0.5, size=3) + [0.0, 0.0, 1.0], rng.uniform(-0.5, 0.5, size=3) + [0.0, 0.0, 1.0]
    beta = np.clip((np.arange(T) - FIRST_PLAN) / (T - FIRST_PLAN - 6), 0.0, 1.0)
    R = Slerp([0.0, 1.0], Rotation.concatenate([R0, R1]))(beta).as_matrix()
    p = (1 - beta)[:, None] * p0 + beta[:, None] * p1
    X_FC = _pose(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [0.05, 0.0, 0.1])
    X_WF = [_pose(R[k], p[k]) for k in range(T)]
    X_WC = [X @ X_FC for X in X_WF]
    zeros = np.zeros((T, 6))
    log = RunLog(t=t, q=zeros, v=zeros, features=features, feature_valid=valid, reference=reference, phase=phase,
                 error_rms_px=error, command=zeros, X_WF=X_WF, X_WC=X_WC)
    X_WF1 = _pose(R1.as_matrix(), p1)
    scenario = SimpleNamespace(
        name="synthetic",
        camera=SimpleNamespace(width=WIDTH, height=HEIGHT),
        X_WF_desired=lambda: X_WF1,
        X_WC_desired=lambda: X_WF1 @ X_FC,
    )
    report = {"method": "ibuvs-c", "converged": converged, "failure": None if converged else "timeout after 6.0 s"}
    result = SimpleNamespace(
        log=log,
        report=report,
        loop=SimpleNamespace(
            taught_servo_features=SimpleNamespace(points=desired),
            taught_features=SimpleNamespace(num_points=NUM_MARKS),
        ),
    )
    return result, scenario


def render(seed: int, out: Path, converged: bool = True):
    """write_run_figures on a synthetic run; returns (result, scenario, paths, {file name: Figure})."""
    result, scenario = synthetic_run(seed, converged)
    captured = []
    with pytest.MonkeyPatch.context() as mp:
        # Keep each figure open (figures.py closes it right after saving) to read what it drew.
        mp.setattr(figures.plt, "close", lambda fig=None: captured.append(fig))
        paths = figures.write_run_figures(result, scenario, out)
    return result, scenario, paths, dict(zip([p.name for p in paths], captured))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    # Same scenario name and outcome, so the titles match: only the data differ.
    a = render(1, tmp_path_factory.mktemp("run1"))
    b = render(2, tmp_path_factory.mktemp("run2"))
    yield a, b
    for run in (a, b):
        for fig in run[3].values():
            matplotlib.pyplot.close(fig)


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.allclose(a, b, rtol=0.0, atol=1e-9, equal_nan=True)


def _has_line(ax, x, y) -> bool:
    return any(_same(line.get_xdata(), x) and _same(line.get_ydata(), y) for line in ax.get_lines())


def test_three_pngs_that_decode_at_their_figure_size_and_are_not_blank(runs) -> None:
    for _, _, paths, figs in runs:
        assert [p.name for p in paths] == list(PNGS) and set(figs) == set(PNGS)
        for path in paths:
            img = mpimg.imread(path)
            w, h = PNGS[path.name]
            assert img.shape[:2] == (round(h * DPI), round(w * DPI)), path.name
            assert img.shape[2] in (3, 4) and img.dtype == np.float32
            grey = img[..., :3].mean(axis=2)
            assert grey.std() > 0.05, f"{path.name} is blank"
            assert np.mean(grey < 0.9) > 0.01, f"{path.name} has almost nothing drawn"


def test_different_runs_give_different_images(runs) -> None:
    (_, _, paths_a, _), (_, _, paths_b, _) = runs
    for a, b in zip(paths_a, paths_b):
        ia, ib = mpimg.imread(a), mpimg.imread(b)
        assert ia.shape == ib.shape
        assert np.mean(np.abs(ia - ib).max(axis=2) > 0.1) > 0.002, a.name


def test_image_plane_figure_draws_the_feature_paths(runs) -> None:
    for result, scenario, _, figs in runs:
        log, desired = result.log, result.loop.taught_servo_features.points
        (ax,) = figs["image_trajectories.png"].axes
        servo = np.arange(FIRST_PLAN - 1, T)  # from the last probe sample to the end (no refinement)
        track = np.flatnonzero(log.phase == float(Phase.TRACK))
        stars = [line for line in ax.get_lines() if line.get_marker() == "*"]
        assert len(stars) == NUM_FEATURES
        for i in range(NUM_FEATURES):
            assert _has_line(ax, log.features[:, i, 0], log.features[:, i, 1]), f"whole path of feature {i}"
            assert _has_line(ax, log.features[servo, i, 0], log.features[servo, i, 1]), f"servo path of {i}"
            assert _has_line(ax, log.reference[track, i, 0], log.reference[track, i, 1]), f"plan of {i}"
            first = 3 if i == 1 else 0  # the first valid sample is where the start marker goes
            assert _has_line(ax, [log.features[first, i, 0]], [log.features[first, i, 1]]), f"start of {i}"
            assert _same(stars[i].get_xydata(), desired[i : i + 1])
        labels = sorted(t.get_text() for t in ax.texts)
        assert labels == sorted([f"P{i}" for i in range(NUM_MARKS)] + [f"E{j}" for j in range(NUM_FEATURES - NUM_MARKS)])
        assert ax.get_xlim() == (0.0, WIDTH) and ax.get_ylim() == (HEIGHT, 0.0)
        assert ax.get_title().startswith("synthetic / ibuvs-c: converged\n")


def test_3d_figure_draws_the_tool_and_camera_paths(runs) -> None:
    for result, scenario, _, figs in runs:
        log = result.log
        (ax,) = figs["paths_3d.png"].axes
        lines = [np.array(line.get_data_3d()).T for line in ax.get_lines()]
        servo = np.arange(FIRST_PLAN - 1, T)
        for poses, goal in ((log.X_WF, scenario.X_WF_desired()), (log.X_WC, scenario.X_WC_desired())):
            p = np.array([X.translation() for X in poses])
            assert any(_same(line, p) for line in lines), "whole path"
            assert any(_same(line, p[servo]) for line in lines), "servo path"
            assert any(_same(line, [p[servo[0]], goal.translation()]) for line in lines), "straight line to goal"


def test_error_figure_draws_the_errors_against_time(runs) -> None:
    for result, scenario, _, figs in runs:
        log = result.log
        axes = figs["errors.png"].axes
        assert len(axes) == 3
        p1, R1 = scenario.X_WF_desired().translation(), scenario.X_WF_desired().rotation().matrix()
        trans_mm = np.array([1000.0 * np.linalg.norm(X.translation() - p1) for X in log.X_WF])
        rot_deg = np.array([np.degrees(Rotation.from_matrix(X.rotation().matrix().T @ R1).magnitude()) for X in log.X_WF])
        for ax, y in zip(axes, (log.error_rms_px, trans_mm, rot_deg)):
            assert ax.get_yscale() == "log"
            (line,) = ax.get_lines()
            assert _same(line.get_xdata(), log.t)
            np.testing.assert_allclose(line.get_ydata(), np.maximum(y, 1e-6), rtol=1e-6, atol=1e-9)
            # One shaded span per phase run, covering the run.
            spans = sorted((p.get_x(), p.get_x() + p.get_width()) for p in ax.patches)
            assert len(spans) == len(LAYOUT)
            assert spans[0][0] == pytest.approx(log.t[0]) and spans[-1][1] == pytest.approx(log.t[-1])


def test_the_error_figure_shows_each_injected_fault_where_it_acted(tmp_path: Path) -> None:
    result, scenario = synthetic_run(5)
    t_end = float(result.log.t[-1])
    result.report["faults"] = [
        {"kind": "occlude", "features": ["dot_2"], "phase": "track", "start_s": 0.5, "end_s": 1.5},
        {"kind": "outlier", "features": ["dot_1"], "phase": "track", "start_s": 2.0, "end_s": None},  # to the end
        {"kind": "push", "features": [], "phase": "track", "start_s": 1.0, "end_s": 1.0},
        {"kind": "freeze_frames", "features": [], "phase": "refine", "start_s": None, "end_s": None},  # never acted
    ]
    captured = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures.plt, "close", lambda fig=None: captured.append(fig))
        figures.write_run_figures(result, scenario, tmp_path)
    fig = captured[-1]
    try:
        for k, ax in enumerate(fig.axes):
            hatched = sorted((p.get_x(), p.get_x() + p.get_width()) for p in ax.patches if p.get_hatch())
            assert hatched == [pytest.approx((0.5, 1.5)), pytest.approx((2.0, t_end))]
            assert any(_same(line.get_xdata(), [1.0, 1.0]) for line in ax.get_lines())
            names = [text.get_text() for text in ax.texts if text.get_color() == "tab:red"]
            assert names == (["occlude dot_2", "outlier dot_1", "push"] if k == 0 else [])
    finally:
        matplotlib.pyplot.close(fig)


def test_the_title_says_how_the_run_ended(tmp_path: Path, monkeypatch) -> None:
    titles = []  # record what each figure would be titled, draw nothing
    monkeypatch.setattr(figures, "image_trajectories", lambda log, desired, size, path, title, n: titles.append(title))
    monkeypatch.setattr(figures, "paths_3d", lambda log, X_WF1, X_WC1, path, title: titles.append(title))
    monkeypatch.setattr(figures, "errors_over_time", lambda log, X_WF1, path, title, faults: titles.append(title))
    result, scenario = synthetic_run(4, converged=False)
    figures.write_run_figures(result, scenario, tmp_path)
    assert titles == ["synthetic / ibuvs-c: not converged (timeout after 6.0 s)"] * 3


def test_an_empty_log_writes_no_figure(tmp_path: Path) -> None:
    result, scenario = synthetic_run(3)
    empty = np.zeros((0,))
    result.log = RunLog(t=empty, q=np.zeros((0, 6)), v=np.zeros((0, 6)), features=np.zeros((0, NUM_FEATURES, 2)),
                        feature_valid=np.zeros((0, NUM_FEATURES), bool), reference=np.zeros((0, NUM_FEATURES, 2)),
                        phase=empty, error_rms_px=empty, command=np.zeros((0, 6)))
    assert figures.write_run_figures(result, scenario, tmp_path / "figs") == []
    assert not list((tmp_path / "figs").glob("*.png"))
