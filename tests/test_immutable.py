"""Immutable: values a Context's copies share must not change in place."""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import pytest

from uvs.systems.features import ImageFeatures
from uvs.systems.immutable import Immutable, _fields_to_freeze
from uvs.systems.supervisor_state import SupervisorState


@dataclass(frozen=True)
class _Value(Immutable):
    a: np.ndarray | None = None
    pairs: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    history: tuple[tuple[str, float], ...] = ()
    count: int = 0
    nested: ImageFeatures | None = None
    anything: tuple = ()


def test_every_array_of_a_field_is_read_only_also_inside_tuples():
    v = _Value(a=np.zeros(3), pairs=((np.ones(2), np.ones(2)), (np.ones(1), np.zeros(4))))
    with pytest.raises(ValueError):
        v.a[0] = 1.0
    for pair in v.pairs:
        for arr in pair:
            with pytest.raises(ValueError):
                arr[0] = 2.0
    # A replaced value freezes the arrays it is given.
    w = replace(v, a=np.arange(4.0), pairs=v.pairs + ((np.ones(3), np.ones(3)),))
    with pytest.raises(ValueError):
        w.a[1] = 0.0
    with pytest.raises(ValueError):
        w.pairs[-1][1][0] = 0.0


def test_copies_are_the_value_itself():
    v = _Value(a=np.zeros(2))
    assert copy.copy(v) is v and copy.deepcopy(v) is v


def test_only_fields_whose_type_holds_numbers_and_strings_are_skipped():
    names = _fields_to_freeze(_Value)
    assert names == ("a", "pairs", "nested", "anything")
    kept = set(_fields_to_freeze(SupervisorState))
    for name in ("q_start", "rotations", "settle_window", "refine_samples", "last_seen", "frame", "frame_q",
                 "hand_eye_term", "y_start", "motion"):
        assert name in kept
    for name in ("history", "events", "invalid_steps", "edge_invalid_steps", "calibration_angles_deg",
                 "calibration_axes_used", "probe_amplitudes", "phase"):
        assert name not in kept


def arrays_in_skipped_fields(value) -> list[str]:
    """The fields :func:`freeze_arrays` skips that hold a numpy array anyway (none may)."""
    import dataclasses

    def holds_array(v) -> bool:
        return isinstance(v, np.ndarray) or (isinstance(v, tuple) and any(holds_array(i) for i in v))

    kept = set(_fields_to_freeze(type(value)))
    return [f.name for f in dataclasses.fields(value) if f.name not in kept and holds_array(getattr(value, f.name))]


def test_the_finder_of_arrays_in_skipped_fields_finds_them():
    assert arrays_in_skipped_fields(_Value(history=(("a", 1.0),))) == []
    assert arrays_in_skipped_fields(_Value(history=(("a", np.zeros(1)),))) == ["history"]
