"""REFINE: dithered refinement at the end of a servo task.

A mix-in of :class:`~uvs.systems.supervision.SupervisorLogic`. A small zero-mean
joint dither (``uvs.systems.dither``) is sampled over whole cycles; the features
averaged over a cycle, compared with the taught reference averaged over the same
dither, average the detector's pixel quantization away; each cycle corrects the
dither's centre by J+ of the averaged error, until it is below tolerance.

Under detector noise a fixed gain would leave the centre jittering at the noise of
one cycle's mean. Each cycle therefore also measures the noise per frame, from what
the linear model y = y_c + J (q - q_c) leaves in its own samples; once a cycle's
error is within ``refine_noise_ratio`` standard errors of its mean, the error is
noise and the cycles are averaged: the centre goes on with the fixed gain, and the
goal is the mean of the centres it reaches (the first few left out), whose noise falls
as 1/sqrt(k)
however wrong J is along its weak directions (:func:`refine_step`). REFINE ends,
on that goal, when its standard error is within ``refine_tolerance_px`` (at once
without noise) or after ``refine_cycles``.

Under noise REFINE first checks J at the goal (the goal probe): when its first cycle
measures the detector's noise (:func:`detector_noise`) above ``refine_probe_noise_px``,
each joint turns in turn ``refine_probe_deg`` to either side of the dither's centre
(less where a mark would leave the view), ``refine_probe_frames`` frames are averaged at
rest at each side, and central differences give J there (:func:`goal_probe_jacobian`).
The rows of the estimator's J that the probe contradicts by far more than its own noise
(:func:`rows_the_probe_contradicts`: a rig edge's midpoint the camera model misplaced,
hundreds of px/rad off, which the dither's small motion cannot show under noise) are left
out of the cycles. Where the rest is still blind along a direction (:func:`lowest_gain`
below ``refine_probe_min_gain`` by two of its standard errors: the correction there would
be ~zero) the cycles use the J measured; elsewhere they keep the estimator's, which is
fitted to far more samples. Noise-free features skip it.

Each rig edge's midpoint counts across and along its edge apart (:func:`edge_rows`),
each kind of row weighed by the noise the cycle measures in it (:func:`kind_weights`):
where a midpoint sits along its edge depends on the bar's aliased ends, several times
less precise than its sides, and chasing it left the taught pose millimetres away in
Drake's default scene; under noise that is the same in every direction all rows count.
Holding still (one taught image, below) cannot measure how the rows alias: the
along-edge rows are then left out.

With one taught image (no frames recorded around the taught pose) the reference
carries the detector's quantization at the taught pose itself, and a dither would
compare the two different averages (measured: 0.8 mm off in Case I). Then REFINE
holds still instead (amplitude 0): the detector is deterministic, the error of the
frames averaged at rest is exactly zero at the taught pose, and the same J+ steps
drive it there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uvs.systems.features import ImageFeatures, servo_features
from uvs.systems.immutable import replace
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import TASK_DOF
from uvs.systems.servo_controller import damped_pseudoinverse
from uvs.systems.supervisor_motion import joint_move, symmetric_amplitudes_in_view
from uvs.systems.supervisor_state import Motion, SupervisorInputs, SupervisorState


class RefinePhase:
    """The REFINE phase of the Supervisor's state machine."""

    def _refine(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        """Dithered refinement: average the features over a known zero-mean joint motion
        (the taught reference was averaged over the same motion), correct the pose by
        J+ of the averaged error, repeat; end at rest on the last centre (under noise, on the
        averaged cycles' goal: :func:`refine_step`)."""
        cfg = self.config
        t = inp.t
        period = cfg.refine_samples * self.period_s
        if state.step == "":
            # One cycle to enter the orbit, then sample the next ones.
            return replace(state, step="enter", step_started=t, motion=self._dither(inp.q, t), refine_samples=(),
                           refine_goals=())
        m = state.motion
        if state.step.startswith("goal_probe"):
            return self._goal_probe(state, inp)
        if state.step == "enter":
            if t - m.t0 >= period - 1e-9:
                return replace(state, step="sample", refine_samples=())
            return state
        if state.step == "return":
            if self._arrived(state, inp):
                return self._enter(state, Phase.DONE, t, motion=Motion())
            return state
        f = servo_features(inp.features)
        sample = (np.array(inp.q, dtype=float), f.point_vector(), f.row_valid())
        samples = state.refine_samples + (sample,)
        if len(samples) < cfg.refine_samples:
            return replace(state, refine_samples=samples)
        Q = np.array([s_[0] for s_ in samples])
        Y = np.array([s_[1] for s_ in samples])
        rows = np.all([s_[2] for s_ in samples], axis=0)
        J = np.asarray(inp.jacobian.J if state.refine_jacobian is None else state.refine_jacobian, dtype=float)
        ref = np.asarray(inp.refined_reference, dtype=float)
        rows &= np.isfinite(ref) & np.all(np.isfinite(J), axis=1)
        # Marks as they are, each edge midpoint across and along its edge (see edge_rows),
        # weighed by how much each kind of row varies (dithered), or the along-edge rows
        # left out (holding still, which cannot see how they alias).
        P, kinds = edge_rows(inp.features)
        used = (np.abs(P) @ (~rows).astype(float) == 0.0) & np.any(P != 0.0, axis=1)
        if not self.dithered_reference:
            used &= kinds != ALONG_EDGE
        Y = np.where(used, np.where(rows, Y, 0.0) @ P.T, np.nan)
        J = P @ np.where(rows[:, None], J, 0.0)
        ref = P @ np.where(rows, ref, 0.0)
        # A row that J does not explain (its J row wrong: an edge midpoint the camera model
        # placed badly) would pass the dither's motion off as noise and corrupt the cycle's.
        unexplained = unexplained_rows(row_noise(Q, Y, J), kinds, used)
        rows = used & ~unexplained
        Y = np.where(rows, Y, np.nan)
        y_centre, noise_px = cycle_intercept(Q, Y, J, m.q_ref)
        e = np.where(rows, y_centre - ref, 0.0)
        # RMS per feature: a mark's 2-D error, an edge midpoint's (across and, where used, along).
        features_used = rows[kinds == MARK].sum() / 2 + rows[kinds == ACROSS_EDGE].sum()
        rms = float(np.sqrt(np.sum(e**2) / max(features_used, 1)))
        # Holding still, the rows vary only by the arm's jitter, not by how they alias: equal weights.
        weight = kind_weights(row_noise(Q, Y, J), kinds, rows) if self.dithered_reference else np.ones(len(e))
        cycle = state.refine_cycle + 1
        informative = rows.sum() >= 8  # enough rows for J+ of the pose
        if informative and cfg.refine_probe_noise_px > 0 and math.isnan(state.refine_probe_detector_noise):
            # Once, on the first informative cycle: noisy features get J checked at the goal first
            # (see SupervisorConfig.refine_probe_noise_px). The marks' rows: the edges' alias more.
            noise = detector_noise(Q, Y[:, rows & (kinds == MARK)])
            state = replace(state, refine_probe_detector_noise=noise)
            if noise > cfg.refine_probe_noise_px:
                probe = self._start_goal_probe(state, inp, cycle, rms, noise)
                if probe is not None:
                    return probe
                state = self._event(state, t, f"goal probe skipped (detector noise {noise:.3f} px per frame): no "
                                              "joint can turn a third of refine_probe_deg with the marks in view "
                                              "and inside its limits; the cycles go on with the estimator's J")
        if informative:
            step = refine_step(weight[rows] * e[rows], noise_px, len(samples), state.refine_averaged,
                               cfg.refine_noise_ratio)
            # Rank 6 (the camera's pose), as the servo law: a redundant arm's 7th direction of an
            # estimated J is noise, and inverting it would move the tool.
            correction = (-damped_pseudoinverse(weight[rows, None] * J[rows], 0.0, 0.0, TASK_DOF)
                          @ (weight[rows] * e[rows]))
            centre = m.q_ref + cfg.refine_gain * correction
            # Under noise the orbit goes on with the fixed gain, and its new centre joins the
            # average (Polyak-Ruppert: the mean of the iterates).
            goals = state.refine_goals + (centre,) if step.averaged else ()
            what = (f"averaging cycle {step.averaged}, noise {noise_px:.3f} px per frame, estimate "
                    f"+-{step.standard_error_px:.4f} px" if step.averaged else f"noise {noise_px:.3f} px per frame")
        else:  # nothing to correct by: the cycle neither counts nor ends the averaging
            step = RefineStep(averaged=state.refine_averaged, standard_error_px=math.inf)
            centre, goals = m.q_ref, state.refine_goals
            what = f"{int(rows.sum())} usable rows: no correction"
        if unexplained.any():
            what += f"; {int(unexplained.sum())} row(s) J does not explain left out"
        state = self._event(state, t, f"refine cycle {cycle}: dithered feature error {rms:.4f} px ({what})")
        # (A cycle without rows has an RMS of 0: it says nothing of the pose.)
        done = ((informative and rms < cfg.refine_tolerance_px) or step.standard_error_px < cfg.refine_tolerance_px
                or cycle >= cfg.refine_cycles)
        if done:
            goal = averaged_goal(goals) if goals else centre
            return replace(state, step="return", step_started=t, refine_cycle=cycle, refine_error_px=rms,
                           refine_goals=goals, motion=joint_move(inp.q, goal, t, cfg))
        return replace(state, refine_cycle=cycle, refine_error_px=rms, refine_samples=(), refine_goals=goals,
                       motion=replace(m, q_ref=centre))

    def _dither(self, centre: np.ndarray, t: float) -> Motion:
        """REFINE's dither cycle around ``centre`` from t (amplitude 0 with one taught image)."""
        cfg = self.config
        return Motion(kind="dither", q_ref=np.array(centre, dtype=float), t0=t,
                      duration=cfg.refine_samples * self.period_s,
                      amplitude=math.radians(cfg.refine_amplitude_deg) if self.dithered_reference else 0.0)

    def _start_goal_probe(self, state: SupervisorState, inp: SupervisorInputs, cycle: int, rms: float,
                          noise: float) -> SupervisorState | None:
        """The goal probe, after the first cycle found the features noisy: each joint in turn to
        either side of the dither's centre, at rest, then back, where the cycles start anew
        (this cycle's correction is not made). None when no joint can turn a third of
        ``refine_probe_deg`` with every mark ``left_image_px`` inside the image (as the
        estimator's J predicts) and inside its limits."""
        cfg, t, f = self.config, inp.t, inp.features
        k = self.kinematics
        centre = np.array(state.motion.q_ref, dtype=float)
        wanted = math.radians(cfg.refine_probe_deg)
        J = np.asarray(inp.jacobian.J, dtype=float)
        amplitudes = symmetric_amplitudes_in_view(f.points, f.point_valid, J[: 2 * f.num_points], f.image_size,
                                                  cfg.left_image_px, wanted, k.q_upper - centre - 1e-3,
                                                  centre - k.q_lower - 1e-3)
        amplitudes = np.where(amplitudes >= wanted / 3.0, amplitudes, 0.0)
        if not np.any(amplitudes > 0):
            return None
        probed = np.flatnonzero(amplitudes > 0)
        degrees = np.degrees(amplitudes[probed])
        size = (f"+-{degrees.max():.1f} deg" if degrees.max() - degrees.min() < 0.05
                else f"+-{degrees.min():.1f}-{degrees.max():.1f} deg")
        state = self._event(state, t, f"refine cycle {cycle}: dithered feature error {rms:.4f} px (detector noise "
                                      f"{noise:.3f} px per frame, above refine_probe_noise_px "
                                      f"{cfg.refine_probe_noise_px:g}: the goal probe first)")
        state = self._event(state, t, f"goal probe: measuring J at the dither's centre, joint(s) "
                                      f"{', '.join(str(j) for j in probed)} by {size}, "
                                      f"{cfg.refine_probe_frames} frames at rest a side")
        # The estimator's J at the centre, against which the probe's is judged (it changes with q).
        state = replace(state, refine_cycle=cycle, refine_error_px=rms, refine_samples=(), refine_probe_centre=centre,
                        refine_probe_amplitudes=tuple(float(a) for a in amplitudes), refine_probe_means=(),
                        refine_probe_estimate=J)
        return self._goal_probe_leg(state, inp, 0)

    def _goal_probe_legs(self, state: SupervisorState) -> list[tuple[int, float]]:
        """(joint, signed amplitude) of each side the goal probe visits, in order."""
        return [(j, sign * a) for j, a in enumerate(state.refine_probe_amplitudes) if a > 0 for sign in (1.0, -1.0)]

    def _goal_probe_leg(self, state: SupervisorState, inp: SupervisorInputs, leg: int) -> SupervisorState:
        joint, amplitude = self._goal_probe_legs(state)[leg]
        target = np.array(state.refine_probe_centre, dtype=float)
        target[joint] += amplitude
        return replace(state, step="goal_probe_move", step_started=inp.t, refine_samples=(),
                       motion=joint_move(inp.q, target, inp.t, self.config))

    def _goal_probe(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        """The goal probe's steps: a move to a side, then frames at rest there; after the last
        side J is measured (:func:`goal_probe_jacobian`) and the arm returns to the centre,
        where the dither starts again."""
        cfg, t, m = self.config, inp.t, state.motion
        # At rest once the move's time is up (the differences use the joints measured there, so
        # the pull's last fraction of a milliradian does not need waiting for).
        arrived = t - m.t0 >= m.duration - 1e-9 and self._at_rest(inp)
        if state.step == "goal_probe_move":
            return replace(state, step="goal_probe_sample", step_started=t, refine_samples=()) if arrived else state
        if state.step == "goal_probe_return":
            if not arrived:
                return state
            return replace(state, step="enter", step_started=t, motion=self._dither(state.refine_probe_centre, t),
                           refine_samples=(), refine_goals=())
        f = servo_features(inp.features)
        samples = state.refine_samples + ((np.array(inp.q, dtype=float), f.point_vector(), f.row_valid()),)
        if len(samples) < cfg.refine_probe_frames:
            return replace(state, refine_samples=samples)
        Q = np.array([s_[0] for s_ in samples])
        Y = np.where(np.array([s_[2] for s_ in samples]), np.array([s_[1] for s_ in samples]), np.nan)
        means = state.refine_probe_means + ((Q.mean(axis=0), Y.mean(axis=0)),)
        state = replace(state, refine_probe_means=means, refine_samples=())
        legs = self._goal_probe_legs(state)
        if len(means) < len(legs):
            return self._goal_probe_leg(state, inp, len(means))
        J_old = np.asarray(state.refine_probe_estimate, dtype=float)
        sides = [(joint, q_mean, y_mean) for (joint, _), (q_mean, y_mean) in zip(legs, means)]
        J_goal = goal_probe_jacobian(J_old, sides)
        # Each measured column's noise: two means of refine_probe_frames frames over the joint's move.
        column_noise = np.zeros(J_old.shape[1])
        for (joint, _), (q_plus, _), (q_minus, _) in zip(legs[::2], means[::2], means[1::2]):
            column_noise[joint] = (state.refine_probe_detector_noise * math.sqrt(2.0 / cfg.refine_probe_frames)
                                   / abs(q_plus[joint] - q_minus[joint]))
        # Rows the probe contradicts are left out (the feature misplaced by the estimator's model,
        # or one whose image moves unlike a line: neither J serves it); then, if the rest is
        # blind along a direction, the probe's J is used whole.
        wrong = rows_the_probe_contradicts(J_old, J_goal, column_noise)
        J_fixed = np.where(wrong[:, None], np.nan, J_old)
        gain, spread = lowest_gain(J_fixed, J_goal, column_noise)
        blind = gain + GAIN_CONFIDENCE * spread < cfg.refine_probe_min_gain
        what = []
        if wrong.any():
            names = ", ".join(_row_name(i, inp.features.num_points) for i in np.flatnonzero(wrong))
            off = float(np.max(np.linalg.norm((J_old - J_goal)[wrong], axis=1)))
            what.append(f"the estimator's row(s) {names} contradicted ({off:.0f} px/rad off; the probe's noise "
                        f"{np.linalg.norm(column_noise):.1f}): left out")
        what.append(f"J+ J_probe's lowest eigenvalue {gain:.2f} +- {spread:.2f}"
                    + (f", below refine_probe_min_gain {cfg.refine_probe_min_gain:g}: the estimator's J is blind "
                       "along a direction, the cycles use the J measured" if blind else
                       f": {'the rest of ' if wrong.any() else ''}the estimator's J is kept"))
        J_used = J_goal if blind else (J_fixed if wrong.any() else None)
        state = self._event(state, t, f"goal probe: J measured ({len(legs) // 2} joints); {'; '.join(what)}")
        return replace(state, step="goal_probe_return", step_started=t, refine_jacobian=J_used,
                       motion=joint_move(inp.q, state.refine_probe_centre, t, cfg))


def _row_name(row: int, num_points: int) -> str:
    """A servo-feature row's name: P3.u, E1.v (marks first, then the edge midpoints)."""
    feature, axis = divmod(int(row), 2)
    return (f"P{feature}" if feature < num_points else f"E{feature - num_points}") + (".u", ".v")[axis]


MARK, ACROSS_EDGE, ALONG_EDGE = 0, 1, 2
"""The kinds of :func:`edge_rows`."""

NOISE_FLOOR_PX = 0.005
"""Added in quadrature to each kind's noise (px per frame) in :func:`kind_weights`, so
that noise-free features (whose cycle leaves only the linear model's error) weigh nearly alike."""


def edge_rows(features: ImageFeatures) -> tuple[np.ndarray, np.ndarray]:
    """REFINE's rows: each mark's (u, v), each edge midpoint across and along its edge.

    An edge's midpoint is a servo feature (:func:`~uvs.systems.features.servo_features`),
    but where it sits along the edge depends on where the detector finds the bar's two
    ends, which a rendered image gives far less precisely than the bar's sides: in
    Drake's default scene (640 x 480, no supersampling) the midpoint's error changes by
    0.19 px RMS along the edge and 0.03 px across it when the camera moves a fraction
    of a pixel (a mark's: 0.05 px). So REFINE splits each midpoint into its two
    directions and weighs each kind of row by its own noise (:func:`kind_weights`).

    Args:
        features: the detector's features (the segments give the edges' directions).

    Returns:
        (P, kinds): P (2 (N_marks + N_edges), same) takes a servo-feature vector
        (:meth:`ImageFeatures.point_vector` of ``servo_features``) to those rows, an
        orthonormal change of axes per edge (a zero row where an edge is not seen or
        has no length); kinds (same length) says MARK, ACROSS_EDGE or ALONG_EDGE.
    """
    n_p, n_s = features.num_points, features.num_segments
    m = 2 * (n_p + n_s)
    P = np.zeros((m, m))
    P[np.arange(2 * n_p), np.arange(2 * n_p)] = 1.0
    kinds = np.full(m, MARK)
    kinds[2 * n_p::2], kinds[2 * n_p + 1::2] = ACROSS_EDGE, ALONG_EDGE
    if n_s:
        d = features.segments[:, 1] - features.segments[:, 0]
        length = np.linalg.norm(d, axis=1)
        ok = features.segment_valid & np.isfinite(length) & (length > 1e-9)
        for j in np.flatnonzero(ok):
            u = d[j] / length[j]
            c = 2 * (n_p + j)
            P[c, c:c + 2] = (-u[1], u[0])
            P[c + 1, c:c + 2] = u
    return P, kinds


def row_noise(Q: np.ndarray, Y: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Per coordinate, the RMS of what y_i = y_c + J (q_i - q_c) leaves in one cycle's
    samples, one degree of freedom spent on the mean (NaN where a sample is not finite,
    0 with fewer than two samples)."""
    Q = np.asarray(Q, dtype=float)
    Y = np.asarray(Y, dtype=float)
    n = len(Y)
    if n < 2:
        return np.zeros(Y.shape[1])
    residual = (Y - Y.mean(axis=0)) - (Q - Q.mean(axis=0)) @ np.asarray(J, dtype=float).T
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.sum(residual**2, axis=0) / (n - 1))


#: A row whose cycle residual (:func:`row_noise`) is above this many times its kind's median
#: and above UNEXPLAINED_MIN_PX is one that J does not explain (Gaussian noise over a cycle's
#: 16 samples spreads a row's residual by ~20 % around the others').
UNEXPLAINED_FACTOR = 10.0
#: ... and above this (px per frame): noise-free rows (a linear model's error, ~0.001-0.05 px)
#: are never left out.
UNEXPLAINED_MIN_PX = 1.0


def unexplained_rows(noise: np.ndarray, kinds: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The used rows that J does not explain: their :func:`row_noise` is above
    ``UNEXPLAINED_FACTOR`` times the median of their kind's used rows and above
    ``UNEXPLAINED_MIN_PX``.

    Measured (a noise-study start at 0.5 px, IBUVS-R): the camera model placed one rig
    edge's midpoint so badly that its J row predicted +-270 px for a dither that moved it
    +-3 px; its 150 px residual made the cycle's noise 24 px per frame, REFINE averaged
    its 60 cycles as noise and ended 8 mm off.
    """
    noise = np.asarray(noise, dtype=float)
    out = np.zeros(len(noise), dtype=bool)
    ok = np.asarray(rows, dtype=bool) & np.isfinite(noise)
    for kind in np.unique(kinds[ok]):
        sel = ok & (kinds == kind)
        limit = max(UNEXPLAINED_FACTOR * float(np.median(noise[sel])), UNEXPLAINED_MIN_PX)
        out |= sel & (noise > limit)
    return out


def kind_weights(noise: np.ndarray, kinds: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Least-squares weights of REFINE's rows: 1 / (their kind's noise), relative to all rows'.

    Each kind's noise is the RMS of its used rows' :func:`row_noise`, with
    NOISE_FLOOR_PX added in quadrature; the weights are scaled so that rows at the
    overall RMS noise weigh 1 (equal noise: all 1, the plain least squares). Unused
    rows get 1.
    """
    noise = np.asarray(noise, dtype=float)
    w = np.ones(len(noise))
    ok = rows & np.isfinite(noise)
    if not ok.any():
        return w
    overall = math.sqrt(float(np.mean(noise[ok] ** 2)) + NOISE_FLOOR_PX**2)
    for kind in np.unique(kinds[ok]):
        sel = ok & (kinds == kind)
        w[sel] = overall / math.sqrt(float(np.mean(noise[sel] ** 2)) + NOISE_FLOOR_PX**2)
    return w


def cycle_intercept(Q: np.ndarray, Y: np.ndarray, J: np.ndarray, q_centre: np.ndarray) -> tuple[np.ndarray, float]:
    """The features at the dither's centre from one cycle's samples, and the noise per frame.

    The samples obey y_i = y_c + J (q_i - q_c) + noise to first order, so the intercept
    ``mean(Y) - J (mean(Q) - q_c)`` is exact even when the arm's lag makes the executed
    dither differ from the commanded one. The noise is the RMS (over the finite
    coordinates) of what the same model leaves in each sample, with one degree of
    freedom per coordinate spent on the mean: the detector's noise per coordinate and
    frame, estimated from the data (a deterministic detector's quantization, which
    the dither varies, shows up as noise too).

    Args:
        Q: (n, dof) joint positions of the samples.
        Y: (n, m) feature vectors of the samples (NaN where not seen).
        J: (m, dof) image Jacobian at the centre.
        q_centre: (dof,) the dither's centre.

    Returns:
        (y_c (m,), noise in px; 0 with fewer than 2 samples).
    """
    Q = np.asarray(Q, dtype=float)
    Y = np.asarray(Y, dtype=float)
    y_c = Y.mean(axis=0) - J @ (Q.mean(axis=0) - np.asarray(q_centre, dtype=float))
    noise = row_noise(Q, Y, J)
    finite = np.isfinite(noise)
    if len(Y) < 2 or not finite.any():
        return y_c, 0.0
    return y_c, float(np.sqrt(np.mean(noise[finite] ** 2)))


@dataclass(frozen=True)
class RefineStep:
    """What one REFINE cycle does with its averaged error.

    Attributes:
        averaged: the cycles averaged so far, this one included (0 while the error is
            above the noise; the first few are not in the goal's mean, see
            :func:`averaging_tail_start`).
        standard_error_px: the expected RMS (per point, px) of what the noise leaves in
            the averaged estimate of the goal (inf while not averaging).
    """

    averaged: int
    standard_error_px: float


#: At most this many of the first averaged REFINE cycles are left out of the goal's mean.
AVERAGING_BURN_IN = 5


def averaging_tail_start(k: int) -> int:
    """Of k averaged REFINE cycles, the first whose centre the goal's mean takes.

    The first quarter, at most :data:`AVERAGING_BURN_IN`, are left out: the orbit was
    still converging from where averaging began. At the fixed gain the orbit converges geometrically, by
    1 - gain x a a cycle where J+ J_true is a along a direction (a = 1/3, J three times
    too large there, at gain 0.8: 5 cycles leave a quarter of the offset, whose share in
    the mean then falls as 1/n); leaving out more costs noise (a quarter of 60 cycles:
    15 % more error at 1.0 px, measured on the noise study with the mean of the cycles'
    goal estimates)."""
    return min(k // 4, AVERAGING_BURN_IN)


def averaged_goal(goals: tuple[np.ndarray, ...]) -> np.ndarray:
    """The goal REFINE ends on under noise: the mean of the centres the averaged cycles
    reached (joint positions), from :func:`averaging_tail_start` on."""
    return np.mean(np.asarray(goals[averaging_tail_start(len(goals)):], dtype=float), axis=0)


def refine_step(e: np.ndarray, noise_px: float, samples: int, averaged: int, noise_ratio: float) -> RefineStep:
    """Whether a REFINE cycle's error is noise, and then how good the averaged goal is.

    Each cycle moves the dither's centre by ``refine_gain`` of its correction J+ e, as a
    noise-free refinement always has. While the cycle's averaged error ``e`` (per
    coordinate RMS) is more than ``noise_ratio`` times what the noise alone gives a
    mean of ``samples`` frames (``noise_px / sqrt(samples)``), that is all. Once it is
    not, the error is mostly noise, and the fixed gain keeps the centre jittering at that
    level: the cycles are then averaged (Polyak-Ruppert), the goal being the mean of
    the centres the cycles reach (the first few left out: :func:`averaging_tail_start`),
    where REFINE ends. Its noise falls as 1 / sqrt(k) whatever J's error, and a
    refinement that averages one cycle ends where the fixed gain takes it. (A gain falling as 1/k, the centre the running mean from the
    first noisy cycle on, does the same with an exact J, but J's error along a weak
    direction, where J+ J_true is a, makes the start's offset decay only as k^-(gain a):
    with the model J 2-3x too large along a shift against a tilt, a noise-study start
    ended 0.5 mm off after 47 cycles, still falling.) A cycle whose error is signal
    again (the arm was pushed) restarts the count; a cycle with too few rows to correct
    by neither counts nor restarts it.

    Args:
        e: the cycle's averaged feature error on the rows it uses (px).
        noise_px: the noise per coordinate and frame (:func:`cycle_intercept`).
        samples: frames in the cycle.
        averaged: the cycles averaged so far (0 = not averaging).
        noise_ratio: ``SupervisorConfig.refine_noise_ratio``.
    """
    e = np.asarray(e, dtype=float)
    per_coordinate = float(np.sqrt(np.mean(e**2))) if e.size else 0.0
    standard_error = noise_px / math.sqrt(max(samples, 1))
    if e.size == 0 or per_coordinate > noise_ratio * standard_error:
        return RefineStep(averaged=0, standard_error_px=math.inf)
    k = averaged + 1
    used = k - averaging_tail_start(k)
    return RefineStep(averaged=k, standard_error_px=math.sqrt(2.0) * standard_error / math.sqrt(used))


def detector_noise(Q: np.ndarray, Y: np.ndarray) -> float:
    """The detector's noise per coordinate and frame (px) in one REFINE cycle, without a J.

    Each coordinate is fitted by its own least-squares line in the joints over the
    cycle (y_i = y_0 + G (q_i - mean q), G free), so a wrong J cannot pass the
    dither's motion off as noise; the residual's RMS with n - 1 - rank degrees of
    freedom per coordinate is the noise (a 7-joint dither spans 6 directions: its
    rank is what counts). Coordinates not finite in every sample are left out.

    Args:
        Q: (n, dof) joint positions of the cycle's samples.
        Y: (n, m) their feature rows (NaN where not seen).

    Returns:
        The noise in px (0 when no coordinate, or no degree of freedom, is left).
    """
    Q = np.asarray(Q, dtype=float)
    Y = np.asarray(Y, dtype=float)
    Y = Y[:, np.all(np.isfinite(Y), axis=0)]
    if Y.shape[1] == 0 or len(Q) < 2:
        return 0.0
    D = Q - Q.mean(axis=0)
    Yc = Y - Y.mean(axis=0)
    G, _, rank, _ = np.linalg.lstsq(D, Yc, rcond=None)
    dof = len(Q) - 1 - int(rank)
    if dof <= 0:
        return 0.0
    residual = np.sum((Yc - D @ G) ** 2, axis=0)
    return float(np.sqrt(np.sum(residual) / (dof * Y.shape[1])))


def goal_probe_jacobian(J: np.ndarray, sides: list[tuple[int, np.ndarray, np.ndarray]]) -> np.ndarray:
    """The image Jacobian measured by central differences at the goal probe's sides.

    For each joint j visited on both sides (+ and -, at rest, frames averaged),
    column j is (y+ - y-) - J_others (q+ - q-)_others over (q+ - q-)_j: the other
    joints' small differences between the two rests (the pull onto each pose) are
    taken off with J's columns. Central differences cancel the second-order term. A
    row not seen at both sides, and every joint not visited, keep J's values.

    Args:
        J: (m, dof) the estimator's J (for the other joints' differences, and the fallback).
        sides: (joint, mean q (dof,), mean y (m,)) per side, the + side of a joint
            before its - side.

    Returns:
        (m, dof) J with the measured columns' finite entries replaced.
    """
    J = np.asarray(J, dtype=float)
    out = J.copy()
    by_joint: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for joint, q_mean, y_mean in sides:
        by_joint.setdefault(int(joint), []).append((np.asarray(q_mean, dtype=float), np.asarray(y_mean, dtype=float)))
    for joint, pair in by_joint.items():
        if len(pair) != 2:
            raise ValueError(f"sides: joint {joint} needs one side each way, got {len(pair)}")
        (q_plus, y_plus), (q_minus, y_minus) = pair
        dq = q_plus - q_minus
        if not abs(dq[joint]) > 1e-9:
            raise ValueError(f"sides: joint {joint} did not move between its two sides ({dq[joint]:g} rad)")
        others = dq.copy()
        others[joint] = 0.0
        with np.errstate(invalid="ignore"):
            column = ((y_plus - y_minus) - np.nan_to_num(J) @ others) / dq[joint]
        out[:, joint] = np.where(np.isfinite(column), column, J[:, joint])
    return out


#: A row of the estimator's J that differs from the goal probe's by more than this many times
#: the median row's difference, and by more than PROBE_ROW_NOISE_FACTOR times the probe's own
#: noise, is one the estimator got wrong (:func:`rows_the_probe_contradicts`).
PROBE_ROW_FACTOR = 10.0
PROBE_ROW_NOISE_FACTOR = 5.0


def rows_the_probe_contradicts(J: np.ndarray, J_probe: np.ndarray, column_noise: np.ndarray) -> np.ndarray:
    """The rows of the estimator's J that the goal probe shows wrong.

    Under noise the camera model can place one rig edge's midpoint badly: on the three of
    300 starts at 0.5 px that REFINE left 1.8-5.7 mm off, that edge's two rows were
    195-724 px/rad off the probe's (the median row 5-8 px/rad off, the probe's noise
    ~4.6 px/rad per row), and with them J+_model J_probe had an eigenvalue of -0.01-0.09
    (without them 0.90-0.98). The 0.25 deg dither moves such a row's prediction by only
    1-3 px, within what REFINE's own test (:func:`unexplained_rows`) lets pass as noise
    at 0.5 px; the probe's +-3 deg moves it by tens of pixels.

    Args:
        J: (m, n) the estimator's J.
        J_probe: (m, n) the goal probe's.
        column_noise: (n,) sd of J_probe's entries per column (px/rad).

    Returns:
        (m,) True where both know the row and it differs from the probe's by more than
        PROBE_ROW_FACTOR times the median row's difference and PROBE_ROW_NOISE_FACTOR
        times the probe's noise per row (the norm of ``column_noise``).
    """
    J = np.asarray(J, dtype=float)
    J_probe = np.asarray(J_probe, dtype=float)
    rows = np.all(np.isfinite(J), axis=1) & np.all(np.isfinite(J_probe), axis=1)
    if not rows.any():
        return rows
    difference = np.linalg.norm(np.where(rows[:, None], J - J_probe, 0.0), axis=1)
    limit = max(PROBE_ROW_FACTOR * float(np.median(difference[rows])),
                PROBE_ROW_NOISE_FACTOR * float(np.linalg.norm(np.asarray(column_noise, dtype=float))))
    return rows & (difference > limit)


#: The goal probe's J replaces the estimator's only when J+ J_probe's lowest eigenvalue is
#: below refine_probe_min_gain by this many of its standard errors (the probe's own noise).
GAIN_CONFIDENCE = 2.0


def lowest_gain(J: np.ndarray, J_probe: np.ndarray, column_noise: np.ndarray) -> tuple[float, float]:
    """The lowest real part of the eigenvalues of J+ J_probe, and its standard error.

    What a step by J+ does along its worst direction, if J_probe were the truth (1: J
    right; ~0: J blind along a direction, its correction there none; < 0: the wrong
    way). J+ is of rank 6 (the camera's pose), as REFINE's step: with J = U S V^T over
    its 6 largest singular values, J+ J_probe = V S^-1 U^T J_probe, whose eigenvalues
    other than a redundant arm's structural zero are those of the 6 x 6
    A = S^-1 U^T J_probe V. REFINE weighs its rows and leaves out some; this judges
    J on the rows both know, unweighted.

    The probe's noise moves the eigenvalue: with independent errors of sd
    ``column_noise[j]`` in column j of J_probe, a simple eigenvalue lambda of A (right
    eigenvector u, left w) moves by (U S^-1 w)^T dJ (V u) / (w^T u), whose sd is
    |U S^-1 w| sqrt(sum_j column_noise_j^2 (V u)_j^2) / |w^T u| (for a complex
    eigenvalue the modulus of the complex move: up to sqrt(2) more than its real part's).

    Args:
        J: (m, n) the estimator's J (n >= 6).
        J_probe: (m, n) the goal probe's.
        column_noise: (n,) sd of J_probe's entries per column (px/rad).

    Returns:
        (lowest eigenvalue, its standard error); (NaN, NaN) when fewer than 6 rows are
        known or J has not rank 6 on them.
    """
    J = np.asarray(J, dtype=float)
    J_probe = np.asarray(J_probe, dtype=float)
    noise = np.asarray(column_noise, dtype=float)
    rows = np.all(np.isfinite(J), axis=1) & np.all(np.isfinite(J_probe), axis=1)
    if rows.sum() < TASK_DOF or J.shape[1] < TASK_DOF:
        return math.nan, math.nan
    U, S, Vt = np.linalg.svd(J[rows], full_matrices=False)
    U, S, V = U[:, :TASK_DOF], S[:TASK_DOF], Vt[:TASK_DOF].T
    if not S[-1] > 1e-9 * S[0]:
        return math.nan, math.nan
    A = (U.T @ J_probe[rows] @ V) / S[:, None]
    eigenvalues, right = np.linalg.eig(A)
    k = int(np.argmin(eigenvalues.real))
    left_values, left = np.linalg.eig(A.T)
    w = left[:, int(np.argmin(np.abs(left_values - eigenvalues[k])))]
    u = right[:, k]
    scale = abs(np.dot(w, u))
    if not scale > 1e-12:
        return float(eigenvalues[k].real), math.inf
    spread = np.linalg.norm(U @ (w / S)) * math.sqrt(float(np.sum(noise**2 * np.abs(V @ u) ** 2))) / scale
    return float(eigenvalues[k].real), float(spread)
