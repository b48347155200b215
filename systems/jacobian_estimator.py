"""JacobianEstimator: the image Jacobian of the tracked features with respect
to the joints, initialised from the probe's joint motions and updated online.

Initialisation is a batch least-squares fit over the pairs of consecutive
samples seen while the Supervisor probes (finite differences generalised:
every out-and-back joint motion gives many pairs). Afterwards one of three
recursive estimators refines it on every informative step: Broyden's rank-one
secant update, recursive least squares with exponential forgetting, or a
Kalman filter on vec(J) with random-walk process noise.

Method "model" instead derives J from a pinhole camera model (intrinsics,
hand-eye transform, point positions) fitted to all the samples seen so far
(systems/camera_model.py): the probe's batch Jacobian initialises it, it is
refitted as the arm moves, and Broyden keeps running underneath as the
fallback when the fit fails or is poor.

The estimate is kept either in joint space (J_q, features vs joint angles) or
in tool space (L, features vs the body twist of the tool frame F, mapped to
the joints through the arm's known kinematics). Everything here reads only
pixels, joint positions and the arm's kinematic model: never K, the camera
mount or the target.

The LeafSystem is a thin wrapper that schedules pure functions tested without a
simulator: the batch and recursive estimators in ``recursive_estimators`` and the
camera model in ``camera_model``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from .immutable import Immutable, replace
from .camera_model import CameraModel, ModelSamples, fit_camera_model, initial_camera_model
from .features import ImageFeatures, empty_features, same_frame
from .phase import Phase
from .recursive_estimators import (
    DEFAULT_MAX_CONDITION,
    DEFAULT_MAX_COVARIANCE,
    DEFAULT_MIN_COVARIANCE,
    ProbeSums,
    batch_jacobian,
    broyden_update,
    condition_covariance,
    kalman_update,
    rls_update,
    solve_probe_sums,
)
from .robot_kinematics import TASK_DOF, RobotKinematics, twist_between
from uvs.systems.ports import TypedInputPort

__all__ = [
    "DEFAULT_MAX_CONDITION",
    "EstimatorMethod",
    "EstimatorSpace",
    "JacobianEstimate",
    "JacobianEstimator",
    "JacobianEstimatorConfig",
    "ProbeSums",
    "batch_jacobian",
    "broyden_update",
    "add_model_sample",
    "condition_covariance",
    "refit_wanted",
    "kalman_update",
    "rls_update",
    "solve_probe_sums",
]

EstimatorMethod = Literal["broyden", "rls", "kalman", "model"]
EstimatorSpace = Literal["tool", "joint"]

# Phases without motion to learn from: no samples, no updates.
_STILL_PHASES = (None, Phase.TEACH, Phase.DONE, Phase.FAILED)
# No recursive updates (or model refits) in REFINE either: its dither of a pixel
# or two gives steps that are mostly the detector's quantization.
_FROZEN_PHASES = _STILL_PHASES + (Phase.REFINE,)


# --------------------------------------------------------------------------
# The LeafSystem


@dataclass(frozen=True)
class JacobianEstimatorConfig:
    """How the image Jacobian is estimated.

    Attributes:
        method: estimator after the probe: "broyden", "rls" (recursive
            least squares with forgetting), "kalman", or "model" (J from a
            fitted pinhole camera model, Broyden as the fallback).
        space: "tool" (estimate L against the tool's body twist, mapped to
            the joints through the known kinematics) or "joint" (estimate J_q
            against the joint angles directly).
        broyden_gain: Broyden step gain in (0, 1].
        forgetting: RLS forgetting factor in (0, 1].
        process_noise: Kalman random-walk variance per step, (px/unit)^2.
        measurement_noise_px: Kalman standard deviation of the noise of a
            feature step (px; sqrt(2) x the per-image detection noise).
        min_joint_step_rad: joint-space steps |dq| below this are not used
            yet (the motion accumulates until it reaches it); at ~1000 px/rad
            1 mrad moves features by ~1 px, so smaller steps would be mostly
            detection noise.
        min_twist_step: the same for tool-space steps |[w; v]| (rad, m).
        initial_covariance: P = initial_covariance I after the probe (RLS:
            1/unit^2; Kalman: (px/unit)^2).
        max_covariance: P's eigenvalues are clipped to this (wind-up guard).
        max_condition: largest probe regressor condition number accepted.
        model_refit_period_s: method "model": refit (warm-started) at most
            this often while the arm moves after the probe; 0 fits only at
            the end of the probe.
        model_refit_growth: a refit is due when the sample set has grown by
            this fraction since the last fit (more data sharpens the model:
            the fits thin out as the set grows) ...
        model_refit_tolerance_px: ... or when the model reprojects the
            samples added since with an RMS above max(this, 1.5 x the last
            fit's RMS): a model that still explains what the camera sees is
            kept as it is (with exact features a refit then changes nothing).
        model_max_rms_px: a fit with a larger reprojection RMS is poor: J
            falls back to the batch + Broyden estimate.
        model_loss_scale_px: scale of the fit's robust (soft-L1) loss.
        model_sample_step: a sample joins the fit when the tool has moved at
            least this much (|twist| in rad + m) since the last one kept.
        model_max_samples: samples kept at most; beyond it every second
            sample after the probe is dropped (the set stays spread over the
            whole motion, the probe is always kept).
        model_iterations: Levenberg-Marquardt iterations of the first fit.
        model_refit_iterations: of a warm-started refit.
    """

    method: EstimatorMethod = "model"
    space: EstimatorSpace = "tool"
    broyden_gain: float = 0.5
    forgetting: float = 0.98
    process_noise: float = 1.0
    measurement_noise_px: float = 0.5
    min_joint_step_rad: float = 1e-3
    min_twist_step: float = 1e-3
    initial_covariance: float = 1e4
    max_covariance: float = DEFAULT_MAX_COVARIANCE
    max_condition: float = DEFAULT_MAX_CONDITION
    model_refit_period_s: float = 0.5
    model_refit_growth: float = 0.5
    model_refit_tolerance_px: float = 0.1
    model_max_rms_px: float = 1.5
    model_loss_scale_px: float = 0.5
    model_sample_step: float = 1e-3
    model_max_samples: int = 300
    model_iterations: int = 60
    model_refit_iterations: int = 8

    def __post_init__(self) -> None:
        if self.method not in ("broyden", "rls", "kalman", "model"):
            raise ValueError(f"method: must be 'broyden', 'rls', 'kalman' or 'model', got {self.method!r}")
        if self.space not in ("tool", "joint"):
            raise ValueError(f"space: must be 'tool' or 'joint', got {self.space!r}")
        if not 0.0 < self.broyden_gain <= 1.0:
            raise ValueError(f"broyden_gain: must lie in (0, 1], got {self.broyden_gain}")
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError(f"forgetting: must lie in (0, 1], got {self.forgetting}")
        if not (self.process_noise >= 0.0 and math.isfinite(self.process_noise)):
            raise ValueError(f"process_noise: must be finite and >= 0, got {self.process_noise}")
        if not (self.measurement_noise_px > 0.0 and math.isfinite(self.measurement_noise_px)):
            raise ValueError(f"measurement_noise_px: must be finite and positive, got {self.measurement_noise_px}")
        for name in ("min_joint_step_rad", "min_twist_step"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name}: must be finite and >= 0, got {value}")
        if not (self.initial_covariance > 0.0 and math.isfinite(self.initial_covariance)):
            raise ValueError(f"initial_covariance: must be finite and positive, got {self.initial_covariance}")
        if not (self.max_covariance >= self.initial_covariance and math.isfinite(self.max_covariance)):
            raise ValueError(f"max_covariance: must be finite and >= initial_covariance, got {self.max_covariance}")
        if not self.max_condition > 1.0:
            raise ValueError(f"max_condition: must exceed 1, got {self.max_condition}")
        for name in ("model_refit_period_s", "model_sample_step"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name}: must be finite and >= 0, got {value}")
        for name in ("model_max_rms_px", "model_loss_scale_px", "model_refit_growth", "model_refit_tolerance_px"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name}: must be finite and positive, got {value}")
        if not (isinstance(self.model_max_samples, int) and self.model_max_samples >= 20):
            raise ValueError(f"model_max_samples: must be an integer >= 20, got {self.model_max_samples!r}")
        for name in ("model_iterations", "model_refit_iterations"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")

    @property
    def min_step(self) -> float:
        """The update threshold of the configured space."""
        return self.min_twist_step if self.space == "tool" else self.min_joint_step_rad


@dataclass(frozen=True)
class JacobianEstimate:
    """The estimator's output: the joint-space image Jacobian at the current q.

    Attributes:
        J: (2N, n) d y / d q, rows [u0, v0, u1, v1, ...]; zeros before
            initialisation.
        row_valid: (2N,) rows that have been initialised (by the probe or
            :meth:`JacobianEstimator.set_initial_estimate`).
        initialized: some rows have been initialised.
        singular_values: the min(6, n) largest of J restricted to the rows
            initialised and valid in the current features (descending; empty
            when none): the task space is the camera's 6-DOF pose, so a
            redundant arm's further singular values are zero by construction.
        condition_number: largest / smallest of them (conditioning judged in
            the task space); inf when J restricted that way has rank below
            min(6, n) (or before initialisation).
        updates: recursive updates applied since the last initialisation.
        space: "tool" or "joint" (what the recursive state holds).
        method: "broyden", "rls", "kalman" or "model" (the configured one).
        source: what J comes from now: "model" (the fitted camera model;
            rows it does not cover from the recursive estimate), or the
            recursive estimator's name ("broyden" also when "model" falls back).
        model_status: method "model": "" while the model is used, else why
            not (not fitted yet, the fit failed or is poor).
        model_rms_px: reprojection RMS of the latest fit (NaN: none).
        model_samples: samples in the latest fit.
        model_observations: (sample, point) observations in it.
        model_condition: condition number of the latest fit's Jacobian with
            unit-norm columns (how well the samples determine the parameters).
        model_fits: fits so far.
        model_intrinsics: the model's (fx, fy, cx, cy, skew), an estimate
            (empty: no model).
        model: the fitted camera model while it is used (None otherwise),
            e.g. for :func:`~uvs.systems.camera_model.solve_tool_pose` and
            :func:`~uvs.systems.camera_model.hand_eye_term`.
        J_ahead: (2N, n) J half a control period ahead, at q + (T / 2) v with v
            the measured joint velocity (the command held over the last period,
            taken for the one about to be held; at rest, as at the start of TRACK,
            there is none): a command held over the period moves the image by
            J_ahead q̇ T up to third order in T (the midpoint rule) where J q̇ T
            errs by T² J̇ q̇ / 2 — for the camera model's rows; a tool-space
            recursive estimate moves only its arm's part, L J_F(q + T v / 2), and a
            joint-space one not at all. None (the default, and what the estimator
            gives when it cannot look ahead): J itself (kept None, not filled in,
            so that ``dataclasses.replace(estimate, J=...)`` leaves no stale
            value). A row that is not finite ahead counts as J's
            (:func:`~uvs.systems.servo_controller.servo_law`).
    """

    J: np.ndarray
    row_valid: np.ndarray
    initialized: bool
    singular_values: np.ndarray
    condition_number: float
    updates: int
    space: str
    method: str
    source: str = ""
    model_status: str = ""
    model_rms_px: float = math.nan
    model_samples: int = 0
    model_observations: int = 0
    model_condition: float = math.nan
    model_fits: int = 0
    model_intrinsics: np.ndarray = field(default_factory=lambda: np.zeros(0))
    model: CameraModel | None = None
    J_ahead: np.ndarray | None = None

    @classmethod
    def uninitialized(cls, num_points: int, num_joints: int, space: str = "tool", method: str = "model",
                      **report) -> "JacobianEstimate":
        """The estimate before any probe: J zero, no row valid (also a port's model value)."""
        R = 2 * int(num_points)
        return cls(
            J=np.zeros((R, int(num_joints))), row_valid=np.zeros(R, dtype=bool), initialized=False,
            singular_values=np.zeros(0), condition_number=math.inf, updates=0, space=space, method=method,
            **report,
        )

    def __post_init__(self) -> None:
        for name, dtype in (
            ("J", float), ("row_valid", bool), ("singular_values", float), ("model_intrinsics", float),
        ):
            value = np.array(getattr(self, name), dtype=dtype)
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if self.J_ahead is not None:
            ahead = np.array(self.J_ahead, dtype=float)
            if ahead.shape != self.J.shape:
                raise ValueError(f"J_ahead has shape {ahead.shape}, J {self.J.shape}")
            ahead.setflags(write=False)
            object.__setattr__(self, "J_ahead", ahead)


@dataclass(frozen=True)
class _EstimatorState(Immutable):
    """Everything the estimator remembers, kept in the Context (abstract state).

    Attributes:
        estimate: (2N, m) J_q (joint space) or L (tool space).
        P: (m, m) covariance of the recursive estimator.
        row_init: (2N,) initialised rows.
        initialized: some rows initialised.
        updates: recursive updates since the last initialisation.
        prev_phase: phase at the previous update (-1 before the first).
        anchor_q: joint positions of the sample the next step is measured
            from (the last one a step was taken from; None: no sample).
        anchor_X_WF: (4, 4) its tool pose (tool space).
        anchor_y: (2N,) its features.
        anchor_valid: (2N,) their validity.
        probe: sums of the pairs of the current / last probe phase.
        model: method "model": the camera model's samples and fit.
        last_features: the features of the previous update (a repeated frame,
            bit for bit the same, is no new measurement and is not used).
    """

    estimate: np.ndarray
    P: np.ndarray
    row_init: np.ndarray
    initialized: bool
    updates: int
    prev_phase: int
    anchor_q: np.ndarray | None
    anchor_X_WF: np.ndarray | None
    anchor_y: np.ndarray
    anchor_valid: np.ndarray
    probe: ProbeSums
    model: _ModelState | None = None
    last_features: ImageFeatures | None = None


@dataclass(frozen=True)
class _ModelState(Immutable):
    """The camera model's part of the estimator state (method "model").

    Attributes:
        samples: tool poses and pixels kept for the fit.
        permanent: (S,) samples never dropped (the probe's).
        model: the latest fitted model (None: none yet); used for J only when ``ok``.
        ok: the latest fit is good.
        status: why the model is not used ("" when it is).
        rms_px, observations, condition, fit_samples: the latest fit's quality.
        fits: fits so far.
        last_fit_time: s, when the latest fit ran (-inf: never).
        last_check_time: s, when :func:`refit_wanted` was last asked.
        new_samples: samples added since it.
        q0: joint positions of the first sample (the probe's start).
    """

    samples: ModelSamples
    permanent: np.ndarray
    model: CameraModel | None = None
    ok: bool = False
    status: str = "model not fitted yet (probe)"
    rms_px: float = math.nan
    observations: int = 0
    condition: float = math.nan
    fit_samples: int = 0
    fits: int = 0
    last_fit_time: float = -math.inf
    last_check_time: float = -math.inf
    new_samples: int = 0
    q0: np.ndarray | None = None

    @classmethod
    def empty(cls, num_points: int) -> _ModelState:
        return cls(
            ModelSamples(np.zeros((0, 4, 4)), np.zeros((0, num_points, 2)), np.zeros((0, num_points), dtype=bool)),
            np.zeros(0, dtype=bool),
        )

    @property
    def in_use(self) -> CameraModel | None:
        """The fitted model when J comes from it (the latest fit is good), else None."""
        return self.model if self.ok else None


def add_model_sample(
    samples: ModelSamples,
    permanent: np.ndarray,
    X_WF: np.ndarray,
    uv: np.ndarray,
    valid: np.ndarray,
    keep: bool,
    *,
    min_step: float,
    max_samples: int,
) -> tuple[ModelSamples, np.ndarray, bool]:
    """The sample set with one more sample, if the tool moved enough since the last.

    Samples closer than ``min_step`` (|twist| in rad + m) to the last kept one
    add little but cost time, so they are skipped. Beyond ``max_samples``,
    every second sample not marked permanent is dropped, oldest first in
    pairs: the set stays spread over the whole motion instead of forgetting
    its start (the model is static, so old samples stay valid).

    Args:
        samples, permanent: the current set and its permanent marks.
        X_WF: (4, 4) tool pose; uv (N, 2) pixels; valid (N,).
        keep: mark the sample permanent (the probe's).
        min_step, max_samples: see above.

    Returns:
        (samples, permanent, added).
    """
    if samples.num_samples:
        step = float(np.linalg.norm(twist_between(RigidTransform(samples.X_WF[-1]), RigidTransform(X_WF))))
        if not step >= min_step:
            return samples, permanent, False
    X = np.concatenate([samples.X_WF, np.asarray(X_WF, dtype=float)[None]])
    P = np.concatenate([samples.uv, np.asarray(uv, dtype=float).reshape(1, -1, 2)])
    V = np.concatenate([samples.valid, np.asarray(valid, dtype=bool).reshape(1, -1)])
    perm = np.concatenate([permanent, [bool(keep)]])
    if X.shape[0] > max_samples:
        loose = np.flatnonzero(~perm[:-1])  # never drop the newest sample
        drop = loose[1::2] if loose.size >= 2 else loose
        if drop.size == 0:
            drop = np.flatnonzero(perm[:-1])[1::2]  # only permanent ones left: thin them too
        keep_mask = np.ones(X.shape[0], dtype=bool)
        keep_mask[drop] = False
        X, P, V, perm = X[keep_mask], P[keep_mask], V[keep_mask], perm[keep_mask]
    return ModelSamples(X, P, V), perm, True


def refit_wanted(
    model: CameraModel,
    samples: ModelSamples,
    new_samples: int,
    fit_samples: int,
    fit_rms_px: float,
    *,
    growth: float,
    tolerance_px: float,
) -> bool:
    """Whether a camera model should be refitted to a grown sample set.

    Yes when the set has grown by ``growth`` (a fraction) since the fit
    (``fit_samples`` samples then, ``new_samples`` added since), or when the
    model reprojects the newest ``new_samples`` samples with an RMS above
    max(``tolerance_px``, 1.5 ``fit_rms_px``): the scene is static, so a model
    that still explains what the camera sees needs no refit.
    """
    if new_samples <= 0:
        return False
    if samples.num_samples >= (1.0 + growth) * max(fit_samples, 1):
        return True
    if not math.isfinite(fit_rms_px):
        return True
    first = max(samples.num_samples - new_samples, 0)
    X_WC = samples.X_WF[first:] @ model.X_FC
    R, p = X_WC[:, :3, :3], X_WC[:, :3, 3]
    p_C = (model.p_W[None] - p[:, None, :]) @ R  # (k, N, 3): R_WC^T (p_W - p_WC) per sample
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_C @ model.K.T
        predicted = uvw[..., :2] / uvw[..., 2:3]
    seen = samples.valid[first:] & model.point_ok[None] & (p_C[..., 2] > 0)
    errors = np.sum((predicted - samples.uv[first:]) ** 2, axis=2)[seen]
    if errors.size == 0 or not np.all(np.isfinite(errors)):
        return True
    return bool(math.sqrt(float(np.mean(errors))) > max(tolerance_px, 1.5 * fit_rms_px))


def _feature_vector(features: ImageFeatures, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """y (2N,) and its row validity (a point's two rows are valid iff the point is)."""
    if features.num_points != num_points:
        raise ValueError(f"features have {features.num_points} points, the estimator was built for {num_points}")
    return features.point_vector(), features.row_valid()


class JacobianEstimator(LeafSystem):
    """Estimates the image Jacobian J = dy/dq of the point features online.

    .. pydrake_system::

        name: JacobianEstimator
        input_ports:
        - features
        - joint_state
        - phase
        output_ports:
        - jacobian
        - model_rms_px
        - model_intrinsics

    Inputs: ``features`` (ImageFeatures; y = points.reshape(-1), a point's two
    rows valid iff point_valid), ``joint_state`` ([q, v], 2n) and ``phase``
    (the Supervisor's Phase as a 1-vector).

    Space. With ``space="joint"`` the state is J_q (2N x n) and the input
    step is du = dq. With ``space="tool"`` (default) the state is L (2N x 6),
    the image Jacobian with respect to the body twist [w; v] of the tool frame
    F (expressed in F); the step is du = twist_between(X_WF(q_k), X_WF(q_k+1))
    from the known kinematics, and the output is J_q = L @ tool_jacobian(q) at
    the current q. Why: L depends only on the image (the features, their
    depths, K and the hand-eye transform), not on the arm's configuration,
    while J_q also carries the arm's configuration-dependent Jacobian; the arm's
    kinematics are known to the servo (only the camera is not), so the recursive estimate has less
    to track over large motions when that part is computed exactly.

    Behaviour, at every periodic unrestricted update (period ``period_s``,
    offset 0), from the present sample (q, y, validity) and the anchor sample
    the step is measured from. The step is informative when |du| reaches the
    threshold (``min_joint_step_rad`` or ``min_twist_step``); only then is it
    used and the anchor moved to the present sample, so slow motion adds up
    over several periods instead of feeding near-zero, noise-dominated steps
    to the estimator (or being skipped forever):

    - phase PROBE: each informative pair (anchor -> present) is added to the
      probe sums (rows valid at both ends). The sums restart when a PROBE
      phase begins.
    - first update after a PROBE phase: the rows the probe fitted
      (:func:`batch_jacobian`) replace the estimate, P = initial_covariance I,
      the update count restarts. Rows the probe could not fit keep their
      previous state (uninitialised at first).
    - otherwise, once initialised, in every phase but TEACH, DONE and FAILED:
      a recursive update (Broyden, RLS or Kalman) of the initialised rows
      valid at both ends, when the step is informative (|du| >= threshold).

    Method "model" does all of the above with Broyden (the fallback), and
    also keeps samples (tool pose X_WF(q), pixels) from PROBE on, in every
    phase but TEACH, DONE and FAILED, whenever the tool has moved
    ``model_sample_step`` since the last one kept:

    - first update after a PROBE phase: a camera model is initialised from
      the probe's batch Jacobian (:func:`initial_camera_model`) and fitted to
      the probe's samples (:func:`fit_camera_model`);
    - afterwards, at most every ``model_refit_period_s``, when new samples
      came in and either the set has grown by ``model_refit_growth`` since
      the last fit or the model no longer reprojects the new samples within
      ``model_refit_tolerance_px`` (:func:`refit_wanted`): a warm-started
      refit over all samples kept (the calibration rotations and the servo
      motion sharpen it).

    J comes from the model whenever the latest fit is good, from the
    recursive estimate otherwise (``source`` and ``model_status`` say which
    and why). Fits run in the update, never in the output.

    Output ``jacobian`` (JacobianEstimate), computed from the state and the
    present ``joint_state`` (tool space, and the model's rows in either space:
    ``J_ahead`` at q + v ``period_s`` / 2, the middle of the coming period when
    ``period_s`` is the control period; the rig edges' rows there are evaluated
    at the pixels measured now) and ``features`` (the rows valid now, for the
    singular values; method "model": the pixels the model's
    Jacobian is evaluated at for the rig edges' midpoints, which are no fixed
    points; the rigid marks' rows are at the model's own projections, which
    detector noise does not move); it does not depend on ``phase``. Before
    initialisation J is zero and ``initialized`` False. Output ``model_rms_px``
    (1): the latest camera-model fit's reprojection RMS of its own samples (the
    RMS of each point's 2-D error, px: ~1.2 x the detector's noise per
    coordinate), NaN before the first good fit, after a refused one and with a
    method other than "model"; from the state alone (a planner may read it,
    e.g. TrajectoryGenerator's ``feature_noise_px``). Output ``model_intrinsics``
    (5): that fit's (fx, fy, cx, cy, skew), NaN likewise (e.g. for
    TrajectoryGenerator's ``camera_intrinsics``).

    The estimate lives in the Context (an immutable dataclass replaced at each
    update), so two contexts are independent.

    Args:
        kinematics: the arm's kinematic model (never the camera's).
        num_points: N, the number of point features.
        config: estimator settings.
        period_s: update period in s; also the look-ahead of ``J_ahead`` (half of
            it), so give the control period the servo's command is held over.
        num_rigid_points: method "model": how many of the features, from the first,
            are fixed points of the scene (e.g. the plate's marks, with the rig
            edges' image midpoints after them); only those determine the camera
            model's intrinsics and mount, the others are fitted each on its own
            (see :func:`~uvs.systems.camera_model.fit_camera_model`). None: all N.
    """

    def __init__(
        self,
        kinematics: RobotKinematics,
        num_points: int,
        config: JacobianEstimatorConfig | None = None,
        period_s: float = 0.01,
        num_rigid_points: int | None = None,
    ) -> None:
        super().__init__()
        if int(num_points) < 1:
            raise ValueError("num_points must be at least 1")
        if num_rigid_points is not None and not (
            int(num_rigid_points) == num_rigid_points and 4 <= int(num_rigid_points) <= int(num_points)
        ):
            raise ValueError(
                f"num_rigid_points: must be an integer from 4 to num_points ({num_points}), got {num_rigid_points}"
            )
        rigid = int(num_points) if num_rigid_points is None else int(num_rigid_points)
        self._rigid = np.arange(int(num_points)) < rigid
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s: must be positive and finite, got {period_s}")
        self._kinematics = kinematics
        self._num_points = int(num_points)
        self._num_joints = int(kinematics.num_joints)
        self._config = config or JacobianEstimatorConfig()
        self._period = float(period_s)
        self._num_inputs = 6 if self._config.space == "tool" else self._num_joints

        self._features = TypedInputPort(self, "features", empty_features(self._num_points)
        )
        self._joint_state = self.DeclareVectorInputPort("joint_state", 2 * self._num_joints)
        self._phase = self.DeclareVectorInputPort("phase", 1)
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(self._initial_state()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "jacobian",
            lambda: AbstractValue.Make(self._uninitialized_output()),
            self._calc_jacobian,
            prerequisites_of_calc={
                self.abstract_state_ticket(self._state_index),
                self._joint_state.ticket(),
                self._features.ticket(),
            },
        )
        self.DeclareVectorOutputPort(
            "model_rms_px", 1, self._calc_model_rms, prerequisites_of_calc={self.abstract_state_ticket(self._state_index)}
        )
        self.DeclareVectorOutputPort(
            "model_intrinsics", 5, self._calc_model_intrinsics,
            prerequisites_of_calc={self.abstract_state_ticket(self._state_index)},
        )

    @property
    def config(self) -> JacobianEstimatorConfig:
        return self._config

    @property
    def num_points(self) -> int:
        return self._num_points

    @property
    def period_s(self) -> float:
        return self._period

    # ---- state ----------------------------------------------------------

    def _initial_state(self) -> _EstimatorState:
        R, m = 2 * self._num_points, self._num_inputs
        return _EstimatorState(
            estimate=np.zeros((R, m)),
            P=self._config.initial_covariance * np.eye(m),
            row_init=np.zeros(R, dtype=bool),
            initialized=False,
            updates=0,
            prev_phase=-1,
            anchor_q=None,
            anchor_X_WF=None,
            anchor_y=np.full(R, np.nan),
            anchor_valid=np.zeros(R, dtype=bool),
            probe=ProbeSums.empty(R, m),
            model=_ModelState.empty(self._num_points) if self._config.method == "model" else None,
        )

    def _get_state(self, context) -> _EstimatorState:
        return context.get_abstract_state(self._state_index).get_value()

    def set_initial_estimate(self, context, estimate: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """Initialises the estimate in ``context`` from a given matrix (all rows).

        Args:
            context: this system's context.
            estimate: (2N, m): J_q (2N x n) for space="joint", L (2N x 6) for
                space="tool".
            covariance: (m, m) P; initial_covariance I when omitted.
        """
        R, m = 2 * self._num_points, self._num_inputs
        estimate = np.array(estimate, dtype=float)
        if estimate.shape != (R, m):
            raise ValueError(f"estimate: must be ({R}, {m}) for space={self._config.space!r}, got {estimate.shape}")
        if not np.all(np.isfinite(estimate)):
            raise ValueError("estimate must be finite")
        P = self._config.initial_covariance * np.eye(m) if covariance is None else np.array(covariance, dtype=float)
        if P.shape != (m, m):
            raise ValueError(f"covariance: must be ({m}, {m}), got {P.shape}")
        old = self._get_state(context)
        new = replace(old, estimate=estimate, P=P, row_init=np.ones(R, dtype=bool), initialized=True, updates=0)
        context.get_mutable_abstract_state(self._state_index).set_value(new)

    # ---- update ---------------------------------------------------------

    def _read_phase(self, context) -> Phase | None:
        return Phase.read(self._phase.Eval(context)[0])

    def _recursive(self, st: _EstimatorState, du: np.ndarray, dy: np.ndarray, rows: np.ndarray):
        c = self._config
        kw = dict(min_step=c.min_step)
        cov = dict(min_covariance=DEFAULT_MIN_COVARIANCE, max_covariance=c.max_covariance)
        if c.method in ("broyden", "model"):  # "model" falls back on Broyden
            return broyden_update(st.estimate, du, dy, rows, c.broyden_gain, **kw), st.P
        if c.method == "rls":
            return rls_update(st.estimate, st.P, du, dy, rows, c.forgetting, **kw, **cov)
        return kalman_update(
            st.estimate, st.P, du, dy, rows, c.process_noise, c.measurement_noise_px, **kw, **cov
        )

    def _update(self, context, state) -> None:
        old = self._get_state(context)
        c = self._config
        phase = self._read_phase(context)
        phase_code = -1 if phase is None else int(phase)
        q = np.array(self._joint_state.Eval(context)[: self._num_joints], dtype=float)
        features = self._features.Eval(context)
        y, valid = _feature_vector(features, self._num_points)
        # A repeated frame (a frozen camera, or one slower than the control loop)
        # says nothing about the motion since it: no step, no model sample.
        fresh = not same_frame(features, old.last_features)
        if not np.all(np.isfinite(q)):
            # No usable sample: forget the anchor so no step spans the gap.
            new = replace(old, prev_phase=phase_code, anchor_q=None, anchor_X_WF=None, last_features=features)
            state.get_mutable_abstract_state(self._state_index).set_value(new)
            return
        X_WF = self._kinematics.tool_pose(q).GetAsMatrix4() if c.space == "tool" else None

        # The step is measured from the anchor (the last sample a step was
        # taken from), not from the previous period: slow motion accumulates
        # until it is informative instead of being skipped as noise forever.
        du = dy = pair_valid = None
        if old.anchor_q is not None:
            if c.space == "tool":
                du = twist_between(RigidTransform(old.anchor_X_WF), RigidTransform(X_WF))
            else:
                du = q - old.anchor_q
            pair_valid = valid & old.anchor_valid
            dy = np.where(pair_valid, y - old.anchor_y, 0.0)
        step = math.inf if du is None else float(np.linalg.norm(du))
        informative = du is not None and step >= c.min_step and step > 0.0 and fresh

        estimate, P, row_init, initialized, updates, probe = (
            old.estimate, old.P, old.row_init, old.initialized, old.updates, old.probe,
        )
        if phase is Phase.PROBE:
            if old.prev_phase != int(Phase.PROBE):
                probe = ProbeSums.empty(2 * self._num_points, self._num_inputs)
            if informative:
                probe = probe.add(du, dy, pair_valid)
        probe_ended = old.prev_phase == int(Phase.PROBE) and phase is not Phase.PROBE
        if probe_ended:
            J_batch, ok = solve_probe_sums(probe, c.max_condition)
            if ok.any():
                estimate = np.where(ok[:, None], J_batch, estimate)
                row_init = row_init | ok
                P = c.initial_covariance * np.eye(self._num_inputs)
                initialized = True
                updates = 0
        elif initialized and informative and phase not in _FROZEN_PHASES:
            rows = pair_valid & row_init
            if rows.any():
                estimate, P = self._recursive(old, du, dy, rows)
                updates += 1

        model = old.model
        if model is not None:
            model = self._update_model(
                model, context.get_time(), phase, old.prev_phase, q, X_WF, y, valid, probe_ended,
                estimate, row_init, features.image_size, fresh,
            )

        move_anchor = old.anchor_q is None or informative
        new = _EstimatorState(
            estimate=estimate,
            P=P,
            row_init=row_init,
            initialized=initialized,
            updates=updates,
            prev_phase=phase_code,
            anchor_q=q if move_anchor else old.anchor_q,
            anchor_X_WF=X_WF if move_anchor else old.anchor_X_WF,
            anchor_y=y if move_anchor else old.anchor_y,
            anchor_valid=valid if move_anchor else old.anchor_valid,
            probe=probe,
            model=model,
            last_features=features,
        )
        state.get_mutable_abstract_state(self._state_index).set_value(new)

    def _update_model(
        self,
        ms: _ModelState,
        t: float,
        phase: Phase | None,
        prev_phase: int,
        q: np.ndarray,
        X_WF: np.ndarray | None,
        y: np.ndarray,
        valid: np.ndarray,
        probe_ended: bool,
        estimate: np.ndarray,
        row_init: np.ndarray,
        image_size: tuple[int, int],
        fresh: bool = True,
    ) -> _ModelState:
        """The camera model's state after one sample: collect it, and fit when due."""
        c = self._config
        N = self._num_points
        if phase is Phase.PROBE and prev_phase != int(Phase.PROBE):
            ms = _ModelState.empty(N)  # a new probe starts a new sample set (and anchor)
        if X_WF is None:
            X_WF = self._kinematics.tool_pose(q).GetAsMatrix4()
        point_valid = valid.reshape(N, 2).all(axis=1)
        # Every phase where the arm may move and the image is meaningful adds samples.
        active = phase not in _STILL_PHASES
        if active and fresh:
            samples, permanent, added = add_model_sample(
                ms.samples, ms.permanent, X_WF, y.reshape(N, 2), point_valid, phase is Phase.PROBE,
                min_step=c.model_sample_step, max_samples=c.model_max_samples,
            )
            if added:
                ms = replace(ms, samples=samples, permanent=permanent, new_samples=ms.new_samples + 1,
                             q0=q.copy() if ms.q0 is None else ms.q0)
        if probe_ended and ms.samples.num_samples:
            # First fit: initialise from the probe's linear Jacobian (tool space).
            L = estimate
            X0 = ms.samples.X_WF[0]
            if c.space == "joint":
                L = estimate @ np.linalg.pinv(self._kinematics.tool_jacobian(ms.q0))
            initial, reason = initial_camera_model(L, ms.samples.uv[0], row_init & ms.samples.valid[0].repeat(2),
                                                   X0, image_size)
            if initial is None:
                return replace(ms, ok=False, status=f"model fallback: {reason}", last_fit_time=t, new_samples=0)
            return self._fit(ms, initial, t, c.model_iterations)
        due = (
            c.model_refit_period_s > 0
            and ms.model is not None
            and ms.new_samples > 0
            and active
            and phase not in _FROZEN_PHASES + (Phase.PROBE,)
            and t - max(ms.last_fit_time, ms.last_check_time) >= c.model_refit_period_s - 1e-9
        )
        if not due:
            return ms
        if refit_wanted(ms.model, ms.samples, ms.new_samples, ms.fit_samples, ms.rms_px,
                        growth=c.model_refit_growth, tolerance_px=c.model_refit_tolerance_px):
            return self._fit(ms, ms.model, t, c.model_refit_iterations)
        return replace(ms, last_check_time=t)

    def _fit(self, ms: _ModelState, initial: CameraModel, t: float, iterations: int) -> _ModelState:
        c = self._config
        fit = fit_camera_model(
            ms.samples, initial, loss_scale_px=c.model_loss_scale_px, max_rms_px=c.model_max_rms_px,
            max_iterations=iterations, rigid=self._rigid,
        )
        # Warm-start the next refit from the last good model when this one is poor.
        model = fit.model if (fit.ok or not ms.ok) and fit.model is not None else ms.model
        return replace(
            ms,
            model=model,
            ok=fit.ok,
            status="" if fit.ok else f"model fallback: {fit.reason}",
            rms_px=fit.rms_px,
            observations=fit.num_observations,
            condition=fit.condition_number,
            fit_samples=fit.num_samples,
            fits=ms.fits + 1,
            last_fit_time=t,
            new_samples=0,
        )

    # ---- output ---------------------------------------------------------

    def _model_report(self, st: _EstimatorState) -> dict:
        ms = st.model
        if ms is None:
            return {}
        return dict(
            model_status=ms.status,
            model_rms_px=ms.rms_px,
            model_samples=ms.fit_samples,
            model_observations=ms.observations,
            model_condition=ms.condition,
            model_fits=ms.fits,
            model_intrinsics=ms.model.intrinsics if ms.model is not None else np.zeros(0),
            model=ms.model if ms.ok else None,
        )

    def _recursive_name(self) -> str:
        return "broyden" if self._config.method == "model" else self._config.method

    def _uninitialized_output(self, st: _EstimatorState | None = None) -> JacobianEstimate:
        return JacobianEstimate.uninitialized(
            self._num_points, self._num_joints, self._config.space, self._config.method,
            **(self._model_report(st) if st is not None else {}),
        )

    def _calc_model_rms(self, context, output) -> None:
        ms = self._get_state(context).model
        output.SetAtIndex(0, float(ms.rms_px) if ms is not None and ms.ok else math.nan)

    def _calc_model_intrinsics(self, context, output) -> None:
        ms = self._get_state(context).model
        model = None if ms is None else ms.in_use
        output.SetFromVector(np.full(5, math.nan) if model is None else np.asarray(model.intrinsics, dtype=float))

    def _jacobian_at(self, st: _EstimatorState, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(J at the joints q, its rows, its source) from the state; ``points`` the
        measured pixels (the rig edges' rows of a model Jacobian are evaluated there)."""
        model = None if st.model is None else st.model.in_use
        use_model = model is not None
        n = self._num_joints
        q_ok = bool(np.all(np.isfinite(q)))
        J_F = self._kinematics.tool_jacobian(q) if q_ok and (use_model or self._config.space == "tool") else None
        if self._config.space == "joint":
            J = st.estimate.copy()
        elif q_ok:
            J = st.estimate @ J_F
        else:
            J = np.full((2 * self._num_points, n), np.nan)  # the servo stops on it
        row_valid = st.row_init.copy()
        source = self._recursive_name()
        if use_model and q_ok:
            # Cheap: the fit ran in the update; here only the analytic Jacobian of the
            # model at the present pose, at the model's own projections and depths for its
            # rigid points. Not at the measured pixels: their noise moved J's weak directions
            # from tick to tick (J+ of the plan's 60 px/s under noise), and the planned frame jittered off
            # its line (Case I/II at 0.5 px, 8 noise seeds, with the repeated probe of its earlier
            # rms / probe_noise_px size: path 1.040 -> 1.035 x the line, median;
            # noise-free runs unchanged: with exact features the model reprojects its samples
            # to 0.000 px, rendered in our station within the 0.25 px that would repeat a probe).
            # The rig edges' midpoints are no fixed points (the model holds an effective
            # position for each): their rows stay at the measured pixels.
            at = np.where(self._rigid[:, None], np.nan, points)
            L, rows = model.tool_jacobian(self._kinematics.tool_pose(q).GetAsMatrix4(), at)
            J = np.where(rows[:, None], L @ J_F, J)
            row_valid = row_valid | rows
            source = "model"
        elif use_model:
            J = np.full((2 * self._num_points, n), np.nan)
            source = "model"
        return J, row_valid, source

    def _calc_jacobian(self, context, output) -> None:
        st = self._get_state(context)
        use_model = st.model is not None and st.model.in_use is not None
        if not (st.initialized or use_model):
            output.set_value(self._uninitialized_output(st))
            return
        n = self._num_joints
        x = np.asarray(self._joint_state.Eval(context), dtype=float)
        q, v = x[:n], x[n:]
        features = self._features.Eval(context)
        _, valid_now = _feature_vector(features, self._num_points)
        points = np.asarray(features.points, dtype=float)
        J, row_valid, source = self._jacobian_at(st, q, points)
        # Half a period ahead at the measured joint velocity: the command about to be
        # held over the period moves the image by J(q + T v / 2) qdot T, wrong only in the
        # third order of T (the midpoint rule). A joint-space estimate cannot be moved.
        J_ahead = None
        if (self._config.space == "tool" or use_model) and np.all(np.isfinite(v)) and np.any(v != 0.0):
            J_ahead, _, _ = self._jacobian_at(st, q + 0.5 * self._period * v, points)
        rows = row_valid & valid_now & np.all(np.isfinite(J), axis=1)
        # Features constrain the camera's 6-DOF pose: J has rank min(6, n) at most, and a
        # redundant arm's (n > 6) trailing singular values are zero by construction.
        task_rank = min(TASK_DOF, n)
        sv = np.linalg.svd(J[rows], compute_uv=False)[:task_rank] if rows.any() else np.zeros(0)
        full_rank = sv.size == task_rank and sv[-1] > sv[0] * max(J.shape) * np.finfo(float).eps
        output.set_value(
            JacobianEstimate(
                J=J,
                J_ahead=J_ahead,
                row_valid=row_valid,
                initialized=True,
                singular_values=sv,
                condition_number=float(sv[0] / sv[-1]) if full_rank else math.inf,
                updates=st.updates,
                space=self._config.space,
                method=self._config.method,
                source=source,
                **self._model_report(st),
            )
        )
