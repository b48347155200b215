"""Model files (URDF/SDF) and built-in scenarios shipped as package data."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def model_path(name: str) -> Path:
    """Absolute path of a file shipped in ``uvs.models`` (e.g. ``"ur10e.urdf"``).

    Raises:
        FileNotFoundError: naming the file when it is not shipped.
    """
    path = Path(str(resources.files(__name__).joinpath(name)))
    if not path.is_file():
        raise FileNotFoundError(f"uvs.models has no file {name!r} (looked at {path})")
    return path


def resolve_model_file(name_or_path: str | Path) -> Path:
    """A path to a model file: an existing path as it is, else a file shipped in ``uvs.models``.

    Raises:
        FileNotFoundError: naming the file when it is neither.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    try:
        return model_path(str(name_or_path))
    except FileNotFoundError:
        raise FileNotFoundError(f"no such model file {str(name_or_path)!r} (not a path, not shipped in uvs.models)") from None
