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
