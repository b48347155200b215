"""Strict conversion of YAML mappings into (nested) config dataclasses.

Every error names the offending field by its dotted path, e.g.
``camera.focal_px: expected a list of 2 numbers, got 'wide'``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value is unknown, mistyped or out of range; the message names it."""


def _type_name(value: Any) -> str:
    return type(value).__name__


def _convert(value: Any, hint: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            return _convert(value, non_none[0], path)
        raise ConfigError(f"{path}: unsupported union type {hint}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: must be one of {', '.join(repr(a) for a in args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        return from_mapping(hint, value, path)
    if origin is tuple:
        if args and args[-1] is Ellipsis:
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{path}: expected a list, got {_type_name(value)} {value!r}")
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            kind = "numbers" if all(a is float for a in args) else "values"
            raise ConfigError(f"{path}: expected a list of {len(args)} {kind}, got {value!r}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {_type_name(value)} {value!r}")
        if math.isnan(value):
            # inf is allowed: some limits use it for "none" (ranges are each config's own check).
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {_type_name(value)} {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {_type_name(value)} {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {_type_name(value)} {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported field type {hint}")


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def from_mapping(cls: type[T], data: Any, path: str = "", base: T | None = None) -> T:
    """Builds dataclass ``cls`` from a mapping, refusing unknown keys and wrong types.

    Missing keys take the defaults: those of ``base`` when given, else the
    dataclass's. A nested dataclass starts from its field's default in the
    parent (e.g. ``servo.jacobian`` from the ServoConfig's JacobianEstimatorConfig,
    whose method is "model"), so setting one key keeps the others. Each dataclass checks
    its ranges in ``__post_init__``, raising ValueError "<field>: <what>, got <value>";
    the error is raised as a ConfigError with the field's dotted path.
    """
    where = path or cls.__name__
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {_type_name(data)} {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        prefix = f"{path}." if path else ""
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown key (known keys: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, value in data.items():
        where_name = f"{path}.{name}" if path else name
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and value is None:
            # 'camera:' with nothing under it would silently mean "the defaults".
            raise ConfigError(f"{where_name}: expected a mapping of {hint.__name__} keys, got null (leave the key out "
                              "for the defaults)")
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            inner = getattr(base, name) if base is not None else _field_default(fields[name])
            kwargs[name] = from_mapping(hint, value, where_name, inner if isinstance(inner, hint) else None)
        else:
            kwargs[name] = _convert(value, hint, where_name)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ValueError as err:
        # Configs validate themselves in __post_init__, naming the field ("width: ...");
        # say where in the file it is ("camera.width: ...").
        raise ConfigError(_located(str(err), path, fields)) from err


def _located(message: str, path: str, fields) -> str:
    head = message.split(":", 1)[0]
    if head.split(".")[0].split("[")[0] in fields:
        return f"{path}.{message}" if path else message
    return f"{path or 'config'}: {message}"


def to_mapping(obj: Any) -> Any:
    """Plain YAML/JSON-ready data (dicts, lists, numbers) from a config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_mapping(v) for v in obj]
    return obj


def require(condition: bool, path: str, message: str) -> None:
    """Raises ConfigError ``"<path>: <message>"`` unless ``condition``."""
    if not condition:
        raise ConfigError(f"{path}: {message}")


def writable_folder(folder, flag: str) -> None:
    """Creates ``folder`` if needed and checks that a file can be written there, before
    any work that would be lost: raises ConfigError naming ``flag`` (e.g. "--out") otherwise."""
    from pathlib import Path

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".uvs_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"{flag} {folder}: cannot write there ({err.strerror or err})") from None
