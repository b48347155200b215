"""The study a sweep runs: methods x scenarios, listed or drawn at random.

A SPEC (YAML) reads like the study's description::

    name: domain                 # optional (default: the file's stem)
    methods: [ibuvs, ibuvs-c, ibuvs-r]   # and the calibrated baselines pbvs, 2.5d
    base: case1                  # a built-in scenario or a file: what is not varied
    samples: 300                 # random draws ...
    seed: 7                      # ... from this seed (the same seed, the same study)
    admissible_only: true        # redraw a start whose start or taught view misses a mark
    vary:
      start_rotation:            # the start tool orientation, relative to the taught one
        axis: optical            # optical (the camera's z axis) | tool_z | random | [x, y, z]
        angle_deg: {uniform: [-170, 170]}
        tilt_deg: {uniform: [0, 25]}   # then tilted about a random axis across it
      start_translation:
        length_m: {uniform: [0, 0.3]}
        direction: random        # random | [x, y, z] (in the taught tool frame)
      camera:
        focal_px: {uniform: [240, 340]}
        aspect: {uniform: [0.97, 1.03]}      # fy / fx
        principal_offset_px: {uniform: [-15, 15]}   # cx, cy from the image centre, each drawn
      hand_eye:                  # added to the base's camera mount, each component drawn
        offset_m: {uniform: [-0.03, 0.03]}
        rotation_deg: {uniform: [-10, 10]}
      feature_noise_px: [0.0, 0.5]   # a list is a grid: every draw at each value
      faults:                    # injected into every draw (a scenario's ``faults``), numbers drawn
        - kind: outlier          # occlude | outlier | freeze_frames | push
          features: {choose: 1, from: [dot_0, dot_1, dot_2, dot_3, dot_4, dot_5, dot_6, dot_7]}
          offset_px: {uniform: [10, 50]}     # the size; the direction is drawn (uniform)
          phase: track
          after_s: {uniform: [0.5, 3.0]}
          duration_s: 2.0        # omit: to the end
        - kind: push
          joint_offsets_deg: {uniform: [2, 4]}   # the push's size (norm over the joints), direction drawn
          phase: track
          after_s: 2.0

A value is a number (fixed), a list (a grid: the study runs every draw at every
combination of the grids, so methods and noise levels are compared on the same
starts), ``{uniform: [lo, hi]}``, ``{normal: [mean, sd]}`` or ``{choice: [a, b, ...]}``.
Instead of ``base``/``samples``/``vary``, ``scenarios: [a.yaml, starts/*.yaml]`` lists
scenario files (relative to the SPEC's folder; globs allowed).

Every error names the field (``vary.camera.focal_px: ...``).
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.scenario import Scenario, load_scenario, read_yaml_mapping, scenario_from_mapping
from uvs.diagrams.baselines import BASELINE_METHODS
from uvs.systems.supervision import METHODS

#: What a study may compare: the servo's methods and the calibrated baselines.
STUDY_METHODS = tuple(METHODS) + BASELINE_METHODS

#: The ``vary:`` keys: section -> its keys (None: a leaf value).
VARY_KEYS: dict[str, tuple[str, ...] | None] = {
    "start_rotation": ("axis", "angle_deg", "tilt_deg"),
    "start_translation": ("length_m", "direction"),
    "camera": ("focal_px", "aspect", "principal_offset_px"),
    "hand_eye": ("offset_m", "rotation_deg"),
    "feature_noise_px": None,
    "faults": None,
}
#: The keys of one fault template in ``vary.faults``.
FAULT_TEMPLATE_KEYS = ("kind", "features", "phase", "after_s", "duration_s", "offset_px", "joint_offsets_deg")
_AXES = ("optical", "tool_z", "random")
_TOP_KEYS = ("name", "methods", "base", "samples", "seed", "admissible_only", "vary", "scenarios", "max_redraws")


@dataclass(frozen=True)
class Distribution:
    """A value of ``vary:``: fixed, uniform, normal, a choice or a grid."""

    kind: str  # "fixed" | "uniform" | "normal" | "choice" | "grid"
    values: tuple[float, ...]
    path: str = ""

    def draw(self, rng: np.random.Generator, grid_value: float | None = None) -> float:
        """One value (a grid's comes from the grid combination, not the generator)."""
        if self.kind == "grid":
            if grid_value is None:
                raise ValueError(f"{self.path}: a grid value is chosen by the combination, not drawn")
            return float(grid_value)
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            return float(rng.uniform(self.values[0], self.values[1]))
        if self.kind == "normal":
            return float(rng.normal(self.values[0], self.values[1]))
        return float(self.values[int(rng.integers(len(self.values)))])

    def describe(self) -> str:
        if self.kind == "fixed":
            return f"{self.values[0]:g}"
        if self.kind == "grid":
            return "grid " + ", ".join(f"{v:g}" for v in self.values)
        if self.kind == "choice":
            return "one of " + ", ".join(f"{v:g}" for v in self.values)
        a, b = self.values
        return f"U[{a:g}, {b:g}]" if self.kind == "uniform" else f"N({a:g}, {b:g}^2)"


def parse_distribution(value: Any, path: str) -> Distribution:
    """A ``vary:`` value, checked; errors name ``path``."""

    def number(v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where}: expected a finite number, got {v!r}")
        return float(v)

    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return Distribution("fixed", (number(value, path),), path)
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{path}: a grid needs at least one value, got []")
        return Distribution("grid", tuple(number(v, f"{path}[{i}]") for i, v in enumerate(value)), path)
    if isinstance(value, dict) and len(value) == 1:
        (kind, args), = value.items()
        if kind in ("uniform", "normal"):
            if not isinstance(args, list) or len(args) != 2:
                raise ConfigError(f"{path}.{kind}: expected [{'lo, hi' if kind == 'uniform' else 'mean, sd'}], got {args!r}")
            a, b = (number(v, f"{path}.{kind}[{i}]") for i, v in enumerate(args))
            if kind == "uniform" and not a <= b:
                raise ConfigError(f"{path}.uniform: lo must not exceed hi, got [{a:g}, {b:g}]")
            if kind == "normal" and not b >= 0:
                raise ConfigError(f"{path}.normal: sd must be >= 0, got {b:g}")
            return Distribution(kind, (a, b), path)
        if kind == "choice":
            if not isinstance(args, list) or not args:
                raise ConfigError(f"{path}.choice: expected a non-empty list, got {args!r}")
            return Distribution("choice", tuple(number(v, f"{path}.choice[{i}]") for i, v in enumerate(args)), path)
        raise ConfigError(f"{path}: unknown distribution {kind!r} (use uniform, normal or choice)")
    raise ConfigError(
        f"{path}: expected a number, a list (grid), {{uniform: [lo, hi]}}, {{normal: [mean, sd]}} or "
        f"{{choice: [...]}}, got {value!r}"
    )


def _direction(value: Any, path: str, named: tuple[str, ...]) -> str | tuple[float, float, float]:
    if isinstance(value, str):
        if value not in named:
            raise ConfigError(f"{path}: must be one of {', '.join(named)} or [x, y, z], got {value!r}")
        return value
    if (
        isinstance(value, list) and len(value) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        and np.linalg.norm(value) > 0
    ):
        return tuple(float(v) for v in value)
    raise ConfigError(f"{path}: must be one of {', '.join(named)} or a non-zero [x, y, z], got {value!r}")


@dataclass(frozen=True)
class FaultTemplate:
    """One fault of ``vary.faults``: a scenario fault whose numbers are drawn.

    ``features`` are fixed, or (``choose`` > 0) that many are drawn from them for
    each draw. ``offset_px`` (outlier) is the offset's size, in a drawn direction;
    ``joint_offsets_deg`` (push) the push's size (the norm of the joint offsets),
    in a drawn direction over the joints. None: the fault's default (``duration_s``:
    to the end).
    """

    kind: str
    phase: str = "track"
    features: tuple[str, ...] = ()
    choose: int = 0
    after_s: Distribution | None = None
    duration_s: Distribution | None = None
    offset_px: Distribution | None = None
    joint_offsets_deg: Distribution | None = None

    def distributions(self, prefix: str) -> dict[str, Distribution]:
        named = {"after_s": self.after_s, "duration_s": self.duration_s, "offset_px": self.offset_px,
                 "joint_offsets_deg": self.joint_offsets_deg}
        return {f"{prefix}_{k}": d for k, d in named.items() if d is not None}


def parse_fault_template(data: Any, path: str) -> FaultTemplate:
    """A ``vary.faults[i]`` entry, checked like a scenario fault; errors name ``path``."""
    from uvs.diagrams.scenario import FaultConfig

    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with kind, features, phase, ..., got {data!r}")
    for key in data:
        if key not in FAULT_TEMPLATE_KEYS:
            raise ConfigError(f"{path}.{key}: unknown key (known: {', '.join(FAULT_TEMPLATE_KEYS)})")
    if "kind" not in data:
        raise ConfigError(f"{path}.kind: missing (occlude, outlier, freeze_frames or push)")
    features, choose = data.get("features", []), 0
    if isinstance(features, dict):
        if set(features) != {"choose", "from"}:
            raise ConfigError(f"{path}.features: expected a list of names or {{choose: k, from: [names]}}, got {features!r}")
        choose, features = features["choose"], features["from"]
        if not isinstance(features, list) or not all(isinstance(n, str) for n in features):
            raise ConfigError(f"{path}.features.from: expected a list of mark names, got {features!r}")
        if isinstance(choose, bool) or not isinstance(choose, int) or not 1 <= choose <= len(features):
            raise ConfigError(f"{path}.features.choose: expected a whole number from 1 to {len(features)}, got {choose!r}")
    elif not isinstance(features, list) or not all(isinstance(n, str) for n in features):
        raise ConfigError(f"{path}.features: expected a list of mark names or {{choose: k, from: [names]}}, got {features!r}")
    drawn = {k: parse_distribution(data[k], f"{path}.{k}")
             for k in ("after_s", "duration_s", "offset_px", "joint_offsets_deg") if k in data}
    for key, d in drawn.items():
        if d.kind == "normal":
            continue  # a drawn after_s below 0 is 0, a duration_s below 1 ms is 1 ms
        lo = min(d.values)
        if lo < 0 or (key == "duration_s" and lo <= 0):
            raise ConfigError(f"{path}.{key}: must be {'positive' if key == 'duration_s' else '>= 0'}, got {d.describe()}")
    kind = data["kind"]
    try:  # the scenario's own rules, on a representative fault
        FaultConfig(
            kind=kind, features=tuple(features[: choose or len(features)]), phase=data.get("phase", "track"),
            after_s=drawn["after_s"].values[0] if "after_s" in drawn else 0.0,
            duration_s=abs(drawn["duration_s"].values[0]) or None if "duration_s" in drawn else None,
            offset_px=(1.0, 0.0) if kind == "outlier" else (0.0, 0.0),
            joint_offsets_deg=(1.0,) if kind == "push" else (),
        )
    except ConfigError as err:
        raise ConfigError(f"{path}.{err}") from None
    if kind == "outlier" and "offset_px" not in drawn:
        raise ConfigError(f"{path}.offset_px: an outlier needs its size (px)")
    if kind == "push" and "joint_offsets_deg" not in drawn:
        raise ConfigError(f"{path}.joint_offsets_deg: a push needs its size (deg)")
    return FaultTemplate(kind=kind, phase=data.get("phase", "track"), features=tuple(features), choose=choose, **drawn)


@dataclass(frozen=True)
class Vary:
    """The parsed ``vary:`` section (None: that parameter is the base's)."""

    rotation_axis: str | tuple[float, float, float] = "optical"
    rotation_angle_deg: Distribution | None = None
    rotation_tilt_deg: Distribution | None = None
    translation_length_m: Distribution | None = None
    translation_direction: str | tuple[float, float, float] = "random"
    focal_px: Distribution | None = None
    aspect: Distribution | None = None
    principal_offset_px: Distribution | None = None
    hand_eye_offset_m: Distribution | None = None
    hand_eye_rotation_deg: Distribution | None = None
    feature_noise_px: Distribution | None = None
    faults: tuple[FaultTemplate, ...] = ()

    def distributions(self) -> dict[str, Distribution]:
        """{parameter name: distribution} of what is varied (the CSV's column names)."""
        names = {
            "rotation_angle_deg": self.rotation_angle_deg, "rotation_tilt_deg": self.rotation_tilt_deg,
            "translation_length_m": self.translation_length_m, "focal_px": self.focal_px, "aspect": self.aspect,
            "principal_offset_px": self.principal_offset_px, "hand_eye_offset_m": self.hand_eye_offset_m,
            "hand_eye_rotation_deg": self.hand_eye_rotation_deg, "feature_noise_px": self.feature_noise_px,
        }
        for i, template in enumerate(self.faults):
            names.update(template.distributions(f"fault{i}"))
        return {k: v for k, v in names.items() if v is not None}

    def grids(self) -> dict[str, Distribution]:
        return {k: d for k, d in self.distributions().items() if d.kind == "grid"}


def parse_vary(data: Any, path: str = "vary") -> Vary:
    if data is None:
        return Vary()
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping, got {data!r}")
    out: dict[str, Any] = {}
    for section, value in data.items():
        where = f"{path}.{section}"
        if section not in VARY_KEYS:
            raise ConfigError(f"{where}: unknown key (known: {', '.join(VARY_KEYS)})")
        keys = VARY_KEYS[section]
        if section == "faults":
            if not isinstance(value, list):
                raise ConfigError(f"{where}: expected a list of faults, got {value!r}")
            out["faults"] = tuple(parse_fault_template(v, f"{where}[{i}]") for i, v in enumerate(value))
            continue
        if keys is None:
            out["feature_noise_px"] = parse_distribution(value, where)
            continue
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of {', '.join(keys)}, got {value!r}")
        for key, v in value.items():
            if key not in keys:
                raise ConfigError(f"{where}.{key}: unknown key (known: {', '.join(keys)})")
            at = f"{where}.{key}"
            if section == "start_rotation":
                if key == "axis":
                    out["rotation_axis"] = _direction(v, at, _AXES)
                else:
                    out[f"rotation_{key}"] = parse_distribution(v, at)
            elif section == "start_translation":
                if key == "direction":
                    out["translation_direction"] = _direction(v, at, ("random",))
                else:
                    out["translation_length_m"] = parse_distribution(v, at)
            elif section == "camera":
                out[key] = parse_distribution(v, at)
            else:
                out[f"hand_eye_{key}"] = parse_distribution(v, at)
    for name in ("focal_px", "aspect"):
        d = out.get(name)
        if d is not None and min(d.values) <= 0 and d.kind != "normal":
            raise ConfigError(f"{path}.camera.{name}: must be positive, got {d.describe()}")
    noise = out.get("feature_noise_px")
    if noise is not None and noise.kind != "normal" and min(noise.values) < 0:
        raise ConfigError(f"{path}.feature_noise_px: must be >= 0, got {noise.describe()}")
    return Vary(**out)


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep study (see the module's docstring for the YAML)."""

    name: str
    methods: tuple[str, ...]
    base: str | None = None
    samples: int = 0
    seed: int = 0
    admissible_only: bool = True
    vary: Vary = field(default_factory=Vary)
    scenarios: tuple[str, ...] = ()
    max_redraws: int = 100
    folder: str = "."

    def fingerprint(self) -> str:
        """A hash of what the study is (a resumed sweep must be the same study)."""
        text = json.dumps(
            [self.methods, self.base, self.samples, self.seed, self.admissible_only, repr(self.vary),
             self.scenarios, self.max_redraws], default=str,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def spec_from_mapping(data: Any, name: str = "sweep", folder: Path | str = ".") -> SweepSpec:
    """A SweepSpec from plain data (as loaded from YAML); errors name the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"sweep spec: expected a mapping, got {type(data).__name__} {data!r}")
    for key in data:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{key}: unknown key (known: {', '.join(_TOP_KEYS)})")
    methods = data.get("methods", list(METHODS))
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise ConfigError(f"methods: expected a non-empty list of {', '.join(STUDY_METHODS)}, got {methods!r}")
    for i, m in enumerate(methods):
        if m not in STUDY_METHODS:
            raise ConfigError(f"methods[{i}]: must be one of {', '.join(STUDY_METHODS)}, got {m!r}")
    if len(set(methods)) != len(methods):
        raise ConfigError(f"methods: each method once, got {methods!r}")
    spec_name = data.get("name", name)
    if not isinstance(spec_name, str) or not spec_name or any(c in spec_name for c in "/\\ "):
        raise ConfigError(f"name: expected a word without spaces or slashes, got {spec_name!r}")

    def integer(key: str, default: int, low: int, high: int) -> int:
        v = data.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
            raise ConfigError(f"{key}: expected an integer in [{low}, {high}], got {v!r}")
        return v

    admissible_only = data.get("admissible_only", True)
    if not isinstance(admissible_only, bool):
        raise ConfigError(f"admissible_only: expected true or false, got {admissible_only!r}")
    common = dict(
        name=spec_name, methods=tuple(methods), admissible_only=admissible_only,
        max_redraws=integer("max_redraws", 100, 1, 10_000), folder=str(folder),
    )
    if "scenarios" in data:
        for key in ("base", "samples", "vary", "seed"):
            if key in data:
                raise ConfigError(f"{key}: not with 'scenarios' (a list runs as given; 'base' + 'samples' + 'vary' draws)")
        listed = data["scenarios"]
        if not isinstance(listed, list) or not listed or not all(isinstance(s, str) for s in listed):
            raise ConfigError(f"scenarios: expected a non-empty list of scenario files or names, got {listed!r}")
        files: list[str] = []
        for i, entry in enumerate(listed):
            files.extend(_expand(entry, Path(folder), f"scenarios[{i}]"))
        return SweepSpec(scenarios=tuple(files), **common)
    if "base" not in data:
        raise ConfigError("base: required (a scenario name or file to draw from), or give 'scenarios'")
    base = data["base"]
    if not isinstance(base, str):
        raise ConfigError(f"base: expected a scenario name or file, got {base!r}")
    base = _expand(base, Path(folder), "base")[0]
    return SweepSpec(
        base=base, samples=integer("samples", 1, 1, 1_000_000), seed=integer("seed", 0, 0, 2**32 - 1),
        vary=parse_vary(data.get("vary")), **common,
    )


def _expand(entry: str, folder: Path, path: str) -> list[str]:
    """Scenario names or files (relative to the SPEC's folder; globs expanded, sorted)."""
    from uvs.diagrams.scenario import BUILT_IN_SCENARIOS

    if entry in BUILT_IN_SCENARIOS:
        return [entry]
    candidate = Path(entry) if Path(entry).is_absolute() else folder / entry
    if any(c in entry for c in "*?["):
        found = sorted(glob.glob(str(candidate)))
        if not found:
            raise ConfigError(f"{path}: {entry!r} matches no file (in {folder})")
        return found
    if not candidate.is_file():
        raise ConfigError(f"{path}: {entry!r} is neither a built-in scenario nor a file (in {folder})")
    return [str(candidate)]


def load_spec(path: str | Path) -> SweepSpec:
    """Reads and validates a SPEC file."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, expected a sweep SPEC (YAML) file")
    if not path.is_file():
        raise FileNotFoundError(f"sweep spec {str(path)!r}: no such file")
    data = read_yaml_mapping(path, "sweep keys")
    return spec_from_mapping(data, name=path.stem, folder=path.parent)


# --------------------------------------------------------------------------
# Drawing the study's scenarios


@dataclass(frozen=True)
class SweepCase:
    """One scenario of the study (each method runs it once)."""

    name: str
    scenario: dict  # the scenario's mapping (plain data: it travels to the workers)
    params: dict  # what was drawn, by the ``vary`` names, plus the redraws it took
    refused: str | None = None  # why it cannot run (a view misses a mark), or None


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_unit(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """A direction drawn uniformly in n dimensions."""
    v = rng.normal(size=n)
    return _unit(v) if np.linalg.norm(v) > 1e-9 else np.eye(n)[-1]


def _across(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to ``axis``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(axis, helper))
    e2 = np.cross(axis, e1)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    return np.cos(phi) * e1 + np.sin(phi) * e2


def draw_scenario(base: Scenario, vary: Vary, rng: np.random.Generator, grid: dict[str, float]) -> tuple[dict, dict]:
    """One draw: (the scenario's mapping, the drawn parameters)."""
    data = base.to_mapping()
    params: dict[str, float] = {}

    def get(name: str, d: Distribution | None) -> float | None:
        if d is None:
            return None
        value = d.draw(rng, grid.get(name))
        params[name] = value
        return value

    cam = data["camera"]
    f = get("focal_px", vary.focal_px)
    aspect = get("aspect", vary.aspect)
    if f is not None or aspect is not None:
        fx = f if f is not None else cam["focal_px"][0]
        fy = fx * aspect if aspect is not None else (cam["focal_px"][1] if f is None else fx)
        cam["focal_px"] = [round(fx, 3), round(fy, 3)]
    if vary.principal_offset_px is not None:
        ox = vary.principal_offset_px.draw(rng, grid.get("principal_offset_px"))
        oy = vary.principal_offset_px.draw(rng, grid.get("principal_offset_px"))
        params["principal_offset_x_px"], params["principal_offset_y_px"] = ox, oy
        cam["principal_px"] = [round(cam["width"] / 2 + ox, 3), round(cam["height"] / 2 + oy, 3)]
    he = data["hand_eye"]
    if vary.hand_eye_offset_m is not None:
        d = [vary.hand_eye_offset_m.draw(rng, grid.get("hand_eye_offset_m")) for _ in range(3)]
        he["xyz_m"] = [round(a + b, 5) for a, b in zip(he["xyz_m"], d)]
        params.update({f"hand_eye_offset_{a}_m": v for a, v in zip("xyz", d)})
    if vary.hand_eye_rotation_deg is not None:
        d = [vary.hand_eye_rotation_deg.draw(rng, grid.get("hand_eye_rotation_deg")) for _ in range(3)]
        he["rpy_deg"] = [round(a + b, 4) for a, b in zip(he["rpy_deg"], d)]
        params.update({f"hand_eye_rotation_{a}_deg": v for a, v in zip("rpy", d)})
    offset = data["initial_offset"]
    angle = get("rotation_angle_deg", vary.rotation_angle_deg)
    tilt = get("rotation_tilt_deg", vary.rotation_tilt_deg)
    if angle is not None or tilt is not None:
        if vary.rotation_axis == "optical":
            mounted = scenario_from_mapping(data, name=base.name)  # the drawn mount
            axis = mounted.X_FC().rotation().matrix()[:, 2]
        elif vary.rotation_axis == "tool_z":
            axis = np.array([0.0, 0.0, 1.0])
        elif vary.rotation_axis == "random":
            axis = _random_unit(rng)
        else:
            axis = _unit(np.asarray(vary.rotation_axis, dtype=float))
        R = Rotation.from_rotvec(np.radians(angle or 0.0) * axis)
        if tilt:
            R = R * Rotation.from_rotvec(np.radians(tilt) * _across(axis, rng))
        offset["rotvec_deg"] = [round(float(v), 4) for v in np.degrees(R.as_rotvec())]
    length = get("translation_length_m", vary.translation_length_m)
    if length is not None:
        direction = (_random_unit(rng) if vary.translation_direction == "random"
                     else _unit(np.asarray(vary.translation_direction, dtype=float)))
        offset["xyz_mm"] = [round(float(v), 3) for v in 1000.0 * length * direction]
    noise = get("feature_noise_px", vary.feature_noise_px)
    if noise is not None:
        data["feature_noise_px"] = float(noise)
    if vary.faults:
        data["faults"] = list(data.get("faults") or []) + [
            _draw_fault(t, f"fault{i}", base, rng, get, params) for i, t in enumerate(vary.faults)
        ]
    return data, params


def _draw_fault(template: FaultTemplate, prefix: str, base: Scenario, rng: np.random.Generator, get,
                params: dict) -> dict:
    """One drawn fault of the scenario's ``faults`` (its drawn numbers go into ``params``)."""
    fault: dict[str, Any] = {"kind": template.kind, "phase": template.phase}
    features = list(template.features)
    if template.choose:
        features = sorted(rng.choice(features, size=template.choose, replace=False).tolist())
        params[f"{prefix}_features"] = " ".join(features)
    if features:
        fault["features"] = features
    after = get(f"{prefix}_after_s", template.after_s)
    if after is not None:
        fault["after_s"] = round(max(after, 0.0), 4)
    duration = get(f"{prefix}_duration_s", template.duration_s)
    if duration is not None:
        fault["duration_s"] = round(max(duration, 1e-3), 4)
    size = get(f"{prefix}_offset_px", template.offset_px)
    if size is not None:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        fault["offset_px"] = [round(size * math.cos(angle), 3), round(size * math.sin(angle), 3)]
    size = get(f"{prefix}_joint_offsets_deg", template.joint_offsets_deg)
    if size is not None:
        n = base.robot.kinematics().num_joints
        fault["joint_offsets_deg"] = [round(float(v), 4) for v in size * _random_unit(rng, n)]
    return fault


def study_cases(spec: SweepSpec) -> tuple[list[SweepCase], int]:
    """The study's scenarios, in order, and the number of redraws it took.

    Drawn mode: draw ``samples`` starts from ``seed`` (the same spec, the same
    study); each is run at every combination of the grids. With
    ``admissible_only`` a draw whose start or taught view misses a mark is drawn
    again (at most ``max_redraws`` times in a row, then the study is refused);
    otherwise it is a case with the reason in ``refused``. Listed mode: each file
    as it is (``refused`` when its views miss a mark).
    """
    from uvs.diagrams.views import check_views

    cases: list[SweepCase] = []
    if spec.scenarios:
        loaded = []
        for i, entry in enumerate(spec.scenarios):
            try:
                loaded.append(load_scenario(entry, check_views=False))
            except (ConfigError, FileNotFoundError, OSError) as err:
                raise ConfigError(f"scenarios[{i}] ({entry}): {err}") from err
        names = [s.name for s in loaded]
        for i, (entry, scenario) in enumerate(zip(spec.scenarios, loaded)):
            # A scenario keeps its own name unless two share it.
            name = scenario.name if names.count(scenario.name) == 1 else f"{i:04d}_{scenario.name}"
            cases.append(SweepCase(name, scenario.with_changes(name=name).to_mapping(), {"file": entry},
                                   _refusal(scenario, check_views)))
        return cases, 0
    base = load_scenario(spec.base, check_views=False)
    if spec.vary.faults:
        from uvs.diagrams.scenario import mark_names

        known = set(mark_names(base.target.model))
        for i, template in enumerate(spec.vary.faults):
            unknown = [n for n in template.features if n not in known]
            if unknown:
                raise ConfigError(f"vary.faults[{i}].features: the target of {spec.base} has no mark {', '.join(unknown)}")
    grids = spec.vary.grids()
    combos = [dict(zip(grids, values)) for values in itertools.product(*(g.values for g in grids.values()))]
    rng = np.random.default_rng(spec.seed)
    redraws = 0
    for i in range(spec.samples):
        for attempt in range(spec.max_redraws + 1):
            # The grid's first combination decides admissibility; the others share the draw.
            state = rng.bit_generator.state
            try:
                data, params = draw_scenario(base, spec.vary, rng, combos[0])
                scenario = scenario_from_mapping(data, name=base.name)
                reason = _refusal(scenario, check_views)
            except ConfigError as err:
                reason = str(err)
            if reason is None or not spec.admissible_only:
                break
            redraws += 1
        else:
            raise ConfigError(
                f"vary: sample {i} is not admissible after {spec.max_redraws} redraws (last: {reason}); "
                "narrow the distributions or raise max_redraws"
            )
        for j, combo in enumerate(combos):
            after = rng.bit_generator.state
            rng.bit_generator.state = state
            data, params = draw_scenario(base, spec.vary, rng, combo)
            rng.bit_generator.state = after
            name = f"{spec.name}_{i:04d}" + (f"_g{j}" if len(combos) > 1 else "")
            data["name"] = name
            data["seed"] = int((spec.seed * 1_000_003 + i) % 2**32)
            try:
                refused = _refusal(scenario_from_mapping(data, name=name), check_views) if j else reason
            except ConfigError as err:
                refused = str(err)
            cases.append(SweepCase(name, data, dict(params, sample=i, redraws_before=attempt), refused))
    return cases, redraws


def _refusal(scenario: Scenario, check_views) -> str | None:
    try:
        check_views(scenario)
    except ConfigError as err:
        return str(err)
    return None
