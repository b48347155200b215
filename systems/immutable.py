"""Immutable: value objects that their copies share (abstract state, port values)."""

from __future__ import annotations

import dataclasses
import functools
import re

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
    reaching the copies (fields declared to hold numbers and strings only, such as
    ``tuple[int, ...]``, are not walked: keep the declared types true); a subclass
    with its own ``__post_init__`` freezes its arrays itself (or calls
    :func:`freeze_arrays`). New values are made with :func:`replace`.
    """

    __slots__ = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __post_init__(self) -> None:
        freeze_arrays(self)


def replace(obj: object, /, **changes: object):
    """``dataclasses.replace`` that is fast for an :class:`Immutable` value.

    A value whose class keeps the default ``__post_init__`` (it validates nothing, it
    only freezes) is copied field by field and only the changed fields are frozen:
    the others are the original's, already read-only. The Supervisor's 40-field state
    is replaced ~4.5 times a control tick, and ``dataclasses.replace`` (which runs
    ``__init__`` and walks every field again) took 54 us where this takes 1.8 us.
    Any other dataclass (one with its own ``__post_init__``, with slots anywhere in its
    bases, or with ``init=False`` fields) goes through ``dataclasses.replace``. Unknown
    field names raise TypeError as there.
    """
    cls = type(obj)
    names = _fast_replace_fields(cls)
    if names is None:
        return dataclasses.replace(obj, **changes)
    unknown = changes.keys() - names
    if unknown:
        raise TypeError(f"{cls.__name__}.replace: no field {', '.join(sorted(unknown))}")
    new = object.__new__(cls)
    values = new.__dict__
    old = obj.__dict__
    values.update({name: old[name] for name in names})  # the fields only (no cached properties)
    values.update(changes)
    frozen = _fields_to_freeze(cls)
    for name, value in changes.items():
        if name in frozen:
            _freeze(value)
    return new


@functools.cache
def _fast_replace_fields(cls: type) -> frozenset[str] | None:
    """The init fields of an Immutable dataclass :func:`replace` may copy (None: it may not)."""
    if not (issubclass(cls, Immutable) and dataclasses.is_dataclass(cls)):
        return None
    if any(vars(base).get("__slots__", ()) for base in cls.__mro__ if base not in (Immutable, object)):
        return None  # a slot's field is not in __dict__
    if cls.__post_init__ is not Immutable.__post_init__:
        return None
    fields = dataclasses.fields(cls)
    if any(not f.init for f in fields):
        return None
    return frozenset(f.name for f in fields)


def freeze_arrays(obj: object) -> None:
    """Makes the numpy arrays among a dataclass's fields (and in tuples there) read-only.

    Fields whose declared type holds numbers, strings and tuples of them only (e.g.
    ``tuple[tuple[str, float], ...]``) are skipped: a state's growing histories are
    replaced at every update, and walking them cost ~5 % of a fast-mode run.
    """
    for name in _fields_to_freeze(type(obj)):
        _freeze(getattr(obj, name))


# Words a declared type may consist of and hold no array (nor a mutable container).
_SCALAR_TYPE_WORDS = frozenset({"tuple", "int", "float", "str", "bool", "None", "Phase"})


@functools.cache
def _fields_to_freeze(cls: type) -> tuple[str, ...]:
    """The fields of a dataclass whose declared type may hold a numpy array."""
    names = []
    for f in dataclasses.fields(cls):
        text = f.type if isinstance(f.type, str) else repr(f.type)
        words = set(re.findall(r"[A-Za-z_][A-Za-z_0-9.]*", text))
        bare_tuple = "tuple" in words and not re.search(r"tuple\[", text)  # items of any type
        if bare_tuple or not words or not words <= _SCALAR_TYPE_WORDS:
            names.append(f.name)
    return tuple(names)


def _freeze(value: object) -> None:
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, tuple):
        # The items are tested here, not by a call each: tuples of arrays grow with a state.
        for item in value:
            if isinstance(item, (np.ndarray, tuple)):
                _freeze(item)
