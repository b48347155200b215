"""REFINE: dithered refinement at the end of a servo task.

A mix-in of :class:`~uvs.systems.supervision.SupervisorLogic`. A small zero-mean
joint dither (``uvs.systems.dither``) is sampled over whole cycles; the features
averaged over a cycle, compared with the taught reference averaged over the same
dither, average the detector's pixel quantization away; each cycle corrects the
dither's centre by J+ of the averaged error, until it is below tolerance.

With one taught image (no frames recorded around the taught pose) the reference
carries the detector's quantization at the taught pose itself, and a dither would
compare the two different averages (measured: 0.8 mm off in Case I). Then REFINE
holds still instead (amplitude 0): the detector is deterministic, the error of the
frames averaged at rest is exactly zero at the taught pose, and the same J+ steps
drive it there.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from uvs.systems.features import servo_features
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import TASK_DOF
from uvs.systems.servo_controller import damped_pseudoinverse
from uvs.systems.supervisor_state import Motion, SupervisorInputs, SupervisorState


class RefinePhase:
    """The REFINE phase of the Supervisor's state machine."""

    def _refine(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        """Dithered refinement: average the features over a known zero-mean joint motion
        (the taught reference was averaged over the same motion), correct the pose by
        J+ of the averaged error, repeat; end at rest on the last centre."""
        cfg = self.config
        t = inp.t
        period = cfg.refine_samples * self.period_s
        amplitude = np.radians(cfg.refine_amplitude_deg) if self.dithered_reference else 0.0
        if state.step == "":
            # One cycle to enter the orbit, then sample the next ones.
            motion = Motion(kind="dither", q_ref=np.array(inp.q, dtype=float), t0=t, duration=period,
                            amplitude=amplitude)
            return replace(state, step="enter", step_started=t, motion=motion, refine_samples=())
        m = state.motion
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
        J = np.asarray(inp.jacobian.J, dtype=float)
        ref = np.asarray(inp.refined_reference, dtype=float)
        rows &= np.isfinite(ref) & np.all(np.isfinite(J), axis=1)
        # Intercept of y = y_c + J (q - centre) over the cycle: first-order exact even when
        # the arm's lag makes the executed dither differ from the commanded one.
        y_centre = Y.mean(axis=0) - J @ (Q.mean(axis=0) - m.q_ref)
        e = np.where(rows, y_centre - ref, 0.0)
        rms = float(np.sqrt(np.sum(e**2) / max(rows.sum() / 2, 1)))
        cycle = state.refine_cycle + 1
        state = self._event(state, t, f"refine cycle {cycle}: dithered feature error {rms:.4f} px")
        # Rank 6 (the camera's pose), as the servo law: a redundant arm's 7th direction of an
        # estimated J is noise, and inverting it would move the tool.
        dq = (-cfg.refine_gain * damped_pseudoinverse(J[rows], 0.0, 0.0, TASK_DOF) @ e[rows]
              if rows.sum() >= 8 else 0.0 * Q[0])
        centre = m.q_ref + dq
        if rms < cfg.refine_tolerance_px or cycle >= cfg.refine_cycles:
            return replace(state, step="return", step_started=t, refine_cycle=cycle, refine_error_px=rms,
                           motion=Motion(kind="joint", q_ref=centre))
        return replace(state, refine_cycle=cycle, refine_error_px=rms, refine_samples=(),
                       motion=replace(m, q_ref=centre))
