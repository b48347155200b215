"""Injected faults (simulator side) and what the servo does about them, end to end in
fast mode, against the simulator's ground truth."""

from __future__ import annotations


import numpy as np
import pytest

from kinematic_world import KinematicWorld
from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.fault_injector import apply_faults
from uvs.diagrams.runner import run_servo_task
from uvs.diagrams.scenario import FaultConfig, load_scenario, scenario_from_mapping
from uvs.systems.feature_gate import homography_outliers
from uvs.systems.features import ImageFeatures


def with_faults(name: str, faults: list[dict]):
    data = load_scenario(name).to_mapping()
    data["faults"] = faults
    return scenario_from_mapping(data, name=name)


@pytest.mark.parametrize(
    "fault, field",
    [
        ({"kind": "smash"}, "faults[0].kind"),
        ({"kind": "occlude"}, "faults[0].features"),
        ({"kind": "occlude", "features": ["dot_12"]}, "faults[0].features"),
        ({"kind": "occlude", "features": ["P3"]}, "faults[0].features"),
        ({"kind": "outlier", "features": ["dot_1"]}, "faults[0].offset_px"),
        ({"kind": "push", "joint_offsets_deg": [1, 2]}, "faults[0].joint_offsets_deg"),
        ({"kind": "freeze_frames", "phase": "lunch"}, "faults[0].phase"),
        ({"kind": "freeze_frames", "duration_s": 0}, "faults[0].duration_s"),
        ({"kind": "occlude", "features": ["dot_1"], "colour": "red"}, "faults[0].colour"),
    ],
)
def test_bad_faults_are_refused_naming_the_field(fault, field):
    with pytest.raises(ConfigError) as err:
        with_faults("case1", [fault])
    assert str(err.value).startswith(field), str(err.value)


def _plane(seed: int):
    rng = np.random.default_rng(seed)
    taught = rng.uniform(100, 540, (8, 2))
    H = np.array([[1.0 + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, 30)],
                  [rng.normal(0, 0.1), 1.0 + rng.normal(0, 0.1), rng.normal(0, 30)],
                  [rng.normal(0, 2e-4), rng.normal(0, 2e-4), 1.0]])
    current = np.column_stack([taught, np.ones(8)]) @ H.T
    return taught, current[:, :2] / current[:, 2:3], rng


@pytest.mark.parametrize("seed", range(12))
def test_one_or_two_outliers_of_10_to_50_px_are_found_and_noise_is_not(seed):
    taught, current, rng = _plane(seed)
    noisy = current + rng.normal(0, 0.5, current.shape)
    outlier, _ = homography_outliers(noisy, np.ones(8, bool), taught, 4.0, 2)
    assert not outlier.any()  # 0.5 px noise is no outlier
    bad = rng.choice(8, size=int(rng.integers(1, 3)), replace=False)
    shifted = noisy.copy()
    for i in bad:
        angle = rng.uniform(0, 2 * np.pi)
        shifted[i] += rng.uniform(10, 50) * np.array([np.cos(angle), np.sin(angle)])
    outlier, residual = homography_outliers(shifted, np.ones(8, bool), taught, 4.0, 2)
    assert set(np.flatnonzero(outlier)) == set(bad)
    assert np.all(residual[bad] > 8.0)


@pytest.mark.parametrize("name", ["case1", "case2"])
@pytest.mark.parametrize("seed", range(6))
def test_two_marks_displaced_alike_are_the_outliers_not_an_innocent_one(name, seed):
    """Found by the faults study (faults_0058): P3 and P4 shifted by the same 16 px bent the
    fit of the others so that dropping P7 alone passed; P7 was rejected, P3 and P4 kept.
    The target's own marks, seen from the start and the taught pose of a case, 0.3 px
    noise, two of them shifted alike by 10-20 px."""
    world = KinematicWorld.of(name)
    rng = np.random.default_rng(seed)
    taught = world.features(world.desired_q).points
    current = world.features(world.start_q).points + rng.normal(0, 0.3, (8, 2))
    pair = rng.choice(8, size=2, replace=False)
    angle = rng.uniform(0, 2 * np.pi)
    current[pair] += rng.uniform(10, 20) * np.array([np.cos(angle), np.sin(angle)])
    outlier, residual = homography_outliers(current, np.ones(8, bool), taught, 4.0, 2)
    assert set(np.flatnonzero(outlier)) == set(pair)


@pytest.mark.parametrize("seed", range(30))
def test_one_outlier_among_noisy_marks_costs_no_innocent_mark(seed):
    """Review finding: with one real outlier dropped, the best 2-mark drop could halve the
    noise-level RMS by chance and reject an innocent mark too (36-45 of 150 frames)."""
    taught, current, rng = _plane(seed)
    noisy = current + rng.normal(0, rng.choice([0.02, 0.1, 0.5]), current.shape)
    bad = int(rng.integers(8))
    angle = rng.uniform(0, 2 * np.pi)
    noisy[bad] += rng.uniform(6, 50) * np.array([np.cos(angle), np.sin(angle)])
    outlier, _ = homography_outliers(noisy, np.ones(8, bool), taught, 4.0, 2)
    assert list(np.flatnonzero(outlier)) == [bad]


def test_detection_noise_alone_rarely_costs_a_mark_even_on_a_small_target():
    """Case I/II's marks span only ~90 px of the image: six of them bend a homography enough to
    put an innocent seventh 5-8 px off at 1.0 px of noise, and a fixed 4 px test dropped marks in
    12.8 % of frames (Case I), which stopped every run at the start. Judged against the kept
    marks' own scatter (F test, p = 1e-3): at most 4 of 120 frames lose a mark at 1.0 px, none
    at 0.5 px, and a 20 px outlier is still found in 95 % of 0.5 px frames."""
    world = KinematicWorld.of("case1")
    rng = np.random.default_rng(5)
    taught = world.features(world.desired_q).points
    start = world.features(world.start_q).points
    frames = {0.5: 0, 1.0: 0}
    found = 0
    for _ in range(120):
        for sigma in frames:
            outlier, _ = homography_outliers(start + rng.normal(0, sigma, start.shape), np.ones(8, bool), taught,
                                             4.0, 2)
            frames[sigma] += bool(outlier.any())
        shifted = start + rng.normal(0, 0.5, start.shape)
        angle = rng.uniform(0, 2 * np.pi)
        shifted[3] += 20.0 * np.array([np.cos(angle), np.sin(angle)])
        outlier, _ = homography_outliers(shifted, np.ones(8, bool), taught, 4.0, 2)
        found += list(np.flatnonzero(outlier)) == [3]
    assert frames[0.5] == 0 and frames[1.0] <= 4, frames
    assert found >= 114, found


def test_with_no_consensus_nothing_is_rejected():
    taught, current, _ = _plane(3)
    broken = current.copy()
    broken[:4] += 40.0  # half the marks moved alike: no 5 agree on one homography
    outlier, _ = homography_outliers(broken, np.ones(8, bool), taught, 4.0, 2)
    assert not outlier.any()


def test_occlusion_and_outlier_act_on_the_named_marks_only():
    f = ImageFeatures(np.arange(16.0).reshape(8, 2), np.ones(8, bool), np.ones((3, 2, 2)), np.ones(3, bool),
                      np.array([0, 0, 1]), (640, 480))
    occlude = FaultConfig("occlude", ("dot_1",))
    outlier = FaultConfig("outlier", ("dot_3",), offset_px=(5.0, -2.0))
    rows = ((np.array([1]), np.array([2])), (np.array([3]), np.array([], dtype=int)))
    out = apply_faults(f, (occlude, outlier), (True, True), rows)
    assert list(np.flatnonzero(~out.point_valid)) == [1] and not out.segment_valid[2]
    np.testing.assert_allclose(out.points[3], f.points[3] + [5.0, -2.0])
    same = [i for i in range(8) if i not in (1, 3)]
    np.testing.assert_array_equal(out.points[same], f.points[same])
    idle = apply_faults(f, (occlude, outlier), (False, False), rows)
    np.testing.assert_array_equal(idle.points, f.points)


def _run(name: str, method: str, faults: list[dict]):
    # At no time does the arm move faster than its limits, commanded or measured: checked on
    # this run's log by tests/conftest.py (as on every run of the suite).
    result = run_servo_task(with_faults(name, faults), method, camera="ideal", arm="kinematic")
    return result.report


def test_a_lasting_30px_outlier_is_rejected_and_the_run_converges():
    """The defect: P2 detected 30 px off from early in TRACK to the end (Case II, IBUVS-R)
    swung the tool 1.9 m; now it is rejected, said, and the task ends at the taught pose."""
    r = _run("case2", "ibuvs-r", [{"kind": "outlier", "features": ["dot_2"], "offset_px": [30, 0],
                                   "phase": "track", "after_s": 1.0}])
    assert r["converged"], r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["ee_path_ratio"] <= 1.02
    assert any("outlier rejected: P2" in e for e in r["events"]), r["events"]
    (fault,) = r["faults"]
    phases = list(r["phase_durations_s"].items())
    track_start = sum(d for name, d in phases[: [name for name, _ in phases].index("track")])
    assert fault["kind"] == "outlier" and fault["start_s"] == pytest.approx(track_start + 1.0, abs=0.06)
    assert fault["end_s"] == pytest.approx(r["sim_time_s"], abs=0.06)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, method, faults",
    [
        ("case2", "ibuvs-r", [{"kind": "outlier", "features": ["dot_2", "dot_5"], "offset_px": [25, -18],
                               "phase": "track", "after_s": 0.5, "duration_s": 2.0}]),
        ("case1", "ibuvs-c", [{"kind": "occlude", "features": ["dot_2", "dot_5", "edge_0_0", "edge_1_1"],
                               "phase": "track", "after_s": 1.0, "duration_s": 3.0}]),
    ],
    ids=["two-outliers", "occlude-2-marks-2-edges"],
)
def test_the_servo_rides_through_faults_and_converges(name, method, faults):
    r = _run(name, method, faults)
    assert r["converged"], r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    assert all(f["start_s"] is not None for f in r["faults"])  # every fault acted


def _window(log, start: float, end: float) -> np.ndarray:
    return (log.t >= start) & (log.t < end)


def test_too_few_marks_hold_the_arm_still_until_they_return_or_the_wait_ends():
    """4 of 8 marks hidden (the servo needs 5): the arm holds still; they come back after
    1 s: it resumes with a re-plan and ends at the taught pose; they stay away: it stops
    after lost_hold_s naming them."""
    occlude = {"kind": "occlude", "features": ["dot_0", "dot_1", "dot_2", "dot_3"], "phase": "track", "after_s": 1.0}
    result = run_servo_task(with_faults("case1", [dict(occlude, duration_s=1.0)]), "ibuvs-c", camera="ideal",
                            arm="kinematic")
    r, log = result.report, result.log
    assert r["converged"], r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    (fault,) = r["faults"]
    held = [e for e in r["events"] if "holding still: only 4 marks seen" in e]
    assert held and any("resuming after holding still" in e for e in r["events"]), r["events"]
    assert any("the plan went on while the arm held still" in e for e in r["events"])
    assert any("P0, P1, P2, P3 seen again (8 marks seen)" in e for e in r["events"])
    hold_start = float(held[0].split("s ", 1)[0])
    assert fault["start_s"] <= hold_start <= fault["start_s"] + 0.2
    # Between the hold and the marks' return the arm stands still (the truth: joint speeds).
    still = _window(log, hold_start + 0.1, fault["end_s"])
    assert still.any() and np.all(np.abs(log.v[still]) < 1e-6)

    r = _run("case1", "ibuvs-c", [occlude])
    assert not r["converged"]
    assert r["failure"].startswith("features lost: P0, P1, P2, P3 (only 4 marks seen for 3.0 s"), r["failure"]


def test_frozen_frames_are_found_ridden_through_when_short_and_stop_the_arm_when_long():
    freeze = {"kind": "freeze_frames", "phase": "track", "after_s": 1.0}
    r = _run("case1", "ibuvs-r", [dict(freeze, duration_s=0.5)])
    assert r["converged"], r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    assert any("no new camera frame" in e for e in r["events"]), r["events"]
    assert any("a new camera frame after" in e for e in r["events"])
    r = _run("case1", "ibuvs-r", [dict(freeze, duration_s=3.0)])
    assert not r["converged"] and r["failure"].startswith("camera frozen: no new frame for 1.0"), r["failure"]
    (fault,) = r["faults"]
    assert fault["start_s"] + 1.0 <= r["sim_time_s"] <= fault["start_s"] + 1.5


def test_a_push_during_track_is_noticed_and_re_planned_from_the_current_image():
    r = _run("case1", "ibuvs-r", [{"kind": "push", "joint_offsets_deg": [0, 3, -3, 0, 0, 0], "phase": "track",
                                   "after_s": 2.0}])
    assert r["converged"], r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    assert any("px off the plan" in e for e in r["events"]), r["events"]


def test_rig_edges_lost_and_back_and_a_skipped_refine_are_said():
    r = _run("case1", "ibuvs-c", [{"kind": "occlude", "features": ["edge_0_0", "edge_1_1"], "phase": "track",
                                   "after_s": 1.0, "duration_s": 2.0}])
    assert r["converged"], r["failure"]
    assert any("rig edge(s) E0, E3 not seen (10 of 12 seen)" in e for e in r["events"]), r["events"]
    assert any("rig edge(s) E0, E3 seen again" in e for e in r["events"])
    data = load_scenario("case1").to_mapping()
    data["servo"]["supervisor"]["refine_cycles"] = 0
    quick = run_servo_task(scenario_from_mapping(data, name="case1"), "ibuvs", camera="ideal", arm="kinematic").report
    assert any("REFINE skipped (refine_cycles is 0)" in e for e in quick["events"]), quick["events"]


def test_a_sweep_varies_faults_and_each_row_says_what_was_injected():
    from uvs.diagrams.sweep import run_case
    from uvs.diagrams.sweep_spec import spec_from_mapping, study_cases

    spec = spec_from_mapping({
        "methods": ["ibuvs-r"], "base": "case2", "samples": 1, "seed": 5,
        "vary": {"faults": [{"kind": "outlier", "features": {"choose": 1, "from": [f"dot_{i}" for i in range(8)]},
                             "offset_px": {"uniform": [20, 40]}, "phase": "track", "after_s": {"uniform": [0.5, 2]}}]},
    })
    cases, _ = study_cases(spec)
    for case in cases:
        row = run_case(case, "ibuvs-r", "ideal", "kinematic")
        assert row["status"] == "converged", row["failure"]
        assert row["final_translation_error_m"] <= 0.5e-3
        assert row["vary.fault0_features"] in [f"dot_{i}" for i in range(8)] and 20 <= row["vary.fault0_offset_px"] <= 40
        assert row["faults_acted"] == 1


def test_the_gate_reports_a_mark_the_taught_image_lacks_as_not_seen():
    """Hidden at the taught pose, P3 cannot be checked against the taught image and has no
    goal: the gate reports it not seen (NaN), while the others, true projections, pass."""
    from uvs.systems.feature_gate import FeatureGate, FeatureGateConfig

    world = KinematicWorld.of("case1")
    taught = world.features(world.desired_q)
    lacking = taught.point_valid.copy()
    lacking[3] = False
    # Whatever a detector left at an invalid place (here the true one) is not read.
    taught_lacking = ImageFeatures(taught.points, lacking, taught.segments, taught.segment_valid,
                                   taught.segment_direction, taught.image_size)
    seen = world.features(world.start_q)
    assert seen.point_valid.all()
    cases = [(taught, seen.point_valid, True), (taught_lacking, lacking, True),
             (taught_lacking, lacking, False)]  # no outlier test: still no goal for P3
    for given, expected, enabled in cases:
        gate = FeatureGate(given, FeatureGateConfig(enabled=enabled), 0.05)
        context = gate.CreateDefaultContext()
        gate.get_input_port().FixValue(context, seen)
        out = gate.get_output_port().Eval(context)
        assert out.point_valid.tolist() == expected.tolist()
        np.testing.assert_array_equal(out.points[expected], seen.points[expected])
        assert np.all(np.isnan(out.points[~expected]))
