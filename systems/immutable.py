"""Immutable: value objects that their copies share (abstract state, port values)."""

from __future__ import annotations

import dataclasses

import numpy as np


class Immutable:
    """Mixin for the frozen dataclasses kept in a Drake Context or sent through ports.

    Drake copies an abstract Python value with ``copy.deepcopy`` every time it copies
    a State (before every discrete or unrestricted update of every system), which
    for a growing state (the camera model's samples, the Supervisor's history) cost
    more than the update itself. A frozen dataclass whose arrays are read-only cannot
    change after it is built, so a copy may be the object itself: ``copy.copy`` and
    ``copy.deepcopy`` return ``self``.

    The default ``__post_init__`` makes every numpy array among the fields (also
    inside tuples) read-only, so that a change in place fails loudly instead of
    reaching the copies; a subclass with its own ``__post_init__`` freezes its
    arrays itself (or calls :func:`freeze_arrays`). New values are made with
    ``dataclasses.replace``.
    """

    __slots__ = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __post_init__(self) -> None:
        freeze_arrays(self)


def freeze_arrays(obj: object) -> None:
    """Makes the numpy arrays among a dataclass's fields (and in tuples there) read-only."""
    for f in dataclasses.fields(obj):
        _freeze(getattr(obj, f.name))


def _freeze(value: object) -> None:
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, tuple):
        for item in value:
            _freeze(item)
