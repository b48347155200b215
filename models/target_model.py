"""The target's marks, read from its SDF file: what the renderer draws.

Ground truth for the simulator side (visibility checks, detector tests, metrics)
comes from here, so it can never drift from the file the renderer loads. The
servo side may use only :meth:`TargetModel.appearance` (mark names, kinds and
colours, i.e. what a detector must know to recognise a mark), never positions.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from uvs.models import resolve_model_file
from uvs.models.target_appearance import load_target_appearance
from uvs.systems.features import MarkAppearance


@dataclass(frozen=True)
class PlaneMark:
    """A flat disc on the target plane (z = 0 in T): a feature point for H."""

    name: str
    index: int
    p_TM: np.ndarray  # centre in the target frame T (m)
    radius_m: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class EdgeMark:
    """A straight bar of the edge rig: its axis is a 3-D line for H_inf."""

    name: str
    direction_index: int
    edge_index: int
    p_TA: np.ndarray  # one end of the axis in T (m)
    p_TB: np.ndarray  # the other end of the axis in T (m)
    radius_m: float
    rgba: tuple[float, float, float, float]

    @property
    def direction_T(self) -> np.ndarray:
        d = self.p_TB - self.p_TA
        return d / np.linalg.norm(d)


@dataclass(frozen=True)
class TargetModel:
    """All marks of a target, in the identity order used by ImageFeatures."""

    plane_marks: tuple[PlaneMark, ...]
    edge_marks: tuple[EdgeMark, ...]
    source: str

    @property
    def num_directions(self) -> int:
        return len({e.direction_index for e in self.edge_marks})

    def plane_points_T(self) -> np.ndarray:
        """(N, 3) centres of the plane marks in T."""
        return np.array([m.p_TM for m in self.plane_marks])

    def edge_endpoints_T(self) -> np.ndarray:
        """(M, 2, 3) axis end points of the edges in T."""
        return np.array([[e.p_TA, e.p_TB] for e in self.edge_marks])

    def segment_directions(self) -> np.ndarray:
        """(M,) direction index of each edge, in segment order."""
        return np.array([e.direction_index for e in self.edge_marks], dtype=int)

    def appearance(self) -> tuple[MarkAppearance, ...]:
        """The detector's view of the target: identities and colours only."""
        return load_target_appearance(self.source)


def _floats(text: str | None, count: int, where: str) -> np.ndarray:
    values = np.array([float(v) for v in (text or "").split()])
    if values.shape != (count,):
        raise ValueError(f"{where}: expected {count} numbers, got {text!r}")
    return values


def load_target_model(path: str | Path = "target.sdf") -> TargetModel:
    """Reads the plane marks (``dot_<i>``) and edge bars (``edge_<k>_<j>``) of a target SDF.

    Args:
        path: a file shipped in ``uvs.models`` (e.g. ``"target.sdf"``) or a path.

    Raises:
        ValueError: naming the visual that does not follow the naming/geometry rules.
    """
    path = resolve_model_file(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ValueError(f"{path}: not a target SDF (XML): {err}") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read it ({err.strerror or err})") from None
    planes: list[PlaneMark] = []
    edges: list[EdgeMark] = []
    for visual in root.iter("visual"):
        name = visual.get("name", "")
        if not (name.startswith("dot_") or name.startswith("edge_")):
            continue
        pose = _floats(visual.findtext("pose", "0 0 0 0 0 0"), 6, f"{path.name}:{name}.pose")
        R_TV = Rotation.from_euler("xyz", pose[3:]).as_matrix()
        p_TV = pose[:3]
        cylinder = visual.find("geometry/cylinder")
        if cylinder is None:
            raise ValueError(f"{path.name}:{name}: marks must be cylinders")
        radius = float(cylinder.findtext("radius"))
        length = float(cylinder.findtext("length"))
        rgba = tuple(_floats(visual.findtext("material/diffuse"), 4, f"{path.name}:{name}.diffuse"))
        parts = name.split("_")
        if parts[0] == "dot":
            planes.append(PlaneMark(name, int(parts[1]), p_TV.copy(), radius, rgba))
        else:
            half_axis = R_TV[:, 2] * length / 2
            edges.append(
                EdgeMark(name, int(parts[1]), int(parts[2]), p_TV - half_axis, p_TV + half_axis, radius, rgba)
            )
    planes.sort(key=lambda m: m.index)
    edges.sort(key=lambda e: (e.direction_index, e.edge_index))
    if [m.index for m in planes] != list(range(len(planes))):
        raise ValueError(f"{path.name}: plane marks must be numbered dot_0 .. dot_{len(planes) - 1}")
    return TargetModel(tuple(planes), tuple(edges), str(path))
