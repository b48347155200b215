"""Immutable: values a Context's copies share must not change in place."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from uvs.systems.features import ImageFeatures
from uvs.systems.immutable import Immutable, _fast_replace_fields, _fields_to_freeze, replace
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
    def holds_array(v) -> bool:
        return isinstance(v, np.ndarray) or (isinstance(v, tuple) and any(holds_array(i) for i in v))

    kept = set(_fields_to_freeze(type(value)))
    return [f.name for f in dataclasses.fields(value) if f.name not in kept and holds_array(getattr(value, f.name))]


def test_the_finder_of_arrays_in_skipped_fields_finds_them():
    assert arrays_in_skipped_fields(_Value(history=(("a", 1.0),))) == []
    assert arrays_in_skipped_fields(_Value(history=(("a", np.zeros(1)),))) == ["history"]


@dataclass(frozen=True)
class _Checked(Immutable):
    """A value with its own __post_init__ (validation): replace must run it."""

    a: np.ndarray
    n: int = 0

    def __post_init__(self) -> None:
        if self.n < 0:
            raise ValueError("n: must be >= 0")
        object.__setattr__(self, "a", np.array(self.a, dtype=float))
        self.a.setflags(write=False)


def test_replace_equals_the_dataclasses_one_and_shares_what_it_did_not_change():
    v = _Value(a=np.zeros(3), pairs=((np.ones(2), np.ones(2)),), history=(("x", 1.0),), count=2)
    changes = dict(count=3, pairs=v.pairs + ((np.arange(2.0), np.arange(3.0)),), history=v.history + (("y", 2.0),))
    fast, slow = replace(v, **changes), dataclasses.replace(v, **changes)
    assert type(fast) is _Value and fast is not v
    for f in dataclasses.fields(_Value):
        a, b = getattr(fast, f.name), getattr(slow, f.name)
        assert repr(a) == repr(b), f.name
    assert fast.a is v.a and fast.pairs is changes["pairs"]
    assert v.count == 2 and len(v.pairs) == 1  # the original is untouched
    with pytest.raises(ValueError):
        fast.pairs[-1][1][0] = 1.0  # what it was given is frozen
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.count = 4


def test_replace_rejects_unknown_fields_and_runs_a_values_own_checks():
    v = _Value()
    with pytest.raises(TypeError, match="nope"):
        replace(v, nope=1)
    c = _Checked(a=[1.0, 2.0])
    with pytest.raises(ValueError, match="n: must be"):
        replace(c, n=-1)
    d = replace(c, a=[3, 4])
    assert d.a.dtype == float and not d.a.flags.writeable  # its __post_init__ converted and froze it
    s = SupervisorState()
    assert replace(s, frame_time=2.0).frame_time == 2.0 and s.frame_time != 2.0


def test_replace_copies_only_the_classes_it_may():
    """The fast copy is taken where it is exact (a default __post_init__, no slots), and only then."""
    import functools

    assert _fast_replace_fields(_Value) is not None and _fast_replace_fields(SupervisorState) is not None
    assert _fast_replace_fields(_Checked) is None  # its own checks must run

    @dataclass(frozen=True, slots=True)
    class Slotted:
        x: int = 0

    @dataclass(frozen=True)
    class FromSlotted(Immutable, Slotted):
        y: int = 0

    assert _fast_replace_fields(FromSlotted) is None  # x lives in a slot, not in __dict__
    b = replace(FromSlotted(x=3, y=4), y=7)
    assert (b.x, b.y) == (3, 7)

    @dataclass(frozen=True)
    class Cached(Immutable):
        a: np.ndarray

        @functools.cached_property
        def total(self) -> float:
            return float(self.a.sum())

    c = Cached(a=np.ones(2))
    assert c.total == 2.0
    assert replace(c, a=np.zeros(3)).total == 0.0  # a cached value is not carried over
