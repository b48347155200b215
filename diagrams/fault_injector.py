"""FaultInjector: occlusions, outliers and frozen frames on the camera's features (simulator side)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from uvs.diagrams.scenario import FaultConfig
from uvs.systems.features import ImageFeatures
from uvs.systems.frame_sampler import FRAME_LEAD_S
from uvs.systems.immutable import Immutable
from uvs.systems.phase import Phase


@dataclass(frozen=True)
class FaultWindow:
    """When one fault acts: [start, end) in simulated time (NaN until its phase begins)."""

    start: float = math.nan
    end: float = math.nan


@dataclass(frozen=True)
class _InjectorState(Immutable):
    windows: tuple[FaultWindow, ...] = ()
    frozen: tuple[ImageFeatures | None, ...] = ()


def fault_window(fault: FaultConfig, phase_start: float) -> FaultWindow:
    """The window of a fault whose phase began at ``phase_start``."""
    start = phase_start + fault.after_s
    end = math.inf if fault.duration_s is None else start + fault.duration_s
    return FaultWindow(start, end)


def apply_faults(features: ImageFeatures, faults: tuple[FaultConfig, ...], active: tuple[bool, ...],
                 rows: tuple[tuple[np.ndarray, np.ndarray], ...]) -> ImageFeatures:
    """The features with the active occlusions and outliers applied (a pure function).

    Args:
        rows: per fault, (plane mark indices, segment indices) it acts on.
    """
    points = np.array(features.points, dtype=float)
    point_valid = np.array(features.point_valid, dtype=bool)
    segments = np.array(features.segments, dtype=float)
    segment_valid = np.array(features.segment_valid, dtype=bool)
    for fault, on, (p, s) in zip(faults, active, rows):
        if not on:
            continue
        if fault.kind == "occlude":
            point_valid[p] = False
            points[p] = np.nan
            segment_valid[s] = False
            segments[s] = np.nan
        elif fault.kind == "outlier":
            points[p] += np.asarray(fault.offset_px)
            segments[s] += np.asarray(fault.offset_px)
    return ImageFeatures(points, point_valid, segments, segment_valid, features.segment_direction,
                         features.image_size)


class FaultInjector(LeafSystem):
    """Injects the scenario's camera faults into a feature stream (simulator side).

    .. pydrake_system::

        name: FaultInjector
        input_ports:
        - features
        - phase
        output_ports:
        - features

    Input ``features`` (ImageFeatures, from the station's camera stand-in or
    detector) and ``phase`` (the servo's phase, to time the faults); output
    ``features`` with the active faults applied: ``occlude`` marks them invalid,
    ``outlier`` shifts them, ``freeze_frames`` repeats the features of the fault's
    first tick. A fault starts ``after_s`` after the first tick of its phase and lasts
    ``duration_s``; the windows are kept in the state and read with
    :meth:`windows` (``push`` faults act on the arm and are the runner's).

    Args:
        faults: the scenario's faults (push faults are ignored here).
        mark_names: the target's names, plane marks then edges, in feature order.
        num_points: plane marks N.
        period_s: the control period (the windows open and close on its ticks).
    """

    def __init__(self, faults: tuple[FaultConfig, ...], mark_names: list[str], num_points: int, period_s: float,
                 model: ImageFeatures) -> None:
        super().__init__()
        self._faults = tuple(faults)
        index = {name: i for i, name in enumerate(mark_names)}
        self._rows = tuple(
            (np.array([index[n] for n in f.features if index[n] < num_points], dtype=int),
             np.array([index[n] - num_points for n in f.features if index[n] >= num_points], dtype=int))
            for f in self._faults
        )
        self._features = self.DeclareAbstractInputPort("features", AbstractValue.Make(model))
        self._phase = self.DeclareVectorInputPort("phase", 1)
        initial = _InjectorState(tuple(FaultWindow() for _ in self._faults), tuple(None for _ in self._faults))
        self._state = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "features", lambda: AbstractValue.Make(model), self._calc,
            {self.abstract_state_ticket(self._state), self._features.ticket(), self.time_ticket()},
        )

    @property
    def faults(self) -> tuple[FaultConfig, ...]:
        return self._faults

    def windows(self, context) -> tuple[FaultWindow, ...]:
        """Each fault's window (NaN start: its phase has not begun)."""
        return context.get_abstract_state(self._state).get_value().windows

    def _active(self, st: _InjectorState, t: float) -> tuple[bool, ...]:
        # The servo takes each tick's frame FRAME_LEAD_S before the tick: that frame is the tick's.
        t = t + FRAME_LEAD_S + 1e-9
        return tuple(w.start <= t < w.end for w in st.windows)

    def _update(self, context, state) -> None:
        st: _InjectorState = context.get_abstract_state(self._state).get_value()
        t = context.get_time()
        phase = Phase.read(self._phase.Eval(context)[0])
        windows = list(st.windows)
        for i, fault in enumerate(self._faults):
            if math.isnan(windows[i].start) and phase is not None and phase.name.lower() == fault.phase:
                windows[i] = fault_window(fault, t)
        new = replace(st, windows=tuple(windows))
        frozen = list(st.frozen)
        active = self._active(new, t)
        for i, fault in enumerate(self._faults):
            if fault.kind == "freeze_frames":
                if active[i] and frozen[i] is None:
                    frozen[i] = self._features.Eval(context)
                elif not active[i]:
                    frozen[i] = None
        state.get_mutable_abstract_state(self._state).set_value(replace(new, frozen=tuple(frozen)))

    def _calc(self, context, output) -> None:
        st: _InjectorState = context.get_abstract_state(self._state).get_value()
        active = self._active(st, context.get_time())
        features = self._features.Eval(context)
        for i, fault in enumerate(self._faults):
            if fault.kind == "freeze_frames" and active[i] and st.frozen[i] is not None:
                features = st.frozen[i]
        output.set_value(apply_faults(features, self._faults, active, self._rows))
