"""The Supervisor's state machine, driven by an ideal kinematic world (ground-truth features)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from kinematic_world import KinematicWorld
from test_immutable import arrays_in_skipped_fields
from uvs.systems.camera_model import CameraModel
from uvs.systems.features import ImageFeatures
from pydrake.math import RigidTransform

from uvs.systems.jacobian_estimator import JacobianEstimate
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.supervision import (
    Motion,
    SupervisorConfig,
    SupervisorInputs,
    SupervisorLogic,
    SupervisorState,
    motion_command,
    probe_amplitudes_in_view,
    settle_test,
)

DT = 0.05


@dataclass(frozen=True)
class TrueJacobian:
    """What the Supervisor reads of a JacobianEstimate, filled with the truth."""

    J: np.ndarray
    initialized: bool = True
    condition_number: float = 10.0


@pytest.fixture(scope="module")
def world() -> KinematicWorld:
    return KinematicWorld.of("case2")


@pytest.fixture(scope="module")
def poses(world):
    return world.start_q, world.desired_q


def _inputs(world, q, t, v=None, error=math.inf, jac=None, plan_status=None, features=None, desired=None):
    return SupervisorInputs(
        t=t,
        features=features if features is not None else world.features(q),
        desired=desired if desired is not None else world.features(world.desired_q),
        q=q,
        v=np.zeros(6) if v is None else v,
        jacobian=jac if jac is not None else TrueJacobian(world.image_jacobian(q)),
        error_rms_px=error,
        plan_status=plan_status,
    )


def _run_until(logic, state, world, q, t, stop, max_steps=2000, jac=None, desired=None):
    """Steps the logic with exact kinematics until ``stop(state)``; returns (state, q, t, trace)."""
    trace = []
    for _ in range(max_steps):
        qdot = motion_command(state.motion, q, t, logic.kinematics, logic.config, DT)
        state = logic.step(state, _inputs(world, q, t, v=qdot, jac=jac, desired=desired))
        # The fields Immutable does not walk (declared scalar-only) hold no array in any state.
        assert not arrays_in_skipped_fields(state) and not arrays_in_skipped_fields(state.motion)
        trace.append((t, state.phase, q.copy()))
        if stop(state):
            return state, q, t, trace
        # The command after the update holds over the next period.
        qdot = motion_command(state.motion, q, t, logic.kinematics, logic.config, DT)
        q = q + qdot * DT
        t += DT
    raise AssertionError(f"did not stop within {max_steps} steps (phase {state.phase.name}, step {state.step})")


def _without(features, marks):
    valid = features.point_valid.copy()
    valid[list(marks)] = False
    return replace(features, points=np.where(valid[:, None], features.points, np.nan), point_valid=valid)


def test_teach_goes_on_without_a_mark_the_taught_image_lacks(world, poses):
    logic = SupervisorLogic("ibuvs", world.kinematics, SupervisorConfig(), DT)
    desired = _without(world.features(poses[1]), [3])
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0, desired=desired))
    assert state.phase == Phase.PROBE
    assert any("P3 not seen in the taught image: the task goes on with 7 marks" in e for e in state.events)
    # The start image need not see it either; it must see every mark the taught image has.
    start = _without(world.features(poses[0]), [3])
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0, desired=desired, features=start))
    assert state.phase == Phase.PROBE
    start = _without(world.features(poses[0]), [5])
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0, desired=desired, features=start))
    assert state.phase == Phase.FAILED and state.reason.endswith("the start image misses P5")


def test_teach_refuses_a_taught_image_with_fewer_marks_than_the_servo_needs(world, poses):
    logic = SupervisorLogic("ibuvs", world.kinematics, SupervisorConfig(min_visible_points=5), DT)
    desired = _without(world.features(poses[1]), [1, 3, 4, 6])
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0, desired=desired))
    assert state.phase == Phase.FAILED
    assert "taught image misses P1, P3, P4, P6 (only 4 marks seen; the servo needs 5)" in state.reason


def test_probe_moves_each_joint_out_and_back(world, poses):
    config = SupervisorConfig(probe_step_deg=1.5, probe_leg_s=0.5)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    q0 = poses[0].copy()
    state, q, t, trace = _run_until(logic, logic.initial_state(), world, q0, 0.0, lambda s: s.phase != Phase.PROBE
                                    and s.phase != Phase.TEACH)
    assert state.phase == Phase.TRACK  # ibuvs goes straight to the servo law
    qs = np.array([x[2] for x in trace])
    excursion = np.max(np.abs(qs - q0), axis=0)
    # Each joint went out by the probe step and came back; the zero-order hold of the
    # command over 10 steps per leg overshoots the sine profile by a few percent.
    np.testing.assert_allclose(excursion, np.radians(1.5), rtol=0.1)
    # Back at rest within return_tol_rad (the proportional move's tail below the rest speed
    # is 4e-4 rad at the defaults), and promptly.
    np.testing.assert_allclose(q, q0, atol=config.return_tol_rad)
    assert 6 * 0.5 <= t <= 6 * 0.5 + 0.5  # six legs, then the return to rest


class ModelRmsJacobian:
    """A JacobianEstimate whose camera model reprojects at ``box[0]`` px (a test may move it)."""

    def __init__(self, J: np.ndarray, box: list) -> None:
        self.J, self.initialized, self.condition_number, self._box = J, True, 10.0, box

    @property
    def model_rms_px(self) -> float:
        return self._box[0]


@pytest.mark.parametrize("method", ["ibuvs-c", "ibuvs-r"])
@pytest.mark.parametrize("rms_px, scale", [(0.01, 1.0), (0.3, 6.0 / 1.5), (0.6, 6.0 / 1.5), (3.0, 6.0 / 1.5)])
def test_a_probe_whose_model_reprojects_at_the_detector_noise_is_repeated_larger_once(world, poses, method, rms_px,
                                                                                     scale):
    """Under detector noise (the probe's camera model reprojects at 0.3, 0.6 or 3 px, above
    probe_noise_px 0.25 px) the probe is repeated before calibrating or planning at
    probe_max_step_deg (6 deg), once, from the start; a noise-free probe (0.01 px) goes on."""
    config = SupervisorConfig(probe_step_deg=1.5, probe_leg_s=0.3)
    assert config.probe_noise_px == 0.25 and config.probe_max_step_deg == 6.0  # the product defaults
    logic = SupervisorLogic(method, world.kinematics, config, DT)
    q0 = poses[0].copy()
    jac = ModelRmsJacobian(world.image_jacobian(q0), [rms_px])

    def servoing_next(s):  # IBUVS-C asks for its plan, IBUVS-R starts its first calibration rotation
        return s.phase == Phase.FAILED or s.plan_request >= 1 or (s.phase == Phase.CALIBRATE and s.step != "wait_jacobian")

    state, q, t, trace = _run_until(logic, logic.initial_state(), world, q0, 0.0, servoing_next, jac=jac)
    assert state.phase != Phase.FAILED, state.reason
    probes = [name for name, _ in state.history if name == "probe"]
    assert len(probes) == (1 if scale == 1.0 else 2)
    qs = np.array([x[2] for x in trace])
    np.testing.assert_allclose(np.max(np.abs(qs - q0), axis=0), np.radians(1.5 * scale), rtol=0.1)
    repeated = [e for e in state.events if "probe repeated" in e]
    if scale == 1.0:
        assert not repeated
    else:
        assert len(repeated) == 1 and f"{1.5 * scale:.1f} deg" in repeated[0] and f"{rms_px:.2f} px" in repeated[0]
        assert state.probe_scale == pytest.approx(scale)
    np.testing.assert_allclose(q, q0, atol=1e-3)  # the servo starts from where it started


@dataclass(frozen=True)
class UnfittedModelJacobian:
    """A JacobianEstimate of method "model" whose fit to the probe failed: J from the probe alone."""

    J: np.ndarray
    initialized: bool = True
    condition_number: float = 10.0
    method: str = "model"
    source: str = "broyden"
    model_fits: int = 0  # its initialisation failed ("the points come out behind the camera"); 1: a refit refused
    model_rms_px: float = math.nan
    model_status: str = "model fallback: the fitted camera puts a fixed point behind it"


@pytest.mark.parametrize("method", ["ibuvs-c", "ibuvs-r"])
def test_a_probe_whose_model_could_not_be_fitted_is_repeated_at_the_largest_amplitude(world, poses, method):
    """No camera model (its fit to the probe failed, so no reprojection RMS either): the probe is
    repeated once at probe_max_step_deg, saying why (measured: IBUVS-C on a random start at
    0.5 px crawled from re-plan to re-plan until the time limit on the probe's J alone)."""
    config = SupervisorConfig(probe_step_deg=1.5, probe_leg_s=0.3)
    logic = SupervisorLogic(method, world.kinematics, config, DT)
    q0 = poses[0].copy()
    jac = UnfittedModelJacobian(world.image_jacobian(q0))

    def servoing_next(s):
        return s.phase == Phase.FAILED or s.plan_request >= 1 or (s.phase == Phase.CALIBRATE and s.step != "wait_jacobian")

    state, q, t, trace = _run_until(logic, logic.initial_state(), world, q0, 0.0, servoing_next, jac=jac)
    assert state.phase != Phase.FAILED, state.reason
    assert [name for name, _ in state.history].count("probe") == 2
    repeated = [e for e in state.events if "probe repeated" in e]
    assert len(repeated) == 1 and "could not be initialised" in repeated[0] and "fixed point behind it" in repeated[0]
    qs = np.array([x[2] for x in trace])
    np.testing.assert_allclose(np.max(np.abs(qs - q0), axis=0), np.radians(6.0), rtol=0.1)
    # A fitted model reprojecting within the noise threshold does not repeat it.
    fitted = replace(jac, source="model", model_status="", model_rms_px=0.01)
    state, *_ = _run_until(logic, logic.initial_state(), world, q0.copy(), 0.0, servoing_next, jac=fitted)
    assert [name for name, _ in state.history].count("probe") == 1


def test_the_repeated_probe_turns_each_joint_to_the_side_and_by_the_amount_that_keeps_the_marks_in_view():
    size, margin = (640, 480), 15.0
    p = np.array([[600.0, 240.0], [300.0, 240.0]])  # one mark 40 px from the right border
    J = np.zeros((4, 1))
    J[0::2, 0] = 100.0  # the joint moves both marks right, 100 px/rad
    up, down = np.array([1.0]), np.array([1.0])
    one = lambda wanted, least=0.01, up=up, down=down: float(probe_amplitudes_in_view(  # noqa: E731
        p, np.ones(2, bool), J, size, margin, wanted, least, up, down)[0])
    assert one(0.1) == pytest.approx(0.1)  # room on either side: as asked, the first side
    assert one(0.5) == pytest.approx(-0.5)  # rightwards only 0.25 rad keep P0 in: it turns the other way
    assert one(0.5, down=np.array([0.3])) == pytest.approx(-0.3)  # the joint limit caps that side
    assert one(0.5, down=np.array([0.1])) == pytest.approx(0.25)  # ... below the view's cap on the other
    assert one(0.5, least=0.4, down=np.array([0.1])) == pytest.approx(0.4)  # never below the first probe's
    # No room in view either way (a mark whose rows J does not know): the side whose joint has room.
    unknown = J.copy()
    unknown[0, 0] = np.nan
    a = probe_amplitudes_in_view(p, np.ones(2, bool), unknown, size, margin, 0.5, 0.05, np.array([0.0]), np.array([1.0]))
    assert a[0] == pytest.approx(-0.05)
    # Property: an amplitude above the least keeps every predicted mark the margin inside.
    rng = np.random.default_rng(3)
    for _ in range(200):
        pts = rng.uniform([20, 20], [620, 460], size=(8, 2))
        Jr = rng.normal(scale=300.0, size=(16, 6))
        a = probe_amplitudes_in_view(pts, np.ones(8, bool), Jr, size, margin, 0.1, 0.02, np.full(6, 0.5), np.full(6, 0.05))
        assert np.all(np.abs(a) <= 0.1 + 1e-12) and np.all(a <= 0.5) and np.all(a >= -0.05 - 1e-12)
        for j in np.flatnonzero(np.abs(a) > 0.02 + 1e-12):
            moved = pts + a[j] * Jr[:, j].reshape(8, 2)
            assert np.all(moved >= margin - 1e-9) and np.all(moved <= np.array(size) - margin + 1e-9)


def test_ibuvs_r_repeats_its_probe_only_before_calibrating_and_waits_for_the_new_fit(world, poses):
    """IBUVS-R: a model that is good after the probe (0.1 px) but worse with the calibration
    rotations' samples (0.6 px, e.g. the rig edges) does not repeat the probe when planning
    (that would discard the rotations); a repeated probe waits two ticks in CALIBRATE for the
    estimator's fit to the new probe before it chooses a rotation."""
    config = SupervisorConfig(probe_step_deg=1.5, probe_leg_s=0.3)
    logic = SupervisorLogic("ibuvs-r", world.kinematics, config, DT)
    box = [0.1]
    jac = ModelRmsJacobian(world.image_jacobian(poses[0]), box)

    def planned(s):
        if s.phase == Phase.CALIBRATE and s.step != "wait_jacobian":
            box[0] = 0.6
        return s.phase == Phase.FAILED or s.plan_request >= 1

    state, *_ = _run_until(logic, logic.initial_state(), world, poses[0].copy(), 0.0, planned, max_steps=4000, jac=jac)
    assert state.phase == Phase.PLAN, state.reason
    assert [name for name, _ in state.history].count("probe") == 1 and state.probe_scale == 1.0
    assert not any("probe repeated" in e for e in state.events)

    box[0] = 0.6
    state, q, t, trace = _run_until(logic, logic.initial_state(), world, poses[0].copy(), 0.0,
                                    lambda s: s.phase == Phase.CALIBRATE and s.step != "wait_jacobian", jac=jac)
    entered = max(time for name, time in state.history if name == "calibrate")
    assert [name for name, _ in state.history].count("probe") == 2
    assert t - entered == pytest.approx(2 * DT)  # the estimator's fit to the new probe, then the rotation


def test_config_rejects_a_probe_cap_below_the_probe_step() -> None:
    with pytest.raises(ValueError, match="probe_max_step_deg"):
        SupervisorConfig(probe_step_deg=2.0, probe_max_step_deg=1.0)
    with pytest.raises(ValueError, match="probe_noise_px"):
        SupervisorConfig(probe_noise_px=-1.0)


def test_a_joint_near_its_upper_limit_probes_downwards_and_stays_within_its_limits(world, poses):
    """Defect: probes always went up, into a limit 0.5 deg away (the motion pinned there)."""
    import copy

    config = SupervisorConfig(probe_step_deg=1.5, probe_leg_s=0.5)
    q0 = poses[0].copy()
    k = copy.copy(world.kinematics)  # the same arm with joint 2's upper limit 0.5 deg above the start
    k.q_upper = k.q_upper.copy()
    k.q_upper[2] = q0[2] + np.radians(0.5)
    logic = SupervisorLogic("ibuvs", k, config, DT)
    state, q, t, trace = _run_until(logic, logic.initial_state(), world, q0, 0.0, lambda s: s.phase != Phase.PROBE
                                    and s.phase != Phase.TEACH)
    qs = np.array([x[2] for x in trace])
    assert np.all(qs[:, 2] <= k.q_upper[2]) and np.all(qs >= k.q_lower) and np.all(qs <= k.q_upper)
    assert np.min(qs[:, 2] - q0[2]) == pytest.approx(-np.radians(1.5), rel=0.1)  # out downwards by the step
    np.testing.assert_allclose(np.max(np.abs(qs - q0), axis=0), np.radians(1.5), rtol=0.1)  # every joint probed


@pytest.mark.parametrize("lacking", [[], [3]])
def test_calibration_recovers_the_true_hand_eye_term(world, poses, lacking):
    """Two pure tool rotations (about tool z and x) give x_i to numerical precision in an ideal world;
    a mark the taught image lacks gets none (NaN), the others the same."""
    config = SupervisorConfig(probe_step_deg=1.0, probe_leg_s=0.3)
    logic = SupervisorLogic("ibuvs-r", world.kinematics, config, DT)
    state, q, t, _ = _run_until(
        logic, logic.initial_state(), world, poses[0].copy(), 0.0, lambda s: s.phase in (Phase.PLAN, Phase.FAILED),
        max_steps=4000, desired=_without(world.features(world.desired_q), lacking),
    )
    assert state.phase == Phase.PLAN, state.reason
    assert len(state.calibration_angles_deg) == 2
    assert min(state.calibration_angles_deg) >= config.min_calibration_angle_deg
    assert state.hand_eye_rank == 3
    truth = world.true_hand_eye_term(world.scenario.X_WC_desired())
    seen = np.ones(len(truth), bool)
    seen[lacking] = False
    assert np.all(np.isnan(state.hand_eye_term[~seen]))
    rel = np.linalg.norm(state.hand_eye_term[seen] - truth[seen]) / np.linalg.norm(truth[seen])
    assert rel < 1e-4, rel
    # Four rest-to-rest moves (each rotation of 25 deg at 30 deg/s, reached in 0.15 s, and
    # its return), each over within a period or two of its profile: 3.9 s here. The
    # proportional moves they replaced ended in exponential tails: 6.45 s.
    calibrating = t - dict(state.history)["calibrate"]
    assert calibrating < 4.3, calibrating
    # Every feature stayed in view through the rotations and the arm came back (at rest
    # within return_tol_rad: the term above is exact whatever the returns left).
    np.testing.assert_allclose(q, poses[0], atol=config.return_tol_rad)
    # Each rotation ended as a move ends: at rest on its proportional tail (0.02 deg short),
    # not "stopped early ... near a singularity" (which every IBUVS-R run used to report).
    assert not [e for e in state.events if "stopped early" in e], state.events
    assert [e for e in state.events if "done: 24.9" in e or "done: 25.0" in e], state.events


def test_a_feature_lost_inside_the_image_fails_the_task_naming_it(world, poses):
    logic = SupervisorLogic("ibuvs", world.kinematics, SupervisorConfig(lost_feature_steps=3), DT)
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0))
    f = world.features(poses[0])
    valid = f.point_valid.copy()
    valid[5] = False
    hidden = replace(f, points=np.where(valid[:, None], f.points, np.nan), point_valid=valid)
    for k in range(3):
        state = logic.step(state, _inputs(world, poses[0], DT * (k + 1), features=hidden))
    assert state.phase == Phase.FAILED
    assert state.reason.startswith("feature lost: P5")


def test_a_mark_the_taught_image_lacks_plays_no_part_in_the_feature_checks(world, poses):
    """Hidden at the taught pose, P3 has no goal: it may come and go (a dither at the goal
    cuts it in and out of view) without events, holds or failures; it is not counted
    among the marks seen, so losing others still fails when too few with goals are left."""
    config = SupervisorConfig(lost_feature_steps=2, min_visible_points=5)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    desired = _without(world.features(world.desired_q), [3])
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0, desired=desired))
    state = logic._enter(replace(state, motion=Motion()), Phase.TRACK, 0.0)
    f = world.features(poses[0])
    for k in range(8):  # P3 flickers (and is even gone for good in the first phases' sense)
        seen = f if k % 3 == 0 else _without(f, [3])
        state = logic.step(state, _inputs(world, poses[0], DT * (k + 1), desired=desired, features=seen))
        assert state.phase == Phase.TRACK and not state.hold, state.reason
    assert not [e for e in state.events if "P3" in e and "taught image" not in e], state.events
    # P0, P1, P2 lost: 4 marks with goals seen (P3, seen, does not count) -> a hold, not "going on".
    lost = _without(f, [0, 1, 2])
    for k in range(2):
        state = logic.step(state, _inputs(world, poses[0], DT * (k + 10), desired=desired, features=lost))
    assert state.phase == Phase.TRACK and state.hold, state.events
    assert not [e for e in state.events if "going on with" in e], state.events


def test_a_feature_last_seen_at_the_border_has_left_the_image(world, poses):
    logic = SupervisorLogic("ibuvs", world.kinematics, SupervisorConfig(lost_feature_steps=2), DT)
    state = logic.step(logic.initial_state(), _inputs(world, poses[0], 0.0))
    f = world.features(poses[0])
    near = f.points.copy()
    near[2] = [4.0, 200.0]
    state = logic.step(state, _inputs(world, poses[0], DT, features=replace(f, points=near)))
    valid = f.point_valid.copy()
    valid[2] = False
    gone = replace(f, points=np.where(valid[:, None], f.points, np.nan), point_valid=valid)
    for k in range(2):
        state = logic.step(state, _inputs(world, poses[0], DT * (k + 2), features=gone))
    assert state.phase == Phase.FAILED
    assert "feature left the image: P2 last at (4, 200)" in state.reason


def _servoing_state(logic, world, q):
    state = logic.initial_state()
    state = logic.step(state, _inputs(world, q, 0.0))
    return logic._enter(replace(state, motion=Motion()), Phase.TRACK, 0.0)


def test_divergence_and_singularity_and_timeout_are_reported(world, poses):
    q = poses[0]
    config = SupervisorConfig(diverge_s=0.5, time_limit_s=5.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    state = _servoing_state(logic, world, q)
    for k, e in enumerate([50.0, 40.0, 30.0] + [100.0] * 12):
        state = logic.step(state, _inputs(world, q, 0.1 + DT * k, error=e))
        if state.phase == Phase.FAILED:
            break
    assert state.phase == Phase.FAILED and state.reason.startswith("diverging")

    state = _servoing_state(logic, world, q)
    state = logic.step(state, _inputs(world, q, 0.1, error=10.0, jac=TrueJacobian(np.zeros((16, 6)), True, np.inf)))
    assert state.phase == Phase.FAILED and state.reason.startswith("Jacobian singular")

    state = _servoing_state(logic, world, q)
    state = logic.step(state, _inputs(world, q, 5.5, error=10.0))
    assert state.phase == Phase.FAILED and state.reason.startswith("timeout")


def test_settle_ends_done_only_after_holding_below_tolerance(world, poses):
    config = SupervisorConfig(converged_rms_px=0.05, settle_hold_s=0.5, settle_enter_px=2.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    state = _servoing_state(logic, world, poses[1])
    state = logic.step(state, _inputs(world, poses[1], 0.05, error=1.0))
    assert state.phase == Phase.SETTLE
    exact = world.features(poses[1])

    def seen(offset_px: float) -> ImageFeatures:
        return replace(exact, points=exact.points + offset_px, segments=exact.segments + offset_px)

    t = 0.1
    # Above tolerance (0.2 px on every coordinate: 0.28 px per point) for longer than the hold.
    for _ in range(15):
        state = logic.step(state, _inputs(world, poses[1], t, error=0.28, features=seen(0.2)))
        t += DT
    assert state.phase == Phase.SETTLE
    t_ok = t
    while state.phase == Phase.SETTLE and t < 3.0:
        state = logic.step(state, _inputs(world, poses[1], t, error=0.01, features=seen(0.005)))
        t += DT
    assert state.phase == Phase.DONE
    # The whole hold window must see the settled image before it counts.
    assert t >= t_ok + config.settle_hold_s - 1e-9
    durations = logic.status(state).phase_durations(t)
    assert set(durations) >= {"teach", "track", "settle", "done"}


def test_a_settle_that_keeps_converging_goes_on_past_the_timeout(world, poses):
    """Under noise the servo's gain falls and SETTLE converges slowly (1.0 px: from 2 px to the
    noise over 10 s, measured): the timeout counts from the last progress (the window error a
    fifth lower than its best), not from SETTLE's start."""
    config = SupervisorConfig(converged_rms_px=0.05, settle_hold_s=0.5, settle_timeout_s=1.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    state = logic._enter(_servoing_state(logic, world, poses[1]), Phase.SETTLE, 0.0)
    exact = world.features(poses[1])
    t = 0.0
    while state.phase == Phase.SETTLE and t < 20.0:
        t += DT
        off = 2.0 * math.exp(-t / 1.5)  # converging with a 1.5 s time constant
        state = logic.step(state, _inputs(world, poses[1], t, error=off,
                                          features=replace(exact, points=exact.points + off, segments=exact.segments + off)))
    assert state.phase in (Phase.REFINE, Phase.DONE), state.reason
    assert t > 4.0 * config.settle_timeout_s  # it took longer than the timeout, and went on
    # An error that stays where it is fails one timeout after its last progress.
    state = logic._enter(_servoing_state(logic, world, poses[1]), Phase.SETTLE, 0.0)
    stuck = replace(exact, points=exact.points + 0.5, segments=exact.segments + 0.5)
    t = 0.0
    while state.phase == Phase.SETTLE and t < 20.0:
        t += DT
        state = logic.step(state, _inputs(world, poses[1], t, error=0.7, features=stuck))
    assert state.phase == Phase.FAILED and state.reason.startswith("did not settle: no progress for 1 s"), state.reason
    assert t <= config.settle_timeout_s + 2 * DT  # the clock ran from SETTLE's start, not the first window
    # Progress, then a hold longer than the timeout: the hold does not count against the progress clock.
    config = replace(config, lost_feature_steps=1, lost_hold_s=3.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    state = logic._enter(_servoing_state(logic, world, poses[1]), Phase.SETTLE, 0.0)
    t = 0.0
    for k in range(30):  # 1.5 s converging: progress at ~0.9 s and later
        t += DT
        off = 2.0 * math.exp(-t / 0.5)
        state = logic.step(state, _inputs(world, poses[1], t, error=off,
                                          features=replace(exact, points=exact.points + off, segments=exact.segments + off)))
    assert state.phase == Phase.SETTLE and math.isfinite(state.settle_progress_t)
    hidden = _hide(stuck, range(4))
    for _ in range(40):  # 2 s held, twice the timeout
        t += DT
        state = logic.step(state, _inputs(world, poses[1], t, error=0.7, features=hidden))
    assert state.phase == Phase.SETTLE and state.hold
    t += DT
    state = logic.step(state, _inputs(world, poses[1], t, error=0.7, features=stuck))
    assert state.phase == Phase.SETTLE and not state.hold, state.reason


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="^probe_step_deg: "):
        SupervisorConfig(probe_step_deg=0.0)
    with pytest.raises(ValueError, match="settle_enter_px"):
        SupervisorConfig(settle_enter_px=0.01, converged_rms_px=0.05)
    with pytest.raises(ValueError, match="^return_tol_rad: "):
        SupervisorConfig(return_tol_rad=1e-6)  # finer than a move's own arrival
    with pytest.raises(ValueError, match="method must be one of"):
        SupervisorLogic("pbvs", None, SupervisorConfig(), DT)


def test_motion_commands_are_finite_and_hold_is_zero(world, poses):
    config = SupervisorConfig()
    assert np.all(motion_command(Motion(), poses[0], 0.0, world.kinematics, config, DT) == 0.0)
    X = world.kinematics.rotate_tool(poses[0], np.array([0, 0, 1.0]), np.radians(20)).GetAsMatrix4()
    qdot = motion_command(Motion(kind="tool", X_target=X, max_rate=np.radians(20)), poses[0], 0.0,
                          world.kinematics, config, DT)
    assert np.all(np.isfinite(qdot)) and np.max(np.abs(qdot)) <= config.max_motion_speed_rad_s + 1e-12
    twist = world.kinematics.tool_jacobian(poses[0]) @ qdot
    # A pure rotation about the tool origin: no translation of F, rotation rate capped at 20 deg/s.
    assert np.linalg.norm(twist[3:]) < 1e-7  # m/s; the damped inverse leaves ~1e-9
    assert np.linalg.norm(twist[:3]) == pytest.approx(np.radians(20), rel=1e-6)
    assert isinstance(world.features(poses[0]), ImageFeatures)


def test_dither_offsets_average_to_zero_and_move_every_joint() -> None:
    from uvs.systems.dither import dither_offsets, dither_phases

    a = np.radians(0.25)
    offsets = np.array([dither_offsets(tau, a, 6)[0] for tau in dither_phases(16)])
    np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=1e-15)
    assert np.all(np.ptp(offsets, axis=0) > 0.4 * a)
    assert np.max(np.abs(offsets)) <= a + 1e-15
    with pytest.raises(ValueError, match="at least 7"):
        dither_phases(4)


def _servo_vector(features: ImageFeatures) -> np.ndarray:
    from uvs.systems.features import servo_features

    return servo_features(features).points.reshape(-1)


def _goal_jacobian(world, poses) -> np.ndarray:
    """The true image Jacobian of the servo features at the goal (central differences)."""
    return np.column_stack([
        (_servo_vector(world.features(poses[1] + e)) - _servo_vector(world.features(poses[1] - e))) / 2e-6
        for e in np.eye(6) * 1e-6
    ])


def _noisy_camera(world, sigma: float, seed: int):
    """``measure(q, t)``: the world's features with Gaussian noise, each frame drawn anew."""
    rng = np.random.default_rng(seed)

    def measure(q, t=0.0):
        f = world.features(q)
        return replace(f, points=f.points + rng.normal(0.0, sigma, f.points.shape),
                       segments=f.segments + rng.normal(0.0, sigma, f.segments.shape))

    return measure


def _dithered_reference(world, poses, camera=None) -> np.ndarray:
    """The taught servo features averaged over REFINE's dither at the goal, as ``camera(q)``
    (default: the world's exact features) sees them."""
    from uvs.systems.dither import dither_offsets, dither_phases

    camera = world.features if camera is None else camera
    a = np.radians(SupervisorConfig().refine_amplitude_deg)
    return np.mean([_servo_vector(camera(poses[1] + dither_offsets(tau, a, 6)[0])) for tau in dither_phases(16)],
                   axis=0)


def _quantized(world):
    """``camera(q, t)``: the world's features rounded to 1/8 px, as a deterministic detector quantizes."""

    def camera(q, t=0.0):
        f = world.features(q)
        return replace(f, points=np.round(f.points * 8) / 8, segments=np.round(f.segments * 8) / 8)

    return camera


def _refine_from_offset(world, poses, config, measure, ref, dithered=True, J=None, offset=None):
    """Runs REFINE from a pose 1.5 mm / 0.1 deg off the goal (or ``offset`` in joints) with
    ``measure(q, t)`` as the camera and ``J`` (an array or a function of t) as its Jacobian
    (default: the true one at the goal); returns (final state, final q, dither amplitudes seen)."""
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT, dithered_reference=dithered)
    kin = world.kinematics
    if offset is None:
        offset = np.linalg.solve(kin.tool_jacobian(poses[1]), [0.0015, -0.001, 0.0, 0.001, 0.0008, -0.001])
    q = poses[1] + offset
    state = logic._enter(replace(logic.initial_state(), motion=Motion()), Phase.REFINE, 0.0)
    t = 0.0
    jac = TrueJacobian(_goal_jacobian(world, poses) if J is None or callable(J) else np.asarray(J, dtype=float))
    dither_amplitudes = set()
    for _ in range(4000):
        qdot = motion_command(state.motion, q, t, kin, config, DT)
        if state.motion.kind == "dither":
            dither_amplitudes.add(state.motion.amplitude)
        inp = SupervisorInputs(t=t, features=measure(q, t), desired=world.features(poses[1]), q=q, v=qdot,
                               jacobian=TrueJacobian(J(t)) if callable(J) else jac, error_rms_px=0.1,
                               refined_reference=ref)
        state = logic.step(state, inp)
        if state.phase != Phase.REFINE:
            break
        q = q + motion_command(state.motion, q, t, kin, config, DT) * DT
        t += DT
    return state, q, dither_amplitudes


@pytest.mark.parametrize("dithered", [True, False], ids=["dithered-reference", "one-taught-image"])
def test_refine_averages_the_dither_and_lands_on_the_taught_pose(world, poses, dithered: bool):
    """From a pose 1.5 mm / 0.1 deg off the goal, refinement with quantized features (rounded
    to 1/8 px) ends at rest, close: dithered against a reference averaged over the same dither,
    or, with one taught image, holding still (the error of the frames at rest is zero at the
    taught pose; quantization leaves a dead zone of 1/16 px around it)."""
    from uvs.diagrams.metrics import pose_errors

    config = SupervisorConfig(refine_cycles=6, refine_samples=16, refine_tolerance_px=0.01)
    quantized = _quantized(world)
    ref = _dithered_reference(world, poses, quantized) if dithered else _servo_vector(quantized(poses[1]))
    state, q, dither_amplitudes = _refine_from_offset(world, poses, config, quantized, ref, dithered)
    assert state.phase == Phase.DONE, state.reason
    assert 1 <= state.refine_cycle <= 6
    kin = world.kinematics
    err_m, err_deg = pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1]))
    # Quantized to 1/8 px, one image leaves a dead zone: 0.33 mm measured, the 0.5 mm bound.
    assert err_m < (0.3e-3 if dithered else 0.5e-3) and err_deg < 0.02, (err_m, err_deg, state.events)
    # It ends at rest where it aimed (its last centre, or the averaged goal), not on the dither orbit.
    assert np.max(np.abs(motion_command(state.motion, q, 0.0, kin, config, DT))) == 0.0
    # Dithered against a dithered reference; with one taught image it holds still (no dither).
    assert dither_amplitudes == ({np.radians(config.refine_amplitude_deg)} if dithered else {0.0})


def _ends_slid(world, q) -> ImageFeatures:
    """The true features, with each edge's ends slid along it by up to 0.3 px, the slide
    changing with every micro-radian of the arm: how a rendered bar's ends alias."""
    f = world.features(q)
    d = f.segments[:, 1] - f.segments[:, 0]
    unit = d / np.linalg.norm(d, axis=1)[:, None]
    slide = 0.3 * np.sin(1e5 * (np.arange(1, f.num_segments + 1)[:, None] * 0.37 * np.arange(1, 7)[None, :]) @ q)
    return replace(f, segments=f.segments + (slide[:, None] * unit)[:, None, :])


def test_refine_with_one_taught_image_ignores_where_the_edges_end(world, poses):
    """An edge's midpoint slides along the edge as its aliased ends do (0.19 px RMS in Drake's
    default scene, a mark's centre 0.05 px): REFINE compares the edges across their lines only,
    so a taught image and a current image whose edges end elsewhere still land on the taught
    pose (chasing the slides, 12 edges of +-0.3 px, ended 1.77 mm / 0.08 deg off: measured)."""
    from uvs.diagrams.metrics import pose_errors

    config = SupervisorConfig(refine_cycles=6, refine_samples=16, refine_tolerance_px=0.01)
    ref = _servo_vector(_ends_slid(world, poses[1]))
    state, q, _ = _refine_from_offset(world, poses, config, lambda q, t: _ends_slid(world, q), ref, False)
    assert state.phase == Phase.DONE, state.reason
    err_m, err_deg = pose_errors(world.kinematics.tool_pose(q), world.kinematics.tool_pose(poses[1]))
    assert err_m < 0.1e-3 and err_deg < 0.005, (err_m, err_deg, state.events)


def test_dithered_refine_weighs_the_edges_ends_by_their_measured_noise(world, poses):
    """With a dithered reference, the cycles see the along-edge rows vary (the slides change
    with the dither) and weigh them by it: closer to the taught pose than plain least squares,
    which averages the slides' leftovers into the pose (0.47 mm / 0.024 deg; weighed: 0.02 mm, measured)."""
    from uvs.diagrams.metrics import pose_errors

    config = SupervisorConfig(refine_cycles=6, refine_samples=16, refine_tolerance_px=0.01)
    ref = _dithered_reference(world, poses, lambda q: _ends_slid(world, q))
    state, q, _ = _refine_from_offset(world, poses, config, lambda q, t: _ends_slid(world, q), ref, True)
    assert state.phase == Phase.DONE, state.reason
    err_m, err_deg = pose_errors(world.kinematics.tool_pose(q), world.kinematics.tool_pose(poses[1]))
    assert err_m < 0.08e-3 and err_deg < 0.004, (err_m, err_deg, state.events)


def test_edge_rows_split_each_edge_midpoint_across_and_along_its_edge() -> None:
    from uvs.systems.refinement import ACROSS_EDGE, ALONG_EDGE, MARK, edge_rows

    f = ImageFeatures(
        points=[[10.0, 20.0], [30.0, 40.0]], point_valid=[True, True],
        segments=[[[0.0, 0.0], [4.0, 3.0]], [[1.0, 1.0], [1.0, 1.0]], [[5.0, 5.0], [5.0, 9.0]]],
        segment_valid=[True, True, False], segment_direction=[0, 1, 2],
    )
    P, kinds = edge_rows(f)
    assert P.shape == (10, 10)
    assert list(kinds) == [MARK] * 4 + [ACROSS_EDGE, ALONG_EDGE] * 3
    y = np.arange(10.0)
    np.testing.assert_array_equal(P[:4] @ y, y[:4])  # the marks as they are
    along, across = np.array([0.8, 0.6]), np.array([-0.6, 0.8])
    for move, expected in ((along, (0.0, 0.5)), (across, (0.5, 0.0))):
        dy = np.zeros(10)
        dy[4:6] = 0.5 * move
        np.testing.assert_allclose(P[4:6] @ dy, expected, atol=1e-15)
    np.testing.assert_allclose(P[4:6, 4:6] @ P[4:6, 4:6].T, np.eye(2), atol=1e-15)  # a rotation: norms kept
    # An edge of no length, and one not seen, count for nothing.
    np.testing.assert_array_equal(P[6:], 0.0)


def test_kind_weights_follow_each_kinds_noise_and_are_one_when_all_agree() -> None:
    from uvs.systems.refinement import ACROSS_EDGE, ALONG_EDGE, MARK, NOISE_FLOOR_PX, kind_weights

    kinds = np.array([MARK] * 4 + [ACROSS_EDGE, ALONG_EDGE] * 2)
    rows = np.ones(8, dtype=bool)
    np.testing.assert_allclose(kind_weights(np.full(8, 0.3), kinds, rows), 1.0, atol=1e-3)
    np.testing.assert_allclose(kind_weights(np.zeros(8), kinds, rows), 1.0)  # noise-free: plain least squares
    noise = np.array([0.05] * 4 + [0.03, 0.2] * 2)
    w = kind_weights(noise, kinds, rows)
    ratio = lambda a, b: math.sqrt(a**2 + NOISE_FLOOR_PX**2) / math.sqrt(b**2 + NOISE_FLOOR_PX**2)
    assert w[5] / w[0] == pytest.approx(ratio(0.05, 0.2)) and w[4] / w[0] == pytest.approx(ratio(0.05, 0.03))
    assert w[5] < w[0] < w[4]


def test_refine_under_noise_averages_its_cycles_and_stops_when_the_estimate_is_good(world, poses):
    """Under Gaussian detector noise (each frame drawn anew; an exact reference, to see REFINE's
    own averaging), REFINE measures the noise from its samples and, once a cycle's error is
    noise, averages the cycles: it ends on the mean of the centres they reach. Over three
    noise draws at 0.5 px and 20 cycles the final pose error is under half of what the fixed
    gain alone leaves (measured on five draws with the earlier 1/k gain: 0.18-0.61 mm against
    0.87-1.42 mm at 30 cycles). With little noise (0.05 px) it stops as soon as the averaged
    estimate is within ``refine_tolerance_px``, as a noise-free refinement does."""
    from uvs.diagrams.metrics import pose_errors

    ref = _dithered_reference(world, poses)
    kin = world.kinematics
    errors = {"averaging": [], "fixed gain": []}
    for seed in (1, 2, 3):
        for name, noise_ratio in (("averaging", 3.0), ("fixed gain", 1e-9)):
            # The goal probe off: REFINE's own averaging, with the true J.
            config = SupervisorConfig(refine_cycles=20, refine_noise_ratio=noise_ratio, refine_probe_noise_px=0.0)
            state, q, _ = _refine_from_offset(world, poses, config, _noisy_camera(world, 0.5, seed), ref)
            assert state.phase == Phase.DONE and state.refine_cycle == 20, (state.reason, state.events)
            errors[name].append(pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1])))
            cycles = [e for e in state.events if "refine cycle" in e]
            if name == "averaging":
                # The noise it measured: the marks at 0.5 px, the rig edges' midpoints at 0.5 / sqrt(2).
                noise = [float(e.split("noise ")[1].split(" px")[0]) for e in cycles]
                assert 0.35 < np.median(noise) < 0.5, cycles
                assert state.refine_averaged >= 15 and "averaging cycle" in cycles[-1], cycles
            else:
                assert state.refine_averaged == 0 and "averaging" not in " ".join(cycles)
    averaged, fixed = (np.array(errors[k]) for k in ("averaging", "fixed gain"))
    assert averaged[:, 0].sum() < 0.5 * fixed[:, 0].sum(), errors
    assert np.all(averaged[:, 0] < 1.0e-3) and np.all(averaged[:, 1] < 0.05), errors
    # Little noise: done once the averaged estimate is within tolerance, in a few cycles.
    state, q, _ = _refine_from_offset(world, poses, SupervisorConfig(refine_cycles=20), _noisy_camera(world, 0.05, 4), ref)
    assert state.phase == Phase.DONE and state.refine_cycle <= 4, state.events
    err_m, err_deg = pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1]))
    assert err_m < 0.2e-3 and err_deg < 0.02, (err_m, err_deg)


def test_refine_under_noise_reaches_the_goal_along_a_direction_j_overstates(world, poses):
    """The model J can be 2-3x too large along the true J's weakest direction (a sideways
    shift against a tilt). A REFINE that averaged with a gain falling as 1/k from its first
    noisy cycle let the start's offset there decay only as k^-(gain a) (gain 0.8, a = 1/3
    here: 40 cycles leave 37 %); averaging the centres the orbit reaches at the fixed gain,
    once it converged, leaves only the noise. From 1.5 mm along that direction, 0.5 px, 40
    cycles, four noise draws (an exact reference): 0.20-0.27 mm (mean 0.24), where the 1/k gain ended
    0.35-0.70 mm (mean 0.58)."""
    from uvs.diagrams.metrics import pose_errors

    ref = _dithered_reference(world, poses)
    kin = world.kinematics
    J = _goal_jacobian(world, poses)
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    S_model = S.copy()
    S_model[-1] *= 3.0  # J+_model J_true = 1/3 along the weakest direction
    J_model = U @ np.diag(S_model) @ Vt
    weak = Vt[-1]
    offset = weak * 0.0015 / np.linalg.norm(kin.tool_jacobian(poses[1])[3:] @ weak)  # 1.5 mm of the tool
    # All 40 cycles; the goal probe off (it would measure J: see the next test).
    config = SupervisorConfig(refine_cycles=40, refine_tolerance_px=1e-6, refine_probe_noise_px=0.0)
    errors = []
    for seed in (11, 12, 13, 14):
        state, q, _ = _refine_from_offset(world, poses, config, _noisy_camera(world, 0.5, seed), ref, J=J_model,
                                          offset=offset)
        assert state.phase == Phase.DONE and state.refine_cycle == 40, (state.reason, state.events)
        assert state.refine_averaged >= 30, state.events
        errors.append(pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1]))[0])
    assert np.mean(errors) < 0.4e-3 and max(errors) < 0.5e-3, errors


def _model_blind_along_the_weakest_direction(world, poses, eigenvalue: float):
    """The true J at the goal, a model J that sees the true J's weakest joint direction move
    the image mostly where it does not (its image direction turned out of the true J's
    range, so that J+_model J_true = ``eigenvalue`` along it), and that joint direction."""
    J = _goal_jacobian(world, poses)
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    out_of_range = np.linalg.svd(np.eye(len(J)) - U @ U.T)[0][:, 0]  # a unit image direction J cannot give
    U_model = U.copy()
    U_model[:, -1] = eigenvalue * U[:, -1] + math.sqrt(1.0 - eigenvalue**2) * out_of_range
    return J, U_model @ np.diag(S) @ Vt, Vt[-1]


def test_under_noise_refine_measures_j_at_the_goal_where_the_model_is_blind(world, poses):
    """Under noise the camera model can be wrong along the true J's weakest direction by more
    than its size (J+_model J_true = -0.005-0.09 there on the three of 300 noisy starts that
    REFINE left 1.8-5.7 mm off). REFINE's correction there is then ~zero. The goal probe
    measures J by central differences at the dither's centre (each joint +-3 deg, 10 frames
    at rest a side), finds the model blind (J+_model J_probe's lowest eigenvalue below
    refine_probe_min_gain) and uses its own J: from 3 mm along that direction at 0.5 px it
    ends within the issue's 0.5 mm on each of three noise draws, where the model's J, whose
    correction along that direction is a random walk, leaves it 1.5 mm off on average
    (measured on five draws: 0.17-0.41 mm against 0.13-2.38 mm, mean 0.29 against 1.14). With
    the true J the probe finds nothing wrong and keeps it."""
    from uvs.diagrams.metrics import pose_errors

    ref = _dithered_reference(world, poses)
    kin = world.kinematics
    J_true, J_model, weak = _model_blind_along_the_weakest_direction(world, poses, 0.02)
    offset = weak * 0.003 / np.linalg.norm(kin.tool_jacobian(poses[1])[3:] @ weak)  # 3 mm of the tool
    errors = {"goal probe": [], "model J": []}
    for seed in (31, 32, 33):
        for name, threshold in (("goal probe", SupervisorConfig().refine_probe_noise_px), ("model J", 0.0)):
            config = SupervisorConfig(refine_cycles=30, refine_probe_noise_px=threshold)
            state, q, _ = _refine_from_offset(world, poses, config, _noisy_camera(world, 0.5, seed), ref, J=J_model,
                                              offset=offset)
            assert state.phase == Phase.DONE, (state.reason, state.events)
            errors[name].append(pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1])))
            probe = [e for e in state.events if "goal probe" in e]
            if name == "goal probe":
                assert len(probe) == 3 and "joint(s) 0, 1, 2, 3, 4, 5 by +-3.0 deg" in probe[1], probe
                assert "blind along a direction" in probe[2], probe
                # The J it measured is the true one to within what 10 noisy frames a side leave
                # (0.5 px / sqrt(5) over 0.105 rad: ~2 px/rad per entry).
                J_probe = state.refine_jacobian
                assert np.sqrt(np.mean((J_probe - J_true) ** 2)) < 4.0, np.sqrt(np.mean((J_probe - J_true) ** 2))
                gain = np.linalg.pinv(J_probe) @ J_true
                assert np.min(np.linalg.eigvals(gain).real) > 0.5
            else:
                assert probe == [] and state.refine_jacobian is None
    probed, model = np.array(errors["goal probe"]), np.array(errors["model J"])
    assert np.all(probed[:, 0] < 0.5e-3) and np.all(probed[:, 1] < 0.05), errors
    assert model[:, 0].mean() > 2 * probed[:, 0].mean() and model[:, 0].mean() > 0.5e-3, errors
    # With the true J the probe finds it right and keeps it.
    config = SupervisorConfig(refine_cycles=12)
    state, q, _ = _refine_from_offset(world, poses, config, _noisy_camera(world, 0.5, 34), ref)
    probe = [e for e in state.events if "goal probe" in e]
    assert state.phase == Phase.DONE and "the estimator's J is kept" in probe[-1] and state.refine_jacobian is None
    gain = float(probe[-1].split("lowest eigenvalue ")[1].split(" ")[0])
    assert 0.7 < gain < 1.3, probe


def test_the_goal_probe_is_left_out_without_noise_and_keeps_the_marks_in_view(world, poses):
    """Noise-free (quantized) features do not probe: their detector noise is below
    refine_probe_noise_px, and REFINE is as fast as without the probe. A mark near the border
    limits the probe of the joints that would move it out."""
    from uvs.systems.dither import dither_offsets, dither_phases

    a = np.radians(SupervisorConfig().refine_amplitude_deg)
    quantized = _quantized(world)
    ref = _dithered_reference(world, poses, quantized)
    config = SupervisorConfig(refine_cycles=6, refine_tolerance_px=0.01)
    state, _, _ = _refine_from_offset(world, poses, config, quantized, ref)
    assert state.phase == Phase.DONE and state.refine_cycle <= 6 and state.refine_jacobian is None, state.events
    assert not any("goal probe" in e for e in state.events)
    # Quantized to 1/8 px, a cycle's detector noise is ~1/8 / sqrt(12) = 0.036 px: below refine_probe_noise_px.
    from uvs.systems.refinement import detector_noise

    Q = np.array([poses[1] + dither_offsets(tau, a, 6)[0] for tau in dither_phases(16)])
    noise = detector_noise(Q, np.array([_servo_vector(quantized(q)) for q in Q]))
    assert 0.01 < noise < SupervisorConfig().refine_probe_noise_px, noise
    # The amplitudes: the wanted one, less where a mark would leave (a mark 40 px from the right
    # border, moved right by joint 0 at 300 px/rad: 25 px / 300 = 0.083 rad leave it 15 px in).
    from uvs.systems.supervisor_motion import symmetric_amplitudes_in_view

    p = np.array([[600.0, 240.0], [320.0, 240.0]])
    J = np.zeros((4, 2))
    J[0::2, 0] = 300.0
    J[1::2, 1] = 10.0
    amps = symmetric_amplitudes_in_view(p, np.ones(2, bool), J, (640, 480), 15.0, 0.1, np.full(2, 1.0),
                                        np.array([1.0, 0.05]))
    np.testing.assert_allclose(amps, [25.0 / 300.0, 0.05])  # the view caps joint 0, the limit joint 1


def test_the_noise_is_judged_once_and_a_probe_with_no_room_is_skipped(world, poses):
    """The goal probe is decided on REFINE's first cycle only: noise that grows later (here
    0.05 px, then 0.5 px from 3 s on) does not start it in the middle of the averaging. And
    where no joint can turn a third of refine_probe_deg with the marks in view (a J that
    predicts 100x the image motion), the probe is skipped, said, and the cycles go on."""
    ref = _dithered_reference(world, poses)
    quiet, loud = _noisy_camera(world, 0.05, 41), _noisy_camera(world, 0.5, 42)
    config = SupervisorConfig(refine_cycles=12, refine_tolerance_px=1e-6)
    state, _, _ = _refine_from_offset(world, poses, config, lambda q, t: quiet(q) if t < 3.0 else loud(q), ref)
    assert state.phase == Phase.DONE and state.refine_cycle == 12, state.events
    assert not any("goal probe" in e for e in state.events) and state.refine_probe_detector_noise < 0.15
    J_loud = 100.0 * _goal_jacobian(world, poses)
    state, _, _ = _refine_from_offset(world, poses, SupervisorConfig(refine_cycles=4), _noisy_camera(world, 0.5, 43),
                                      ref, J=J_loud)
    probe = [e for e in state.events if "goal probe" in e]
    assert state.phase == Phase.DONE and state.refine_cycle == 4, state.events
    assert len(probe) == 1 and "goal probe skipped" in probe[0] and state.refine_jacobian is None, probe
    assert state.refine_probe_amplitudes == (), state.refine_probe_amplitudes


def test_detector_noise_needs_no_jacobian_and_counts_the_dithers_rank() -> None:
    """The noise per frame from a cycle's samples, whatever the (unknown) linear map, also for
    a 7-joint dither whose joints span 6 directions."""
    from uvs.systems.dither import dither_offsets, dither_phases
    from uvs.systems.refinement import detector_noise

    rng = np.random.default_rng(5)
    a = np.radians(0.25)
    for dof in (6, 7):
        Q = np.array([dither_offsets(tau, a, dof)[0] for tau in dither_phases(16)]) + 0.3
        estimates = []
        for _ in range(40):
            G = rng.normal(0.0, 3000.0, (30, dof))  # a J far from any model's
            Y = 300.0 + Q @ G.T + rng.normal(0.0, 0.5, (16, 30))
            estimates.append(detector_noise(Q, Y))
        assert np.mean(estimates) == pytest.approx(0.5, rel=0.05), (dof, np.mean(estimates))
    Y[:, 4] = np.nan  # a coordinate not seen throughout is left out
    assert detector_noise(Q, Y) == pytest.approx(0.5, rel=0.25)
    assert detector_noise(Q, 300.0 + Q @ G.T) < 1e-6  # exact features: none


def test_lowest_gain_says_where_a_jacobian_is_blind_and_how_sure_the_probe_is(world, poses) -> None:
    from uvs.systems.refinement import lowest_gain

    J_true, J_model, _ = _model_blind_along_the_weakest_direction(world, poses, 0.05)
    exact = np.zeros(6)
    assert lowest_gain(J_true, J_true, exact) == pytest.approx((1.0, 0.0))
    assert lowest_gain(J_model, J_true, exact)[0] == pytest.approx(0.05, abs=1e-6)
    assert lowest_gain(-J_true, J_true, exact)[0] == pytest.approx(-1.0)  # the wrong way
    # A redundant arm (7 joints): the 6 largest eigenvalues count, the 7th is ~0 by construction.
    J7 = np.column_stack([J_true, J_true @ np.linspace(0.1, 0.6, 6)])
    assert lowest_gain(J7, J7, np.zeros(7))[0] == pytest.approx(1.0)
    # ... and a blind direction whose eigenvalue is negative is found, not the structural zero.
    _, J_wrong, _ = _model_blind_along_the_weakest_direction(world, poses, -0.3)
    J7_wrong = np.column_stack([J_wrong, J_wrong @ np.linspace(0.1, 0.6, 6)])
    gain, spread = lowest_gain(J7_wrong, J7, np.full(7, 2.0))
    assert gain == pytest.approx(-0.3, abs=1e-6) and 0.0 < spread < math.inf
    unknown = J_true.copy()
    unknown[:-4] = np.nan  # fewer than 6 rows both know
    assert all(math.isnan(v) for v in lowest_gain(unknown, J_true, exact))
    # The standard error is what the probe's noise does to the eigenvalue: over noisy probes of
    # the blind model, the eigenvalues spread as it says (within 30 %).
    rng = np.random.default_rng(2)
    sigma = np.full(6, 2.0)  # px/rad per entry: 10 frames a side at 0.5 px over +-3 deg
    draws = [lowest_gain(J_model, J_true + rng.normal(0.0, 2.0, J_true.shape), sigma) for _ in range(300)]
    values, spreads = np.array(draws).T
    assert np.std(values) == pytest.approx(np.median(spreads), rel=0.3), (np.std(values), np.median(spreads))
    assert abs(np.mean(values) - 0.05) < 3 * np.std(values) / math.sqrt(300) + 0.02


def test_the_probe_finds_the_rows_the_estimator_placed_badly(world, poses) -> None:
    """One edge's midpoint misplaced by the camera model (its two rows 300 px/rad off, as on
    the three noisy starts REFINE left millimetres off) reads as a blind J (J+ J_probe's lowest
    eigenvalue near 0, beyond the probe's noise); the probe names those rows, and without them
    the rest of J is not blind. A probe's own noise (2 px/rad per entry) names none."""
    from uvs.systems.refinement import lowest_gain, rows_the_probe_contradicts

    rng = np.random.default_rng(4)
    J_true = _goal_jacobian(world, poses)
    sigma = np.full(6, 2.0)
    J_probe = J_true + rng.normal(0.0, 2.0, J_true.shape)
    J_model = J_true + rng.normal(0.0, 3.0, J_true.shape)  # a good model: a few px/rad off
    assert not rows_the_probe_contradicts(J_model, J_probe, sigma).any()
    n_p = world.features(poses[1]).num_points
    edge = [2 * n_p + 6, 2 * n_p + 7]  # E3's midpoint (u, v)
    bad = J_model.copy()
    bad[edge] += rng.normal(0.0, 300.0, (2, 6))
    # With those rows J reads as blind, beyond the probe's noise (the decision REFINE makes) ...
    gain, spread = lowest_gain(bad, J_probe, sigma)
    assert gain + 2.0 * spread < SupervisorConfig().refine_probe_min_gain, (gain, spread)
    wrong = rows_the_probe_contradicts(bad, J_probe, sigma)
    assert list(np.flatnonzero(wrong)) == edge
    # ... and without them (REFINE leaves them out) it does not.
    gain, spread = lowest_gain(np.where(wrong[:, None], np.nan, bad), J_probe, sigma)
    assert gain + 2.0 * spread > SupervisorConfig().refine_probe_min_gain, (gain, spread)
    # Rows either does not know are never named.
    bad[edge[0]] = np.nan
    assert list(np.flatnonzero(rows_the_probe_contradicts(bad, J_probe, sigma))) == edge[1:]


def test_goal_probe_jacobian_takes_central_differences_and_the_other_joints_moves_off() -> None:
    from uvs.systems.refinement import goal_probe_jacobian

    rng = np.random.default_rng(8)
    m, dof = 12, 3
    A = rng.normal(0.0, 200.0, (m, dof))  # the true J at the centre c
    B = rng.normal(0.0, 500.0, (m, dof))  # each joint's curvature
    c = np.array([0.1, -0.4, 1.2])

    def y(q):
        d = q - c
        return 100.0 + A @ d + B @ d**2

    J_model = A + rng.normal(0.0, 40.0, A.shape)
    sides = []
    for j in (0, 2):  # joint 1 not visited
        for sign in (1.0, -1.0):
            q = c.copy()
            q[j] += sign * 0.05
            q += rng.normal(0.0, 1e-5, dof)  # the other joints' pull onto the pose
            sides.append((j, q, y(q)))
    sides[0][2][3] = np.nan  # row 3 not seen at joint 0's + side
    J = goal_probe_jacobian(J_model, sides)
    for j in (0, 2):
        rows = np.arange(m) != 3 if j == 0 else np.ones(m, bool)
        # Curvature cancels; the others' 1e-5 rad (times the model's 40 px/rad error, times the
        # curvature) over 0.1 rad leave ~1e-2 px/rad.
        np.testing.assert_allclose(J[rows, j], A[rows, j], atol=0.05)
    assert J[3, 0] == J_model[3, 0]  # a row not seen at both sides keeps the model's
    np.testing.assert_array_equal(J[:, 1], J_model[:, 1])  # a joint not visited too
    # One-sided differences would carry the curvature: B a = 500 x 0.05 = 25 px/rad.
    assert np.max(np.abs(((sides[1][2] - y(c)) / -0.05 - A[:, 0])[np.arange(m) != 3])) > 5.0
    with pytest.raises(ValueError, match="joint 0 needs one side each way"):
        goal_probe_jacobian(J_model, sides[:1])
    with pytest.raises(ValueError, match="did not move"):
        goal_probe_jacobian(J_model, [(0, c, y(c)), (0, c, y(c))])


def test_cycle_intercept_recovers_the_centre_and_the_noise_of_a_lagging_dither() -> None:
    from uvs.systems.refinement import cycle_intercept

    rng = np.random.default_rng(7)
    n, dof, m, sigma = 16, 6, 40, 0.3
    J = rng.normal(0.0, 300.0, (m, dof))
    q_c = rng.normal(0.0, 1.0, dof)
    y_c = rng.uniform(0, 600, m)
    # The executed dither lags the commanded one: its mean is not the centre.
    Q = q_c + 0.004 + rng.normal(0.0, 0.004, (n, dof))
    Y = y_c + (Q - q_c) @ J.T + rng.normal(0.0, sigma, (n, m))
    Y[:, 3] = np.nan  # a coordinate not seen is left out of the noise
    est, noise = cycle_intercept(Q, Y, J, q_c)
    ok = np.isfinite(est)
    assert np.all(np.abs(est[ok] - y_c[ok]) < 5 * sigma / math.sqrt(n))
    assert noise == pytest.approx(sigma, rel=0.15)
    # Without noise the intercept is exact and the noise zero.
    est, noise = cycle_intercept(Q, y_c + (Q - q_c) @ J.T, J, q_c)
    np.testing.assert_allclose(est, y_c, atol=1e-9)
    assert noise < 1e-9


def test_refine_step_averages_on_noise_only() -> None:
    from uvs.systems.refinement import refine_step

    big = np.full(40, 0.5)  # 0.5 px against a cycle's standard error of 0.4 / 4 = 0.1 px
    step = refine_step(big, 0.4, 16, 3, 3.0)
    assert (step.averaged, step.standard_error_px) == (0, math.inf)  # signal: the count restarts
    small = np.full(40, 0.2)
    steps = [refine_step(small, 0.4, 16, k, 3.0) for k in range(8)]
    assert [s_.averaged for s_ in steps] == [1, 2, 3, 4, 5, 6, 7, 8]
    # The estimate's standard error (per point: sqrt(2) x per coordinate) falls as 1 / sqrt(n)
    # of the n cycles the mean takes: all but the first quarter (at most 5).
    np.testing.assert_allclose([s_.standard_error_px for s_ in steps],
                               [math.sqrt(2) * 0.1 / math.sqrt(n) for n in (1, 2, 3, 3, 4, 5, 6, 6)])
    # Without noise, any error is signal (a noise-free refinement keeps its gain).
    assert refine_step(np.full(40, 1e-4), 0.0, 16, 0, 3.0).averaged == 0


def test_a_cycle_with_nothing_to_correct_by_keeps_the_average(world, poses):
    """A REFINE cycle under noise whose rows J cannot give (here J unknown at its end) corrects
    nothing and says so; it neither counts nor restarts the averaging of the others."""
    from uvs.diagrams.metrics import pose_errors

    ref = _dithered_reference(world, poses)
    J_true = _goal_jacobian(world, poses)

    def J(t: float) -> np.ndarray:  # unknown over two cycles' ends, half way
        return np.full_like(J_true, np.nan) if 12.0 <= t < 13.6 else J_true

    config = SupervisorConfig(refine_cycles=30, refine_tolerance_px=1e-6, refine_probe_noise_px=0.0)
    state, q, _ = _refine_from_offset(world, poses, config, _noisy_camera(world, 0.5, 21), ref, J=J)
    cycles = [e for e in state.events if "refine cycle" in e]
    blind = [e for e in cycles if "no correction" in e]
    assert state.phase == Phase.DONE and state.refine_cycle == 30 and len(blind) == 2, cycles
    assert state.refine_averaged >= 30 - 2 - 2, cycles
    kin = world.kinematics
    err_m, err_deg = pose_errors(kin.tool_pose(q), kin.tool_pose(poses[1]))
    assert err_m < 0.5e-3 and err_deg < 0.05, (err_m, err_deg)


def test_the_averaged_goal_leaves_out_the_first_few_cycles() -> None:
    from uvs.systems.refinement import AVERAGING_BURN_IN, averaged_goal, averaging_tail_start

    assert [averaging_tail_start(k) for k in (1, 3, 4, 12, 19, 20, 60)] == [0, 0, 1, 3, 4, 5, 5]
    assert AVERAGING_BURN_IN == 5
    # An orbit converging geometrically from 1 to 0 over its first cycles, then noise around the goal 0.
    rng = np.random.default_rng(3)
    goals = tuple(np.full(6, 0.3**k) + rng.normal(0.0, 1e-3, 6) for k in range(40))
    mean = averaged_goal(goals)
    np.testing.assert_allclose(mean, np.mean(goals[5:], axis=0))
    assert np.abs(mean).max() < 2e-3 < np.abs(np.mean(goals, axis=0)).max()
    np.testing.assert_array_equal(averaged_goal(goals[:3]), np.mean(goals[:3], axis=0))  # 3 // 4 = 0


@dataclass(frozen=True)
class TrueJacobianWithModel(TrueJacobian):
    """A JacobianEstimate that also carries a fitted camera model (method "model")."""

    model: CameraModel | None = None
    model_status: str = ""


def _true_camera_model(world: KinematicWorld, plane_shift_m: float = 0.0) -> CameraModel:
    """The camera model the estimator would fit in an ideal world; rig points not modelled.

    ``plane_shift_m`` moves every other plane mark along the plane normal, a
    model that cannot reproject the taught image.
    """
    plane_W = world.X_WT.multiply(world.target.plane_points_T().T).T
    normal_W = world.X_WT.rotation().matrix()[:, 2]
    plane_W = plane_W + plane_shift_m * (np.arange(len(plane_W)) % 2)[:, None] * normal_W
    num_edges = len(world.target.edge_endpoints_T())
    K = world.K
    return CameraModel(
        intrinsics=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]),
        X_FC=world.X_FC.GetAsMatrix4(),
        p_W=np.vstack([plane_W, np.full((num_edges, 3), np.nan)]),
        point_ok=np.r_[np.ones(len(plane_W), bool), np.zeros(num_edges, bool)],
    )


def _calibrate(world, poses, source: str, model: CameraModel | None):
    config = SupervisorConfig(probe_step_deg=1.0, probe_leg_s=0.3, hand_eye_source=source)
    logic = SupervisorLogic("ibuvs-r", world.kinematics, config, DT)
    jac = TrueJacobianWithModel(world.image_jacobian(poses[0]), model=model)
    state, *_ = _run_until(
        logic, logic.initial_state(), world, poses[0].copy(), 0.0, lambda s: s.phase in (Phase.PLAN, Phase.FAILED),
        max_steps=4000, jac=jac,
    )
    return state


def test_hand_eye_term_from_the_camera_model_at_its_taught_pose(world, poses):
    """With the estimator's model, x comes from the taught pose the model implies (no pose is given)."""
    state = _calibrate(world, poses, "model", _true_camera_model(world))
    assert state.phase == Phase.PLAN, state.reason
    truth = world.true_hand_eye_term(world.scenario.X_WC_desired())
    assert np.linalg.norm(state.hand_eye_term - truth) / np.linalg.norm(truth) < 1e-6
    assert any("hand-eye term from the camera model" in e for e in state.events)
    assert state.hand_eye_source == "model"


def test_a_model_that_cannot_reproject_the_taught_image_is_not_used(world, poses):
    bad = _true_camera_model(world, plane_shift_m=0.05)
    auto = _calibrate(world, poses, "auto", bad)
    assert auto.phase == Phase.PLAN, auto.reason
    assert any("camera model not used for the hand-eye term" in e and "px RMS" in e for e in auto.events)
    truth = world.true_hand_eye_term(world.scenario.X_WC_desired())
    assert np.linalg.norm(auto.hand_eye_term - truth) / np.linalg.norm(truth) < 1e-4  # the homographies' x
    assert auto.hand_eye_source == "homography"
    strict = _calibrate(world, poses, "model", bad)
    assert strict.phase == Phase.FAILED and "hand-eye term: taught pose reprojects" in strict.reason
    none = _calibrate(world, poses, "model", None)
    assert none.phase == Phase.FAILED and "no camera model" in none.reason


def _window(rng, n=11, num=20, bias_px=0.0, sigma=0.0, trend_px=0.0, speed=0.0):
    e = [np.full(2 * num, bias_px) + trend_px * (n - 1 - k) / (n - 1) + rng.normal(scale=sigma, size=2 * num)
         if sigma else np.full(2 * num, bias_px) + trend_px * (n - 1 - k) / (n - 1) for k in range(n)]
    return tuple((x, np.full(6, speed)) for x in e)


def test_settle_test_holds_noise_free_features_to_the_tolerance():
    rng = np.random.default_rng(0)
    tol = 0.15
    assert settle_test(_window(rng, bias_px=0.09), tol, 2e-3)[0]  # RMS per point 0.127 px
    assert not settle_test(_window(rng, bias_px=0.12), tol, 2e-3)[0]  # 0.17 px
    assert not settle_test(_window(rng, bias_px=0.09, speed=5e-3), tol, 2e-3)[0]  # still moving
    # A slow convergence trend is not mistaken for noise: 0.4 px to 0.1 px over the window.
    assert not settle_test(_window(rng, bias_px=0.1, trend_px=0.3), tol, 2e-3)[0]


def test_settle_test_does_not_ask_noisy_features_for_what_averaging_cannot_give():
    rng = np.random.default_rng(1)
    tol = 0.15
    passed = [settle_test(_window(rng, sigma=0.5), tol, 2e-3)[0] for _ in range(200)]
    # Zero-mean 0.5 px noise (instantaneous RMS 0.7 px, far above the tolerance) settles
    # nearly always; a real 1 px offset under the same noise never does.
    assert np.mean(passed) > 0.95
    assert not any(settle_test(_window(rng, bias_px=0.7, sigma=0.5), tol, 2e-3)[0] for _ in range(200))


def _u_per_x_rotation_jacobian(kin: RobotKinematics, q0: np.ndarray, num_points: int) -> JacobianEstimate:
    """A model J = L J_F whose L moves the u of every one of ``num_points`` servo points by
    +100 px per rad about the tool's x axis (and nothing else)."""
    L = np.zeros((2 * num_points, 6))
    L[0::2, 0] = 100.0
    J = L @ kin.tool_jacobian(q0)
    sv = np.linalg.svd(J, compute_uv=False)[:6]
    return JacobianEstimate(J=J, row_valid=np.ones(2 * num_points, bool), initialized=True, singular_values=sv,
                            condition_number=float(sv[0] / max(sv[-1], 1e-12)), updates=0, space="tool",
                            method="model")


def test_calibration_rotations_keep_the_rig_edges_in_view_too() -> None:
    # Rotating about the tool's x axis moves every point +100 px/rad in u (J = L J_F, L known).
    # Marks alone allow the full +25 deg; a rig edge near the right border allows only ~2.9 deg
    # that way, and a mark near the left border ~14.3 deg the other way: the plan must take the
    # larger of the two that keep everything in view, and say it is smaller than configured.
    kin = RobotKinematics()
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    marks = np.array([[40.0, 240.0], [200.0, 100.0], [300.0, 200.0], [350.0, 300.0]])
    edges = np.array([[[540.0, 240.0], [620.0, 240.0]]])  # midpoint u = 580, half length 40 px
    features = ImageFeatures(points=marks, point_valid=np.ones(4, bool), segments=edges, segment_valid=np.ones(1, bool),
                        segment_direction=np.zeros(1, int), image_size=(640, 480))
    jac = _u_per_x_rotation_jacobian(kin, q0, 5)  # 4 marks + 1 edge midpoint
    config = SupervisorConfig(calibration_axes=((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), calibration_angle_deg=25.0,
                              keep_in_view_px=15.0)
    logic = SupervisorLogic("ibuvs-r", kin, config, 0.05)
    state = SupervisorState(phase=Phase.CALIBRATE, history=(("calibrate", 0.0),), step="next", q_start=q0,
                            y_start=features, last_seen=marks.copy())
    inputs = SupervisorInputs(t=1.0, features=features, desired=features, q=q0, v=np.zeros(6), jacobian=jac,
                              error_rms_px=10.0)
    new = logic.step(state, inputs)
    assert new.step == "rotate", new.reason
    achieved = twist_between(kin.tool_pose(q0), RigidTransform(new.motion.X_target))
    angle_deg = float(np.degrees(np.linalg.norm(achieved[:3]))) * np.sign(achieved[0])
    assert -15.0 < angle_deg < -13.0  # (40 - 15) px / 100 px/rad = 14.3 deg, on a 1 deg grid
    assert "smaller than the 25 deg aimed for" in new.events[-1]


def test_after_a_repeated_probe_the_calibration_rotations_aim_further() -> None:
    # The probe was repeated (noisy features): the rotation aims for noisy_calibration_angle_deg
    # instead of calibration_angle_deg. Every point moves +100 px/rad in u about the tool's x axis
    # and the marks (u 200-300) stay in view for far more than 40 deg either way, so the aim binds.
    kin = RobotKinematics()
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    marks = np.array([[200.0, 100.0], [240.0, 200.0], [280.0, 300.0], [300.0, 380.0]])
    features = ImageFeatures(points=marks, point_valid=np.ones(4, bool), segments=np.zeros((0, 2, 2)),
                             segment_valid=np.zeros(0, bool), segment_direction=np.zeros(0, int), image_size=(640, 480))
    jac = _u_per_x_rotation_jacobian(kin, q0, 4)
    config = SupervisorConfig(calibration_axes=((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), calibration_angle_deg=25.0,
                              noisy_calibration_angle_deg=40.0, keep_in_view_px=15.0)
    logic = SupervisorLogic("ibuvs-r", kin, config, 0.05)
    inputs = SupervisorInputs(t=1.0, features=features, desired=features, q=q0, v=np.zeros(6), jacobian=jac,
                              error_rms_px=10.0)

    def first_rotation_deg(probe_scale: float) -> tuple[float, str]:
        state = SupervisorState(phase=Phase.CALIBRATE, history=(("calibrate", 0.0),), step="next", q_start=q0,
                                y_start=features, last_seen=marks.copy(), probe_scale=probe_scale)
        new = logic.step(state, inputs)
        assert new.step == "rotate", new.reason
        achieved = twist_between(kin.tool_pose(q0), RigidTransform(new.motion.X_target))
        return float(np.degrees(np.linalg.norm(achieved[:3]))), new.events[-1]

    clean, said = first_rotation_deg(1.0)
    assert clean == pytest.approx(25.0, abs=0.1) and "aimed" not in said and "repeated" not in said
    noisy, said = first_rotation_deg(4.0)
    assert noisy == pytest.approx(40.0, abs=0.1) and "40 deg: the probe was repeated" in said
    with pytest.raises(ValueError, match="noisy_calibration_angle_deg"):
        SupervisorConfig(min_calibration_angle_deg=8.0, noisy_calibration_angle_deg=5.0)


def _calibration_step(config, q0, L_columns: dict[int, float], marks: np.ndarray, model=None):
    """One CALIBRATE 'next' step with J = L J_F, L moving every mark's u by the given px/rad
    per tool rotation axis (0 x, 1 y, 2 z)."""
    kin = RobotKinematics()
    features = ImageFeatures(points=marks, point_valid=np.ones(len(marks), bool), image_size=(640, 480))
    L = np.zeros((2 * len(marks), 6))
    for axis, px_per_rad in L_columns.items():
        L[0::2, axis] = px_per_rad
    J = L @ kin.tool_jacobian(q0)
    sv = np.linalg.svd(J, compute_uv=False)[:6]
    jac = JacobianEstimate(J=J, row_valid=np.ones(len(L), bool), initialized=True, singular_values=sv,
                           condition_number=10.0, updates=0, space="tool", method="model", model=model)
    logic = SupervisorLogic("ibuvs-r", kin, config, 0.05)
    state = SupervisorState(phase=Phase.CALIBRATE, history=(("calibrate", 0.0),), step="next", q_start=q0,
                            y_start=features, last_seen=marks.copy())
    inputs = SupervisorInputs(t=1.0, features=features, desired=features, q=q0, v=np.zeros(6), jacobian=jac,
                              error_rms_px=10.0)
    return kin, logic.step(state, inputs)


MARKS_CENTRED = np.array([[280.0, 200.0], [360.0, 200.0], [360.0, 280.0], [280.0, 280.0]])


def test_calibration_rotations_keep_every_joint_inside_its_limits() -> None:
    """Rotating about the tool z axis turns the last joint one for one: 5 deg below its
    upper limit, +25 deg would pass it, so the plan turns the other way (the old plan
    took +25 deg and the arm stalled at the limit until 'move did not arrive')."""
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 355.0])
    config = SupervisorConfig(calibration_axes=((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)), calibration_angle_deg=25.0)
    kin, new = _calibration_step(config, q0, {2: 50.0}, MARKS_CENTRED)
    assert new.step == "rotate"
    achieved = twist_between(kin.tool_pose(q0), RigidTransform(new.motion.X_target))
    assert achieved[2] == pytest.approx(np.radians(-25.0), abs=1e-6)


def test_a_calibration_axis_that_cannot_turn_is_replaced_by_one_that_can() -> None:
    """Any turn about z takes the marks out of view at once (20 000 px/rad, a mark 20 px
    from the border); the rotation is made about another tool axis, and says so."""
    marks = np.vstack([MARKS_CENTRED, [[20.0, 240.0]]])
    config = SupervisorConfig(calibration_axes=((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)), calibration_angle_deg=25.0)
    kin, new = _calibration_step(config, np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0]), {2: 20000.0}, marks)
    assert new.step == "rotate"
    achieved = twist_between(kin.tool_pose(np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])),
                             RigidTransform(new.motion.X_target))
    assert abs(achieved[2]) < 1e-6 and np.degrees(np.linalg.norm(achieved[:3])) == pytest.approx(25.0, abs=1e-6)
    assert "instead of [0.0, 0.0, 1.0]" in new.events[-1]
    assert new.calibration_axes_used[-1] != (0.0, 0.0, 1.0)


def test_a_calibration_rotation_at_rest_short_of_its_turn_is_a_stall_said_so() -> None:
    """At rest 5 deg short of the 25 deg turn for over a second: the arm cannot go on; the
    rotation stops there and says why. At rest 0.1 deg short it is done (no event)."""
    config = SupervisorConfig(calibration_axes=((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)), calibration_angle_deg=25.0)
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    kin, rotating = _calibration_step(config, q0, {2: 50.0}, MARKS_CENTRED)
    assert rotating.step == "rotate"
    logic = SupervisorLogic("ibuvs-r", kin, config, 0.05)
    X_target = RigidTransform(rotating.motion.X_target)
    turn = np.degrees(twist_between(kin.tool_pose(q0), X_target)[2])  # about tool z: the last joint
    assert abs(turn) == pytest.approx(25.0, abs=1e-6)
    jac = JacobianEstimate(J=np.zeros((8, 6)), row_valid=np.ones(8, bool), initialized=True, singular_values=np.ones(6),
                           condition_number=10.0, updates=0, space="tool", method="model")

    def at_rest_short_by(short_deg: float):
        q = q0.copy()
        q[5] += np.radians(np.sign(turn) * (abs(turn) - short_deg))
        assert np.degrees(np.linalg.norm(twist_between(kin.tool_pose(q), X_target)[:3])) == pytest.approx(short_deg, abs=1e-3)
        return logic.step(rotating, SupervisorInputs(t=2.2, features=rotating.y_start, desired=rotating.y_start, q=q,
                                                     v=np.zeros(6), jacobian=jac, error_rms_px=10.0))

    stalled = at_rest_short_by(5.0)
    assert stalled.step == "hold_rotated"
    assert "stopped early: the arm stopped short of it" in stalled.events[-1]
    done = at_rest_short_by(0.1)
    assert not [e for e in done.events if "stopped early" in e], done.events
    # It went on to measure the rotation in the same tick: the homographies, which these
    # four synthetic marks without rig edges cannot give (a stall would be holding still).
    assert done.reason.startswith("calibration rotation 0: too few vanishing directions"), done.reason


def test_a_calibration_rotation_that_creeps_stops_where_it_is_at_half_the_move_timeout() -> None:
    """Near a stretched-out arm the rotation's joint speeds are cut and the arm creeps, never
    at rest, never there (3 IBUVS-R failures of 300 in the domain study: "calibrate move did
    not arrive in 10 s"). At half the move timeout it stops where it is and goes on with the
    rotation it made (or the camera model), instead of failing at the timeout."""
    config = SupervisorConfig(calibration_axes=((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)), calibration_angle_deg=25.0)
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    kin, rotating = _calibration_step(config, q0, {2: 50.0}, MARKS_CENTRED)
    assert rotating.step == "rotate"
    logic = SupervisorLogic("ibuvs-r", kin, config, 0.05)
    features = rotating.y_start
    q_part = q0.copy()
    q_part[5] += np.radians(10.0)  # 10 of the 25 deg, still moving
    v = np.zeros(6)
    v[5] = np.radians(1.0)
    sv = np.ones(6)
    jac = JacobianEstimate(J=np.zeros((8, 6)), row_valid=np.ones(8, bool), initialized=True, singular_values=sv,
                           condition_number=10.0, updates=0, space="tool", method="model")

    def at(t: float):
        return logic.step(rotating, SupervisorInputs(t=t, features=features, desired=features, q=q_part, v=v,
                                                     jacobian=jac, error_rms_px=10.0))

    assert at(1.0 + 0.5 * config.move_timeout_s - 0.1).step == "rotate"  # moving: keep going
    stopped = at(1.0 + 0.5 * config.move_timeout_s + 0.1)
    assert stopped.step == "hold_rotated" and stopped.phase == Phase.CALIBRATE
    assert "stopped early: the arm is not there after 5 s" in stopped.events[-1]
    # Held in joint space where it is, with a move timeout of its own.
    assert stopped.motion.kind == "joint" and stopped.step_started == pytest.approx(1.0 + 0.5 * config.move_timeout_s + 0.1)
    np.testing.assert_allclose(stopped.motion.q_ref, q_part, atol=0)


def test_with_no_safe_rotation_the_camera_model_gives_the_hand_eye_term(world) -> None:
    """Every axis would take a mark out of view at once: with a camera model the
    rotations are skipped (said), without one the minimum rotation is tried."""
    marks = np.vstack([MARKS_CENTRED, [[20.0, 240.0]]])
    config = SupervisorConfig(calibration_angle_deg=25.0)
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    blocked = {0: 20000.0, 1: 17000.0, 2: 23000.0}  # no candidate axis cancels them
    _, tried = _calibration_step(config, q0, blocked, marks)
    assert tried.step == "rotate" and "smaller than the 25 deg aimed for" in tried.events[-1]
    _, skipped = _calibration_step(config, q0, blocked, marks, model=_true_camera_model(world))
    assert any("skipped: no tool axis turns 8 deg" in e for e in skipped.events), skipped.events
    assert skipped.step != "rotate"


def _hide(f: ImageFeatures, marks) -> ImageFeatures:
    valid = f.point_valid.copy()
    valid[list(marks)] = False
    return replace(f, points=np.where(valid[:, None], f.points, np.nan), point_valid=valid)


def test_too_few_marks_hold_the_arm_still_then_it_resumes_with_a_re_plan_or_stops(world, poses):
    q = poses[0]
    config = SupervisorConfig(lost_feature_steps=2, lost_hold_s=1.0)
    logic = SupervisorLogic("ibuvs-c", world.kinematics, config, DT)
    hidden = _hide(world.features(q), range(4))  # 4 of 8 seen, the servo needs 5
    state = _servoing_state(logic, world, q)
    requests = state.plan_request
    for k in range(4):
        state = logic.step(state, _inputs(world, q, 0.1 + DT * k, error=3.0, features=hidden))
    assert state.phase == Phase.TRACK and state.hold.startswith("only 4 marks seen (P0, P1, P2, P3 not seen)")
    assert logic.status(state).hold == state.hold
    assert any("holding still: only 4 marks seen" in e for e in state.events)
    back = logic.step(state, _inputs(world, q, 0.4, error=3.0))
    assert back.phase == Phase.TRACK and back.hold == ""
    assert back.plan_request == requests + 1, "a track resumes with a plan from the image seen then"
    assert any("resuming after holding still" in e for e in back.events)
    assert any(f"re-plan {requests + 1} from the current image" in e for e in back.events)
    for k in range(30):
        state = logic.step(state, _inputs(world, q, 0.3 + DT * k, error=3.0, features=hidden))
        if state.phase == Phase.FAILED:
            break
    assert state.phase == Phase.FAILED
    assert state.reason.startswith("features lost: P0, P1, P2, P3 (only 4 marks seen for 1.0 s; the servo needs 5)")


def test_stale_camera_frames_hold_the_arm_still_and_a_frozen_camera_stops_it(world, poses):
    config = SupervisorConfig(frame_timeout_s=0.2, max_frozen_s=1.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    q = np.array(poses[0], dtype=float)
    state = _servoing_state(logic, world, q)
    frozen = world.features(q)
    # The arm at rest sees the same image for 3 s: that is no frozen camera.
    for k in range(60):
        state = logic.step(state, _inputs(world, q, 0.1 + DT * k, error=3.0, features=frozen))
    assert state.phase == Phase.TRACK and state.hold == "" and not any("camera" in e for e in state.events)
    # The joints move but the image does not: stale after frame_timeout_s, the arm holds still.
    t = 3.1
    qdot = np.full(6, 0.02)
    held_at = None
    for k in range(8):
        q = q + qdot * DT
        t += DT
        state = logic.step(state, _inputs(world, q, t, error=3.0, features=frozen))
        if state.hold and held_at is None:
            held_at = t
    assert held_at is not None and state.hold.startswith("no new camera frame")
    assert held_at - 3.1 <= 0.2 + 2 * DT + 1e-9, "within a frame timeout of the first moved tick"
    assert any("no new camera frame" in e for e in state.events)
    # A new frame: the servo resumes.
    state = logic.step(state, _inputs(world, q, t + DT, error=3.0))
    assert state.hold == "" and any("a new camera frame after" in e for e in state.events)
    # Frozen for longer than max_frozen_s: it stops and says so.
    frozen, t = world.features(q), t + DT
    for k in range(40):
        q = q + qdot * DT
        t += DT
        state = logic.step(state, _inputs(world, q, t, error=3.0, features=frozen))
        if state.phase == Phase.FAILED:
            break
    assert state.phase == Phase.FAILED and state.reason.startswith("camera frozen: no new frame for 1.0")


def test_off_the_plan_by_more_than_replan_error_px_re_plans_at_most_once_per_interval(world, poses):
    q = poses[0]
    config = SupervisorConfig(replan_error_px=8.0, replan_min_interval_s=1.0)
    logic = SupervisorLogic("ibuvs-c", world.kinematics, config, DT)
    state = replace(_servoing_state(logic, world, q), last_plan_time=0.0)
    status = _plan_status(request=state.plan_request)
    state = logic.step(state, _inputs(world, q, 0.5, error=20.0, plan_status=status))
    assert state.plan_request == status.request, "not within replan_min_interval_s of the plan"
    state = logic.step(state, _inputs(world, q, 1.05, error=5.0, plan_status=status))
    assert state.plan_request == status.request, "on the plan"
    state = logic.step(state, _inputs(world, q, 1.1, error=20.0, plan_status=status))
    assert state.plan_request == status.request + 1
    assert any("20.0 px off the plan" in e for e in state.events)
    status = _plan_status(request=state.plan_request)
    state = logic.step(state, _inputs(world, q, 1.6, error=20.0, plan_status=status))
    assert state.plan_request == status.request, "once per interval"


def _plan_status(request: int):
    from uvs.systems.trajectory_generator import PlanStatus

    return replace(PlanStatus.none(), plan_id=max(request, 1), request=float(request), start_time=0.0, duration=10.0,
                   active=True)


def test_a_mark_found_near_the_border_while_tracking_re_plans_from_the_current_image(world, poses):
    q = poses[0]
    logic = SupervisorLogic("ibuvs-r", world.kinematics, SupervisorConfig(replan_border_px=5.0), DT)
    state = replace(_servoing_state(logic, world, q), last_plan_time=0.0)
    status = _plan_status(request=state.plan_request)
    f = world.features(q)
    inside = logic.step(state, _inputs(world, q, 1.5, error=0.5, plan_status=status, features=f))
    assert inside.plan_request == state.plan_request  # every mark well inside: the plan goes on
    near = f.points.copy()
    near[3] = [f.image_size[0] - 3.0, near[3, 1]]  # P3 drifted to 3 px from the right border
    state = logic.step(state, _inputs(world, q, 1.5, error=0.5, plan_status=status, features=replace(f, points=near)))
    assert state.plan_request == status.request + 1 and state.hold  # holds still until the new plan is in
    assert any("P3 nearer the image border than 5 px (P3 at 3.0 px)" in e for e in state.events), state.events


def test_a_hold_while_settling_does_not_count_against_the_settle_timeout(world, poses):
    q = poses[0]
    config = SupervisorConfig(lost_feature_steps=1, lost_hold_s=3.0, settle_timeout_s=1.0)
    logic = SupervisorLogic("ibuvs", world.kinematics, config, DT)
    state = logic._enter(_servoing_state(logic, world, q), Phase.SETTLE, 0.0)
    hidden = _hide(world.features(q), range(4))
    t = 0.0
    for _ in range(40):  # 2 s held, twice the settle timeout
        t += DT
        state = logic.step(state, _inputs(world, q, t, error=3.0, features=hidden))
    assert state.phase == Phase.SETTLE and state.hold
    t += DT
    state = logic.step(state, _inputs(world, q, t, error=3.0))
    assert state.phase == Phase.SETTLE and not state.hold, state.reason  # the timeout waited
    for _ in range(25):  # ... and then runs: 1 s more without settling fails it
        t += DT
        state = logic.step(state, _inputs(world, q, t, error=3.0))
    assert state.phase == Phase.FAILED and state.reason.startswith("did not settle: no progress for 1 s"), state.reason


def test_rows_that_j_does_not_explain_are_found_and_noisy_rows_are_not() -> None:
    """A cycle's row whose J row is wrong (it predicts +-100 px for a dither that moves it +-3 px)
    is left out; Gaussian noise of any level in every row leaves none out (200 draws), and so do
    noise-free rows whose linear model is off by a few hundredths of a pixel."""
    from uvs.systems.refinement import ACROSS_EDGE, ALONG_EDGE, MARK, row_noise, unexplained_rows

    rng = np.random.default_rng(11)
    kinds = np.array([MARK] * 16 + [ACROSS_EDGE, ALONG_EDGE] * 4)
    rows = np.ones(len(kinds), dtype=bool)
    for draw in range(200):
        Q = 0.01 * rng.standard_normal((16, 6))
        J = rng.uniform(-300, 300, (len(kinds), 6))
        noise = rng.choice([0.0, 0.1, 0.5, 1.0, 2.0])
        Y = Q @ J.T + noise * rng.standard_normal((16, len(kinds)))
        if noise == 0.0:
            Y += 0.03 * rng.standard_normal(Y.shape)  # second-order terms of a noise-free cycle
        assert not unexplained_rows(row_noise(Q, Y, J), kinds, rows).any(), (draw, noise)
        wrong = J.copy()
        wrong[17] *= 30.0  # an along-edge row's J, 30 x too large
        found = unexplained_rows(row_noise(Q, Y, wrong), kinds, rows)
        assert found[17] and found.sum() == 1, (draw, noise, np.flatnonzero(found))
    # Rows not used are never reported.
    assert not unexplained_rows(row_noise(Q, Y, wrong), kinds, rows & (np.arange(len(kinds)) != 17)).any()


def test_ibuvs_c_makes_the_calibration_rotations_as_model_rotations_says() -> None:
    """IBUVS-C's camera model gets the calibration rotations as samples after every probe
    ("always", the default), or only after a repeated one (noisy features, "noisy"), or
    never; then it plans with no hand-eye term."""
    kin = RobotKinematics()
    q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
    marks = np.array([[200.0, 100.0], [240.0, 200.0], [280.0, 300.0], [300.0, 380.0]])
    features = ImageFeatures(points=marks, point_valid=np.ones(4, bool), segments=np.zeros((0, 2, 2)),
                             segment_valid=np.zeros(0, bool), segment_direction=np.zeros(0, int), image_size=(640, 480))
    inputs = SupervisorInputs(t=3.0, features=features, desired=features, q=q0, v=np.zeros(6),
                              jacobian=JacobianEstimate.uninitialized(4, 6), error_rms_px=10.0)

    def after_probe(probe_scale: float, config: SupervisorConfig = SupervisorConfig()) -> SupervisorState:
        logic = SupervisorLogic("ibuvs-c", kin, config, 0.05)
        state = SupervisorState(phase=Phase.PROBE, history=(("probe", 0.0),), step="return", q_start=q0,
                                y_start=features, last_seen=marks.copy(), probe_scale=probe_scale,
                                motion=Motion(kind="joint", q_ref=q0))
        return logic.step(state, inputs)

    assert after_probe(1.0).phase is Phase.CALIBRATE
    assert after_probe(4.0).phase is Phase.CALIBRATE
    assert after_probe(1.0, SupervisorConfig(model_rotations="noisy")).phase is Phase.PLAN
    assert after_probe(4.0, SupervisorConfig(model_rotations="noisy")).phase is Phase.CALIBRATE
    for probe_scale in (1.0, 4.0):
        assert after_probe(probe_scale, SupervisorConfig(model_rotations="never")).phase is Phase.PLAN
    # Its rotations done, IBUVS-C plans: no homographies, no hand-eye term.
    logic = SupervisorLogic("ibuvs-c", kin, SupervisorConfig(), 0.05)
    done = SupervisorState(phase=Phase.CALIBRATE, history=(("calibrate", 0.0),), step="next", index=2, q_start=q0,
                           y_start=features, last_seen=marks.copy(), probe_scale=4.0, calibration_angles_deg=(40.0, 40.0))
    planned = logic.step(done, inputs)
    assert planned.phase is Phase.PLAN and planned.hand_eye_source == "" and planned.hand_eye_term is None
    assert "IBUVS-C needs no hand-eye term" in planned.events[-1]
    with pytest.raises(ValueError, match="model_rotations"):
        SupervisorConfig(model_rotations="sometimes")
