"""Abstract input ports that check the Python type of what they are given.

Drake checks the C++ type of an abstract value, but every Python object is the same
C++ type to it (``pydrake::Object``): a dict fixed on a port that expects
ImageFeatures would only fail deep inside a calculation. A port declared here
refuses it when read, naming the system, the port and the expected type.
"""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem


class TypedInputPort:
    """An abstract input port whose :meth:`Eval` checks ``isinstance(value, type(model))``.

    Everything else (``ticket``, ``HasValue``, ``get_name``, ...) is the port's own.
    """

    def __init__(self, system: LeafSystem, name: str, model: object) -> None:
        self.port = system.DeclareAbstractInputPort(name, AbstractValue.Make(model))
        self._system = system
        self._type = type(model)

    def Eval(self, context):  # noqa: N802 (Drake's name)
        value = self.port.Eval(context)
        if not isinstance(value, self._type):
            who = self._system.get_name() or type(self._system).__name__
            raise TypeError(
                f"{who}: input port '{self.port.get_name()}' expects a {self._type.__module__}.{self._type.__name__}, "
                f"got a {type(value).__module__}.{type(value).__name__}"
            )
        return value

    def __getattr__(self, name: str):
        return getattr(self.port, name)
