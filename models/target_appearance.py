"""What a detector may know of the target: each mark's identity and colour, read from its SDF.

The servo side reads only this (never :mod:`uvs.models.target_model`, which holds
the marks' positions): a detector must know what it looks for, not where it is.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from uvs.models import resolve_model_file
from uvs.systems.features import MarkAppearance


def load_target_appearance(path: str | Path = "target.sdf") -> tuple[MarkAppearance, ...]:
    """The marks of a target SDF as a detector sees them, in the ImageFeatures order.

    Plane marks are the visuals named ``dot_<i>`` (point i), edge bars those named
    ``edge_<direction>_<j>`` (segments ordered by direction, then j). Only names and
    diffuse colours are read.

    Args:
        path: a file shipped in ``uvs.models`` (e.g. ``"target.sdf"``) or a path.

    Raises:
        ValueError: naming the visual whose colour is not four numbers, or when the
            plane marks are not numbered 0..N-1.
    """
    path = resolve_model_file(path)
    points: list[tuple[int, tuple[float, ...]]] = []
    edges: list[tuple[int, int, tuple[float, ...]]] = []
    for visual in ET.parse(path).getroot().iter("visual"):
        name = visual.get("name", "")
        parts = name.split("_")
        if parts[0] not in ("dot", "edge"):
            continue
        text = visual.findtext("material/diffuse") or ""
        try:
            rgba = tuple(float(v) for v in text.split())
        except ValueError:
            rgba = ()
        if len(rgba) != 4 or not np.all(np.isfinite(rgba)):
            raise ValueError(f"{path.name}:{name}.diffuse: expected 4 numbers, got {text!r}")
        if parts[0] == "dot":
            points.append((int(parts[1]), rgba))
        else:
            edges.append((int(parts[1]), int(parts[2]), rgba))
    points.sort()
    edges.sort()
    if [i for i, _ in points] != list(range(len(points))):
        raise ValueError(f"{path.name}: plane marks must be numbered dot_0 .. dot_{len(points) - 1}")
    return tuple(MarkAppearance("point", i, -1, rgba) for i, rgba in points) + tuple(
        MarkAppearance("edge", j, direction, rgba) for j, (direction, _, rgba) in enumerate(edges)
    )
