"""JacobianEstimator and its pure functions, against a synthetic ground truth:
a random pinhole camera on a random hand-eye mount of the real arm model,
looking at random 3-D points; the true J_q comes from central differences of
the true feature function y(q) (a different computation from the estimator's)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from arm_camera import Q0, ArmCamera
from uvs.systems.features import ImageFeatures
from uvs.systems.jacobian_estimator import (
    JacobianEstimate,
    JacobianEstimator,
    JacobianEstimatorConfig,
    ProbeSums,
    batch_jacobian,
    broyden_update,
    kalman_update,
    rls_update,
    solve_probe_sums,
)
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import RobotKinematics, twist_between

NUM_POINTS = 8
METHODS = ("broyden", "rls", "kalman")
SPACES = ("joint", "tool")


@pytest.fixture(scope="module")
def kinematics() -> RobotKinematics:
    return RobotKinematics()


@pytest.fixture(scope="module")
def cam(kinematics) -> ArmCamera:
    return ArmCamera(kinematics, seed=1)


def rel(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.linalg.norm(A - B) / np.linalg.norm(B))


def input_steps(kin: RobotKinematics, qs: list[np.ndarray], space: str) -> np.ndarray:
    """(K, 6) du between consecutive joint samples: dq, or the tool's body twist."""
    if space == "joint":
        return np.diff(np.array(qs), axis=0)
    return np.array([twist_between(kin.tool_pose(a), kin.tool_pose(b)) for a, b in zip(qs[:-1], qs[1:])])


def to_joint(kin: RobotKinematics, estimate: np.ndarray, q: np.ndarray, space: str) -> np.ndarray:
    return estimate if space == "joint" else estimate @ kin.tool_jacobian(q)


def probe_sequence(delta_deg: float = 1.5, repeats: int = 1) -> list[np.ndarray]:
    """Q0, then each joint out by delta and back, ``repeats`` times."""
    seq = [Q0.copy()]
    for _ in range(repeats):
        for i in range(6):
            e = np.zeros(6)
            e[i] = np.radians(delta_deg)
            seq += [Q0 + e, Q0.copy()]
    return seq


# --------------------------------------------------------------------------
# Config


@pytest.mark.parametrize(
    "field,value",
    [
        ("method", "newton"),
        ("space", "camera"),
        ("broyden_gain", 0.0),
        ("broyden_gain", 1.5),
        ("forgetting", 0.0),
        ("forgetting", 1.01),
        ("process_noise", -1.0),
        ("measurement_noise_px", 0.0),
        ("min_joint_step_rad", -1e-3),
        ("min_twist_step", math.nan),
        ("initial_covariance", 0.0),
        ("max_covariance", 1.0),
        ("max_condition", 1.0),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        JacobianEstimatorConfig(**{field: value})


# --------------------------------------------------------------------------
# batch_jacobian


@pytest.mark.parametrize("space", SPACES)
def test_batch_jacobian_from_out_and_back_probe_matches_truth(cam, space):
    seq = probe_sequence(1.5)
    du = input_steps(cam.kin, seq, space)
    dy = np.diff(np.array([cam.y(q) for q in seq]), axis=0)
    J, ok = batch_jacobian(du, dy, np.ones(dy.shape, bool))
    assert ok.all()
    err = rel(to_joint(cam.kin, J, Q0, space), cam.J(Q0))
    # Measured 1.1 % in both spaces: the out-and-back pairs average a forward
    # and a backward difference of the same step, so the error is O(delta).
    assert err < 0.02, err


@pytest.mark.parametrize("space", SPACES)
def test_batch_jacobian_degrades_gracefully_with_noise(cam, space):
    seq = probe_sequence(1.5, repeats=2)
    du = input_steps(cam.kin, seq, space)
    y_true = np.array([cam.y(q) for q in seq])
    J_free, _ = batch_jacobian(du, np.diff(y_true, axis=0), np.ones((len(seq) - 1, 16), bool))
    err_free = rel(to_joint(cam.kin, J_free, Q0, space), cam.J(Q0))
    errs = []
    for seed in range(5):
        noisy = y_true + np.random.default_rng(seed).normal(scale=0.05, size=y_true.shape)
        J, ok = batch_jacobian(du, np.diff(noisy, axis=0), np.ones((len(seq) - 1, 16), bool))
        assert ok.all()
        errs.append(rel(to_joint(cam.kin, J, Q0, space), cam.J(Q0)))
    # Measured: 1.1 % noise-free, 1.15-1.23 % with 0.05 px noise.
    assert max(errs) < err_free + 0.01, (err_free, errs)


def test_batch_jacobian_uses_only_pairs_valid_at_both_ends(cam):
    seq = probe_sequence(1.5, repeats=2)  # 24 pairs
    du = input_steps(cam.kin, seq, "joint")
    dy = np.diff(np.array([cam.y(q) for q in seq]), axis=0)
    valid = np.ones(dy.shape, bool)
    valid[12:, 0:2] = False  # point 0 lost in the second half: still 12 pairs
    valid[5:, 2:4] = False  # point 1 kept for 5 pairs only: too few for 6 unknowns
    dy[~valid] = np.nan  # what is invalid must not be read
    J, ok = batch_jacobian(du, dy, valid)
    assert ok[0:2].all() and not ok[2:4].any() and ok[4:].all()
    assert np.all(J[2:4] == 0.0)
    J_true = cam.J(Q0)
    assert rel(J[ok], J_true[ok]) < 0.02


def test_batch_jacobian_refuses_an_ill_conditioned_probe(cam):
    # Only joints 0-4 move: the regressor has rank 5, no row can be fitted.
    seq = probe_sequence(1.5)[:11]
    du = input_steps(cam.kin, seq, "joint")
    dy = np.diff(np.array([cam.y(q) for q in seq]), axis=0)
    J, ok = batch_jacobian(du, dy, np.ones(dy.shape, bool))
    assert not ok.any() and np.all(J == 0.0)
    # Nearly collinear steps are refused by the condition number as well.
    du2 = np.vstack([input_steps(cam.kin, probe_sequence(1.5), "joint")[:10], 1e-9 * np.eye(6)[5]])
    dy2 = np.vstack([np.diff(np.array([cam.y(q) for q in probe_sequence(1.5)]), axis=0)[:10], np.zeros(16)])
    _, ok2 = batch_jacobian(du2, dy2, np.ones(dy2.shape, bool))
    assert not ok2.any()


def test_probe_sums_accumulate_like_one_batch(cam):
    seq = probe_sequence(1.5)
    du = input_steps(cam.kin, seq, "tool")
    dy = np.diff(np.array([cam.y(q) for q in seq]), axis=0)
    sums = ProbeSums.empty(16, 6)
    for k in range(du.shape[0]):
        sums = sums.add(du[k], dy[k], np.ones(16, bool))
    J_inc, ok_inc = solve_probe_sums(sums)
    J_all, ok_all = batch_jacobian(du, dy, np.ones(dy.shape, bool))
    assert ok_inc.all() and ok_all.all()
    np.testing.assert_allclose(J_inc, J_all, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------
# Recursive estimators


def random_walk(seed: int, steps: int = 120, step_deg: float = 0.3) -> list[np.ndarray]:
    """A mean-reverting random walk of the joints around Q0 (all directions excited)."""
    rng = np.random.default_rng(seed)
    qs = [Q0.copy()]
    for _ in range(steps):
        d = rng.normal(size=6)
        qs.append(qs[-1] + np.radians(step_deg) * d / np.linalg.norm(d) - 0.1 * (qs[-1] - Q0))
    return qs


def run_estimator(method, space, E, cam, qs, ys, P0=1e4, checkpoints=()):
    """Feeds the steps of (qs, ys) to one estimator; returns E and the J_q errors at the checkpoints."""
    P = P0 * np.eye(6)
    du_all = input_steps(cam.kin, qs, space)
    errs = []
    for k in range(len(qs) - 1):
        du, dy, valid = du_all[k], ys[k + 1] - ys[k], np.ones(16, bool)
        if method == "broyden":
            E = broyden_update(E, du, dy, valid, 0.5)
        elif method == "rls":
            E, P = rls_update(E, P, du, dy, valid, 0.98)
        else:
            E, P = kalman_update(E, P, du, dy, valid, 1.0, 0.5)
        if k + 1 in checkpoints:
            errs.append(rel(to_joint(cam.kin, E, qs[k + 1], space), cam.J(qs[k + 1])))
    return E, errs


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("method", METHODS)
def test_recursive_estimate_converges_from_a_perturbed_start(cam, method, space):
    qs = random_walk(seed=1)
    ys = [cam.y(q) for q in qs]
    rng = np.random.default_rng(7)
    truth0 = cam.J(Q0) if space == "joint" else cam.L(Q0)
    E0 = truth0 * (1.0 + 0.3 * rng.uniform(-1.0, 1.0, truth0.shape))
    err0 = rel(to_joint(cam.kin, E0, Q0, space), cam.J(Q0))
    _, errs = run_estimator(method, space, E0, cam, qs, ys, checkpoints=(1, 20, 40, 80, 120))
    errs = [err0] + errs
    # Measured (err0 0.16-0.18): final 0.8-1.7 %, falling at every checkpoint
    # but for small wiggles once it is near the floor set by the secant error.
    assert errs[-1] < 0.03, errs
    assert errs[3] < 0.5 * errs[0], errs
    for a, b in zip(errs[:-1], errs[1:]):
        assert b < a * 1.5 + 0.005, errs


@pytest.mark.parametrize("method", ("rls", "kalman"))
def test_least_squares_estimators_average_feature_noise(cam, method):
    """With 0.05 px noise on every image, RLS and Kalman average the noise out
    better than Broyden, which follows each noisy secant."""
    qs = random_walk(seed=1)
    noise = np.random.default_rng(9).normal(scale=0.05, size=(len(qs), 16))
    ys = [cam.y(q) + n for q, n in zip(qs, noise)]
    E0 = cam.J(Q0) * (1.0 + 0.3 * np.random.default_rng(7).uniform(-1.0, 1.0, (16, 6)))
    _, (err_b,) = run_estimator("broyden", "joint", E0, cam, qs, ys, checkpoints=(120,))
    _, (err_m,) = run_estimator(method, "joint", E0, cam, qs, ys, checkpoints=(120,))
    # Measured: Broyden 2.6 %, RLS 1.8 %, Kalman 1.7 %.
    assert err_m < 0.03 and err_m < err_b, (err_m, err_b)


def tool_geodesic_joint_path(kin: RobotKinematics, w: np.ndarray, v: np.ndarray, steps: int) -> list[np.ndarray]:
    """Joint samples along a constant body twist [w; v] of the tool over unit
    time from Q0 (resolved rates, 4 substeps per sample)."""
    qs, q = [Q0.copy()], Q0.copy()
    V = np.concatenate([w, v])
    for _ in range(steps):
        for _ in range(4):
            q = q + kin.joint_velocity_for_tool_twist(q, V) / (4 * steps)
        qs.append(q.copy())
    return qs


def broyden_along(cam: ArmCamera, qs: list[np.ndarray], space: str) -> float:
    """J_q error at the end of the path of a Broyden estimate started exact at Q0."""
    E = cam.J(Q0) if space == "joint" else cam.L(Q0)
    du = input_steps(cam.kin, qs, space)
    for k in range(len(qs) - 1):
        E = broyden_update(E, du[k], cam.y(qs[k + 1]) - cam.y(qs[k]), np.ones(16, bool), 0.5)
    return rel(to_joint(cam.kin, E, qs[-1], space), cam.J(qs[-1]))


def test_tool_space_tracks_a_30_degree_wrist_roll_far_better(kinematics):
    """A 30 deg roll of the last joint: J_q changes by ~50 % (the body Jacobian
    of F rotates with the roll), which a joint-space Broyden estimate, excited
    along one direction only, cannot follow; in tool space that part is exact
    kinematics and only L's (image-driven) change is left to track."""
    ratios = []
    for seed in (1, 2, 3):
        cam = ArmCamera(kinematics, seed)
        qs = [Q0 + s * np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 30.0]) for s in np.linspace(0.0, 1.0, 151)]
        e_joint, e_tool = broyden_along(cam, qs, "joint"), broyden_along(cam, qs, "tool")
        assert rel(cam.J(Q0), cam.J(qs[-1])) > 0.4
        ratios.append(e_joint / e_tool)
    # Measured ratios 5.2-7.4 (joint 0.51-0.53, tool 0.07-0.10).
    assert min(ratios) > 3.0, ratios


def test_tool_space_is_not_worse_over_30_degree_tool_rotations(kinematics):
    """Constant-axis 30 deg tool rotations with 0.1 m translations (the kind of
    motion the planned servo makes), random axes: averaged over six cameras
    and paths, the tool-space estimate ends closer to the truth."""
    e_joint, e_tool = [], []
    for seed in range(1, 7):
        cam = ArmCamera(kinematics, seed)
        rng = np.random.default_rng(seed + 100)
        a, t = rng.normal(size=3), rng.normal(size=3)
        w, v = np.radians(30.0) * a / np.linalg.norm(a), 0.1 * t / np.linalg.norm(t)
        qs = tool_geodesic_joint_path(kinematics, w, v, 150)
        e_joint.append(broyden_along(cam, qs, "joint"))
        e_tool.append(broyden_along(cam, qs, "tool"))
    # Measured means: joint 0.36, tool 0.30 (per path: tool better in 5 of 6,
    # 19 % worse in one). Both are far from the truth after such a motion
    # excited along one direction only: the estimator is updated online, this
    # compares how much of the change each space leaves to it.
    assert np.mean(e_tool) <= np.mean(e_joint), (e_joint, e_tool)


# --------------------------------------------------------------------------
# Guards of the recursive updates


def call(method: str, J, P, du, dy, valid, **kw):
    if method == "broyden":
        return broyden_update(J, du, dy, valid, 0.5, **kw), P
    if method == "rls":
        return rls_update(J, P, du, dy, valid, 0.98, **kw)
    return kalman_update(J, P, du, dy, valid, 1.0, 0.5, **kw)


@pytest.mark.parametrize("method", METHODS)
def test_invalid_rows_stay_unchanged(cam, method):
    J_true = cam.J(Q0)
    E = J_true * 1.2
    valid = np.ones(16, bool)
    valid[[4, 5, 10, 11]] = False
    du = np.radians(0.3) * np.array([1.0, -0.5, 0.2, 0.7, -0.3, 0.4])
    dy = cam.y(Q0 + du) - cam.y(Q0)
    dy[[4, 5]] = np.nan
    J1, _ = call(method, E, 1e4 * np.eye(6), du, dy, valid)
    np.testing.assert_array_equal(J1[~valid], E[~valid])
    assert np.abs(J1[valid] - E[valid]).max() > 1.0  # the valid rows did move
    assert np.linalg.norm((J1 - J_true)[valid]) < np.linalg.norm((E - J_true)[valid])


@pytest.mark.parametrize("method", METHODS)
def test_tiny_steps_change_nothing(cam, method):
    E = cam.J(Q0) * 1.2
    P = 1e4 * np.eye(6)
    du = np.full(6, 1e-5)
    dy = cam.y(Q0 + du) - cam.y(Q0) + 0.05  # below threshold: mostly noise
    J1, P1 = call(method, E, P, du, dy, np.ones(16, bool), min_step=1e-4)
    np.testing.assert_array_equal(J1, E)
    np.testing.assert_array_equal(P1, P)
    J2, P2 = call(method, E, P, np.zeros(6), dy, np.ones(16, bool))
    np.testing.assert_array_equal(J2, E)
    np.testing.assert_array_equal(P2, P)


def test_kalman_is_rls_with_additive_covariance_growth(cam):
    """Without process noise the Kalman step equals RLS without forgetting on P / r^2."""
    E, r = cam.J(Q0) * 1.2, 0.5
    P = np.diag([1e3, 2e3, 5e2, 1e3, 4e3, 1e3])
    du = np.radians(0.3) * np.array([1.0, -0.5, 0.2, 0.7, -0.3, 0.4])
    dy = cam.y(Q0 + du) - cam.y(Q0)
    Jk, Pk = kalman_update(E, P, du, dy, np.ones(16, bool), 0.0, r)
    Jr, Pr = rls_update(E, P / r**2, du, dy, np.ones(16, bool), 1.0)
    np.testing.assert_allclose(Jk, Jr, rtol=1e-10)
    np.testing.assert_allclose(Pk, Pr * r**2, rtol=1e-8)


def test_forgetting_wind_up_is_clipped(cam):
    """Exciting a single direction for long makes RLS's P grow as lambda^-k in
    the others; it is clipped, and the estimate stays finite."""
    E, P = cam.J(Q0), 1e4 * np.eye(6)
    du = np.radians(0.3) * np.eye(6)[0]
    for _ in range(3000):
        E, P = rls_update(E, P, du, E @ du, np.ones(16, bool), 0.9, max_covariance=1e8)
    assert np.all(np.isfinite(E)) and np.linalg.eigvalsh(P).max() <= 1e8 * (1 + 1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_huge_feature_steps_and_all_rows_invalid_stay_finite(cam, method):
    E, P = cam.J(Q0), 1e4 * np.eye(6)
    du = np.full(6, 1e-6)
    J1, P1 = call(method, E, P, du, np.full(16, 1e300), np.ones(16, bool))
    assert np.all(np.isfinite(J1)) and np.all(np.isfinite(P1))
    J2, P2 = call(method, E, P, du * 1e3, np.ones(16), np.zeros(16, bool))
    np.testing.assert_array_equal(J2, E)
    np.testing.assert_array_equal(P2, P)


finite = st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    method=st.sampled_from(METHODS),
    J=hnp.arrays(float, (6, 3), elements=st.floats(-1e6, 1e6)),
    p_diag=hnp.arrays(float, 3, elements=st.floats(1e-12, 1e12)),
    du=hnp.arrays(float, 3, elements=st.one_of(st.just(0.0), st.floats(-1e3, 1e3), st.floats(-1e-8, 1e-8))),
    dy=hnp.arrays(float, 6, elements=st.one_of(finite, st.just(math.nan))),
    valid=hnp.arrays(bool, 6),
)
def test_updates_never_produce_nan_or_inf(method, J, p_diag, du, dy, valid):
    P = np.diag(p_diag)
    J1, P1 = call(method, J, P, du, dy, valid, min_step=1e-9)
    assert np.all(np.isfinite(J1)) and np.all(np.isfinite(P1))
    untouched = ~valid | ~np.isfinite(dy)
    np.testing.assert_array_equal(J1[untouched], J[untouched])
    np.testing.assert_allclose(P1, P1.T, rtol=0, atol=1e-9 * max(1.0, np.abs(P1).max()))


@settings(max_examples=60, deadline=None)
@given(
    du=hnp.arrays(float, (8, 3), elements=st.one_of(st.just(0.0), st.floats(-1e3, 1e3))),
    dy=hnp.arrays(float, (8, 4), elements=st.one_of(finite, st.just(math.nan))),
    valid=hnp.arrays(bool, (8, 4)),
)
def test_batch_jacobian_never_produces_nan(du, dy, valid):
    J, ok = batch_jacobian(du, dy, valid)
    assert np.all(np.isfinite(J)) and np.all(J[~ok] == 0.0)


# --------------------------------------------------------------------------
# The LeafSystem


class ScriptedArm(LeafSystem):
    """Test source: joint_state, features and phase as functions of time,
    from the ground truth (what the plant, detector and Supervisor would give)."""

    def __init__(self, cam: ArmCamera, q_of_t, phase_of_t, valid_of_t=None, noise_of_t=None) -> None:
        super().__init__()
        self._cam, self._q, self._phase, self._valid = cam, q_of_t, phase_of_t, valid_of_t
        self._noise = noise_of_t
        model = cam.features(Q0)
        self.DeclareAbstractOutputPort("features", lambda: AbstractValue.Make(model), self._calc_features)
        self.DeclareVectorOutputPort("joint_state", BasicVector(12), self._calc_state)
        self.DeclareVectorOutputPort("phase", BasicVector(1), self._calc_phase)

    def _calc_features(self, context, output):
        t = context.get_time()
        f = self._cam.features(self._q(t), None if self._valid is None else self._valid(t))
        sigma = 0.0 if self._noise is None else self._noise(t)
        if sigma > 0:  # the same noise whenever time t is evaluated again
            noise = np.random.default_rng(int(round(t * 1e6))).normal(scale=sigma, size=f.points.shape)
            f = ImageFeatures(points=f.points + noise, point_valid=f.point_valid)
        output.set_value(f)

    def _calc_state(self, context, output):
        output.SetFromVector(np.concatenate([self._q(context.get_time()), np.zeros(6)]))

    def _calc_phase(self, context, output):
        output.SetAtIndex(0, float(self._phase(context.get_time())))


def probe_motion(t: float, start: float = 0.1, per_joint: float = 0.2, amplitude_deg: float = 1.5) -> np.ndarray:
    """Each joint in turn out and back (a sine bump), after ``start``."""
    q = Q0.copy()
    k = int(math.floor((t - start) / per_joint))
    if t >= start and k < 6:
        tau = (t - start - k * per_joint) / per_joint
        q[k] += np.radians(amplitude_deg) * math.sin(math.pi * tau)
    return q


PROBE_END = 0.1 + 6 * 0.2


def schedule(t: float) -> Phase:
    if t < 0.1 - 1e-9:
        return Phase.TEACH
    if t < PROBE_END + 0.05 - 1e-9:
        return Phase.PROBE
    if t < PROBE_END + 0.1 - 1e-9:
        return Phase.PLAN
    return Phase.TRACK


def track_motion(t: float) -> np.ndarray:
    """Probe, then hold, then a 0.4 s sweep of several joints with wiggles."""
    if t < PROBE_END + 0.1:
        return probe_motion(t)
    s = t - PROBE_END - 0.1
    return Q0 + np.radians([8.0, -6.0, 6.0, 10.0, -8.0, 12.0]) * s + np.radians(0.5) * np.sin(
        2 * np.pi * np.array([3.0, 5.0, 7.0, 11.0, 13.0, 17.0]) * s
    )


def build(cam, config, q_of_t=track_motion, phase_of_t=schedule, valid_of_t=None, period=0.01, noise_of_t=None):
    builder = DiagramBuilder()
    src = builder.AddSystem(ScriptedArm(cam, q_of_t, phase_of_t, valid_of_t, noise_of_t))
    est = builder.AddSystem(JacobianEstimator(cam.kin, NUM_POINTS, config, period))
    for name in ("features", "joint_state", "phase"):
        builder.Connect(src.GetOutputPort(name), est.GetInputPort(name))
    diagram = builder.Build()
    return diagram, est


def estimate_at(simulator, diagram, est) -> JacobianEstimate:
    return est.GetOutputPort("jacobian").Eval(est.GetMyContextFromRoot(simulator.get_context()))


@pytest.mark.parametrize("space,method", [("tool", "broyden"), ("joint", "rls"), ("tool", "kalman")])
def test_estimator_initialises_from_the_probe_and_tracks(cam, space, method):
    diagram, est = build(cam, JacobianEstimatorConfig(space=space, method=method))
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_END - 0.05)
    during = estimate_at(simulator, diagram, est)
    assert not during.initialized and np.all(during.J == 0.0) and during.condition_number == math.inf

    simulator.AdvanceTo(PROBE_END + 0.08)  # in PLAN, after the first non-PROBE update
    after = estimate_at(simulator, diagram, est)
    q = track_motion(simulator.get_context().get_time())
    J_true = cam.J(q)
    assert after.initialized and after.row_valid.all() and after.updates == 0
    assert (after.space, after.method) == (space, method)
    # Measured 0.93 % (sine bumps sampled at 100 Hz, many pairs per joint).
    assert rel(after.J, J_true) < 0.03, rel(after.J, J_true)
    sv_true = np.linalg.svd(J_true, compute_uv=False)
    np.testing.assert_allclose(after.singular_values, sv_true, rtol=0.05)
    assert after.condition_number == pytest.approx(sv_true[0] / sv_true[-1], rel=0.1)

    simulator.AdvanceTo(PROBE_END + 0.5)  # 0.4 s of TRACK motion, ~5 deg per joint
    late = estimate_at(simulator, diagram, est)
    q = track_motion(simulator.get_context().get_time())
    assert late.updates > 20
    err, stale = rel(late.J, cam.J(q)), rel(after.J, cam.J(q))
    # Measured: stale (no updates) 10.9 %, tracked 4.1 % (tool Broyden),
    # 5.8 % (joint RLS), 5.9 % (tool Kalman).
    assert err < 0.08 and err < 0.7 * stale, (err, stale)


def test_estimator_with_other_camera_and_mount_needs_no_change(kinematics):
    """Same code, a different K, hand-eye and scene: the estimate follows that truth."""
    other = ArmCamera(kinematics, seed=11)
    diagram, est = build(other, JacobianEstimatorConfig())
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_END + 0.08)
    q = track_motion(simulator.get_context().get_time())
    assert rel(estimate_at(simulator, diagram, est).J, other.J(q)) < 0.03


def test_no_updates_when_stopped(cam):
    """Moving in DONE (or TEACH) changes nothing; lost features keep their rows."""
    diagram, est = build(cam, JacobianEstimatorConfig(space="joint"), phase_of_t=lambda t: Phase.DONE)
    simulator = Simulator(diagram)
    context = est.GetMyContextFromRoot(simulator.get_context())
    est.set_initial_estimate(context, cam.J(Q0) * 1.1)
    simulator.AdvanceTo(PROBE_END + 0.4)
    out = estimate_at(simulator, diagram, est)
    assert out.initialized and out.updates == 0
    np.testing.assert_array_equal(out.J, cam.J(Q0) * 1.1)


def test_slow_motion_accumulates_and_standing_still_changes_nothing(cam):
    """While the arm stands still, 0.1 px feature noise never reaches the
    estimate; then steps of 0.2 mrad per period (below the 1 mrad threshold)
    add up to informative steps every ~5 periods (noise-free here: at 1 mrad
    a 0.1 px noise is ~10 % of the feature step, which Broyden follows)."""
    direction = np.array([1.0, -0.5, 0.8, 0.3, -0.6, 0.4]) / np.linalg.norm([1.0, -0.5, 0.8, 0.3, -0.6, 0.4])

    def q_of_t(t):
        return Q0 + 0.02 * max(0.0, t - 0.5) * direction  # still until 0.5 s, then 0.02 rad/s

    config = JacobianEstimatorConfig(space="joint", min_joint_step_rad=1e-3)
    diagram, est = build(
        cam, config, q_of_t=q_of_t, phase_of_t=lambda t: Phase.TRACK, noise_of_t=lambda t: 0.1 if t < 0.5 else 0.0
    )
    simulator = Simulator(diagram)
    E0 = cam.J(Q0) * 1.1
    est.set_initial_estimate(est.GetMyContextFromRoot(simulator.get_context()), E0)
    simulator.AdvanceTo(0.495)
    still = estimate_at(simulator, diagram, est)
    assert still.updates == 0
    np.testing.assert_array_equal(still.J, E0)
    simulator.AdvanceTo(1.0)
    moving = estimate_at(simulator, diagram, est)
    assert 8 <= moving.updates <= 10, moving.updates  # 10 mrad in 1 mrad steps
    # Only the moving direction is corrected (a 1-D excitation): its secant error falls.
    q = q_of_t(1.0)
    # Measured: |(J - J_true) d| from 141 to 2.1 px/rad (|J_true d| = 1374).
    assert np.linalg.norm((moving.J - cam.J(q)) @ direction) < 0.1 * np.linalg.norm((E0 - cam.J(q)) @ direction)


def test_lost_point_keeps_its_rows_and_leaves_the_conditioning(cam):
    lost = np.ones(NUM_POINTS, bool)
    lost[3] = False
    diagram, est = build(
        cam,
        JacobianEstimatorConfig(space="joint"),
        phase_of_t=lambda t: Phase.TRACK,
        valid_of_t=lambda t: lost,
    )
    simulator = Simulator(diagram)
    context = est.GetMyContextFromRoot(simulator.get_context())
    E0 = cam.J(Q0) * 1.1
    est.set_initial_estimate(context, E0)
    simulator.AdvanceTo(PROBE_END + 0.4)
    out = estimate_at(simulator, diagram, est)
    assert out.updates > 20
    np.testing.assert_array_equal(out.J[6:8], E0[6:8])
    assert not np.allclose(out.J[:6], E0[:6])
    rows = np.repeat(lost, 2)
    np.testing.assert_allclose(out.singular_values, np.linalg.svd(out.J[rows], compute_uv=False), rtol=1e-12)


def test_set_initial_estimate_in_tool_space_maps_through_the_kinematics(cam):
    est = JacobianEstimator(cam.kin, NUM_POINTS, JacobianEstimatorConfig(space="tool"), 0.01)
    context = est.CreateDefaultContext()
    q = Q0 + np.radians([3.0, -2.0, 4.0, 1.0, -3.0, 5.0])
    est.GetInputPort("joint_state").FixValue(context, np.concatenate([q, np.zeros(6)]))
    est.GetInputPort("features").FixValue(context, AbstractValue.Make(cam.features(q)))
    est.GetInputPort("phase").FixValue(context, [float(Phase.TRACK)])
    est.set_initial_estimate(context, cam.L(q))
    out = est.GetOutputPort("jacobian").Eval(context)
    np.testing.assert_allclose(out.J, cam.J(q), rtol=1e-6, atol=1e-4)
    with pytest.raises(ValueError):
        est.set_initial_estimate(context, np.zeros((16, 5)))


def test_contexts_are_independent(cam):
    est = JacobianEstimator(cam.kin, NUM_POINTS, JacobianEstimatorConfig(space="joint"), 0.01)
    a, b = est.CreateDefaultContext(), est.CreateDefaultContext()
    for ctx in (a, b):
        est.GetInputPort("joint_state").FixValue(ctx, np.concatenate([Q0, np.zeros(6)]))
        est.GetInputPort("features").FixValue(ctx, AbstractValue.Make(cam.features(Q0)))
        est.GetInputPort("phase").FixValue(ctx, [float(Phase.TRACK)])
    est.set_initial_estimate(a, cam.J(Q0))
    assert est.GetOutputPort("jacobian").Eval(a).initialized
    assert not est.GetOutputPort("jacobian").Eval(b).initialized


def test_output_does_not_depend_on_phase(cam):
    """The Supervisor may read the estimate to choose its phase: no algebraic loop."""
    est = JacobianEstimator(cam.kin, NUM_POINTS, JacobianEstimatorConfig(), 0.01)
    out = est.GetOutputPort("jacobian")
    assert not est.HasDirectFeedthrough(est.GetInputPort("phase").get_index(), out.get_index())
    assert est.HasDirectFeedthrough(est.GetInputPort("joint_state").get_index(), out.get_index())
