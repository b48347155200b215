"""The scenario: a typed config for one servo task, loaded from YAML.

Public keys (honoured exactly, see the README):
  camera.width, camera.height, camera.focal_px [fx, fy], camera.principal_px [cx, cy]
  hand_eye.xyz_m, hand_eye.rpy_deg        camera pose C in the tool frame F (X_FC)
  initial_offset.xyz_mm, initial_offset.rotvec_deg
                                          start tool pose in the desired tool frame
                                          (X_F1F0, the paper's [X, theta k])
  feature_noise_px, seed
Other keys have defaults. Angles in degrees; ``rpy_deg`` is Drake's RollPitchYaw
(R = Rz(yaw) Ry(pitch) Rx(roll)); ``rotvec_deg`` is an axis-angle vector.

Built-in scenarios ``case1`` and ``case2`` (the paper's two cases) load by name.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.common.eigen_geometry import AngleAxis

from uvs.diagrams.config_io import ConfigError, from_mapping, require, to_mapping
from uvs.systems.servo_config import ServoConfig
from uvs.models import model_path, resolve_model_file
from uvs.systems.robot_kinematics import RobotKinematics

BUILT_IN_SCENARIOS = ("case1", "case2", "case1_iiwa7", "case2_iiwa7")


def _finite_vector(values: tuple[float, ...], path: str) -> None:
    require(all(np.isfinite(values)), path, f"must be finite, got {list(values)}")


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera: image size, intrinsics and how pixels integrate light.

    Pixel (i, j) covers u in [i, i+1), v in [j, j+1): the continuous coordinates
    in which ``u = fx x/z + cx``. ``supersampling`` s > 1 renders s x s samples
    per pixel and averages them (a sensor integrating over the pixel area),
    which gives the anti-aliased edges a real camera has.
    """

    width: int = 640
    height: int = 480
    focal_px: tuple[float, float] = (280.0, 280.0)
    principal_px: tuple[float, float] = (320.0, 240.0)
    supersampling: int = 2
    clip_near_m: float = 0.02
    clip_far_m: float = 6.0

    def __post_init__(self) -> None:
        require(16 <= self.width <= 4096, "width", f"must be in [16, 4096], got {self.width}")
        require(16 <= self.height <= 4096, "height", f"must be in [16, 4096], got {self.height}")
        require(
            all(f > 0 for f in self.focal_px), "focal_px", f"must be positive, got {list(self.focal_px)}"
        )
        cx, cy = self.principal_px
        require(
            0 < cx < self.width and 0 < cy < self.height,
            "principal_px",
            f"must lie inside the {self.width}x{self.height} image, got {list(self.principal_px)}",
        )
        require(1 <= self.supersampling <= 4, "supersampling", f"must be 1..4, got {self.supersampling}")
        require(
            0 < self.clip_near_m < self.clip_far_m,
            "clip_near_m",
            f"need 0 < clip_near_m < clip_far_m, got {self.clip_near_m}, {self.clip_far_m}",
        )

    def intrinsics(self) -> np.ndarray:
        """K (3x3) in this camera's pixel coordinates."""
        (fx, fy), (cx, cy) = self.focal_px, self.principal_px
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PoseConfig:
    """A rigid transform as translation (m) and Drake roll-pitch-yaw (deg)."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _finite_vector(self.xyz_m, "xyz_m")
        _finite_vector(self.rpy_deg, "rpy_deg")

    def rigid_transform(self) -> RigidTransform:
        return RigidTransform(RollPitchYaw(np.radians(self.rpy_deg)), np.array(self.xyz_m))


@dataclass(frozen=True)
class InitialOffsetConfig:
    """Start tool pose in the desired tool frame, X_F1F0 (the paper's [X, theta k])."""

    xyz_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _finite_vector(self.xyz_mm, "xyz_mm")
        _finite_vector(self.rotvec_deg, "rotvec_deg")
        angle = float(np.linalg.norm(self.rotvec_deg))
        require(angle < 180.0, "rotvec_deg", f"rotation angle must be below 180 deg, got {angle:.2f}")

    def rigid_transform(self) -> RigidTransform:
        """X_F1F0."""
        rotvec = np.radians(self.rotvec_deg)
        angle = float(np.linalg.norm(rotvec))
        R = RotationMatrix() if angle == 0.0 else RotationMatrix(AngleAxis(angle, rotvec / angle))
        return RigidTransform(R, np.array(self.xyz_mm) / 1000.0)


@dataclass(frozen=True)
class TargetConfig:
    """The target model file and its pose in the world, X_WT."""

    model: str = "target.sdf"
    pose: PoseConfig = field(default_factory=lambda: PoseConfig((0.50, 0.45, -0.55), (0.0, 0.0, 180.0)))

    def __post_init__(self) -> None:
        try:
            resolve_model_file(self.model)
        except FileNotFoundError:
            raise ConfigError(f"model: no such target model file {self.model!r}") from None
        from uvs.models.target_model import load_target_model

        try:
            load_target_model(self.model)
        except ValueError as err:
            raise ConfigError(f"model: {err}") from None


@dataclass(frozen=True)
class RobotConfig:
    """The arm: its model file, its frames, and the seed for placing it by inverse kinematics.

    Attributes:
        model: a model file shipped in uvs.models (``ur10e.urdf``, ``iiwa7.urdf``)
            or a path to the user's own URDF/SDF.
        base_frame: the model's frame welded to the world at the origin.
        tool_frame: the task frame F (the camera is mounted on it; IBUVS-R moves it
            straight).
        ik_seed_deg: one angle per joint: the IK seed for the taught pose (the
            start pose is seeded from the taught one).
    """

    model: str = "ur10e.urdf"
    base_frame: str = "base_link"
    tool_frame: str = "tool"
    ik_seed_deg: tuple[float, ...] = (114.0, -87.0, -108.0, -85.0, 88.0, 189.0)

    def __post_init__(self) -> None:
        try:
            resolve_model_file(self.model)
        except FileNotFoundError:
            raise ConfigError(f"model: no such robot model file {self.model!r}") from None
        _finite_vector(self.ik_seed_deg, "ik_seed_deg")
        try:
            kinematics = self.kinematics()
        except ValueError as err:
            raise ConfigError(f"model: {err}") from err
        require(
            len(self.ik_seed_deg) == kinematics.num_joints,
            "ik_seed_deg",
            f"needs one angle per joint of {Path(self.model).name} ({kinematics.num_joints}), "
            f"got {len(self.ik_seed_deg)}",
        )

    def kinematics(self) -> RobotKinematics:
        """The arm's own kinematic model."""
        return RobotKinematics(self.model, self.base_frame, self.tool_frame)


@dataclass(frozen=True)
class SimulationConfig:
    """Plant and actuation settings (simulator side only)."""

    time_step_s: float = 1e-3
    position_gain: float = 400.0  # the station's inverse-dynamics PD controller: kp (1/s^2)
    velocity_gain: float = 40.0  # kd (1/s)
    command_ramp_s: float = 0.0  # a new joint-velocity command is reached over at least this time (at most a period)
    acceleration_limit: float = 10.0  # rad/s^2, every joint: the commanded speed changes no faster
    speed_limit_fraction: float = 0.97  # the joints are driven at most at this fraction of their limits

    def __post_init__(self) -> None:
        require(1e-5 <= self.time_step_s <= 0.01, "time_step_s", f"must be in [1e-5, 0.01], got {self.time_step_s}")
        require(self.position_gain > 0, "position_gain", f"must be positive, got {self.position_gain}")
        require(self.velocity_gain > 0, "velocity_gain", f"must be positive, got {self.velocity_gain}")
        require(
            0.0 <= self.command_ramp_s <= 1.0, "command_ramp_s", f"must be in [0, 1] s, got {self.command_ramp_s}"
        )
        require(
            self.acceleration_limit > 0 and math.isfinite(self.acceleration_limit), "acceleration_limit",
            f"must be positive and finite (rad/s^2), got {self.acceleration_limit}",
        )
        require(
            0 < self.speed_limit_fraction <= 1, "speed_limit_fraction",
            f"must be in (0, 1], got {self.speed_limit_fraction}",
        )


FAULT_KINDS = ("occlude", "outlier", "freeze_frames", "push")
_FAULT_PHASES = ("teach", "probe", "calibrate", "plan", "track", "settle", "refine")


@dataclass(frozen=True)
class FaultConfig:
    """One injected fault (simulator side: the camera's output or the arm's state).

    kind: "occlude" (the ``features`` are not seen), "outlier" (they are seen
    ``offset_px`` off), "freeze_frames" (the camera delivers the same features as at
    the fault's start) or "push" (the joints are displaced by ``joint_offsets_deg``
    once, at the start). It starts ``after_s`` after the first tick of ``phase`` and
    lasts ``duration_s`` (None: to the end; a push is instantaneous). ``features``
    are the target's mark names: ``dot_<i>`` (plane marks) and ``edge_<k>_<j>``.
    """

    kind: str = "occlude"
    features: tuple[str, ...] = ()
    phase: str = "track"
    after_s: float = 0.0
    duration_s: float | None = None
    offset_px: tuple[float, float] = (0.0, 0.0)
    joint_offsets_deg: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        require(self.kind in FAULT_KINDS, "kind", f"must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        require(self.phase in _FAULT_PHASES, "phase", f"must be one of {', '.join(_FAULT_PHASES)}, got {self.phase!r}")
        require(self.after_s >= 0 and math.isfinite(self.after_s), "after_s", f"must be finite and >= 0, got {self.after_s}")
        require(self.duration_s is None or (self.duration_s > 0 and math.isfinite(self.duration_s)), "duration_s",
                f"must be positive and finite (omit it: to the end), got {self.duration_s}")
        for name in self.features:
            parts = name.split("_")
            ok = (len(parts) == 2 and parts[0] == "dot" and parts[1].isdigit()) or (
                len(parts) == 3 and parts[0] == "edge" and parts[1].isdigit() and parts[2].isdigit())
            require(ok, "features", f"names are dot_<i> or edge_<k>_<j>, got {name!r}")
        if self.kind in ("occlude", "outlier"):
            require(len(self.features) > 0, "features", f"a {self.kind} fault needs the features it acts on")
        if self.kind == "outlier":
            _finite_vector(self.offset_px, "offset_px")
            require(any(self.offset_px), "offset_px", "an outlier needs a non-zero offset")
        if self.kind == "push":
            require(len(self.joint_offsets_deg) > 0 and all(math.isfinite(v) for v in self.joint_offsets_deg),
                    "joint_offsets_deg", f"a push needs one finite offset per joint, got {list(self.joint_offsets_deg)}")


@dataclass(frozen=True)
class Scenario:
    """One servo task: camera, mount, target, the taught view and the start offset.

    ``desired_camera`` is the camera pose in the target frame at the taught
    (desired) image, X_TC1; the desired tool pose follows from the hand-eye
    transform, and the start tool pose from ``initial_offset``.

    ``teach_frames``: the station teaches by showing, holding the arm still at the
    taught pose (and at each of REFINE's dither offsets around it) and averaging
    this many camera frames there, as a user would record a few seconds of video;
    under detector noise the taught reference is as good as the frames averaged
    (identical frames, without noise, cost one).
    """

    name: str = "custom"
    camera: CameraConfig = field(default_factory=CameraConfig)
    hand_eye: PoseConfig = field(default_factory=lambda: PoseConfig((0.06, 0.04, -0.10), (-8.0, 6.0, 15.0)))
    # Looking straight down on the target from 1.15 m, with the target off centre
    # (near pixel (160, 160) at f = 280 px) so that the start views of both paper
    # cases still contain every mark.
    desired_camera: PoseConfig = field(
        default_factory=lambda: PoseConfig((0.6571, -0.3286, 1.15), (180.0, 0.0, 0.0))
    )
    initial_offset: InitialOffsetConfig = field(default_factory=InitialOffsetConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    feature_noise_px: float = 0.0
    seed: int = 0
    visibility_margin_px: float = 3.0
    teach_frames: int = 100
    faults: tuple[FaultConfig, ...] = ()

    def __post_init__(self) -> None:
        reach = self.robot.kinematics().reach_m
        offset = float(np.linalg.norm(self.initial_offset.xyz_mm)) / 1000.0
        require(
            offset <= 2.0 * reach,
            "initial_offset.xyz_mm",
            f"offset of {offset * 1000:.0f} mm is longer than the arm can move the tool (twice its reach, "
            f"{2000 * reach:.0f} mm for {Path(self.robot.model).name}), got {list(self.initial_offset.xyz_mm)}",
        )
        require(
            0.0 <= self.feature_noise_px <= 10.0,
            "feature_noise_px",
            f"must be in [0, 10] px, got {self.feature_noise_px}",
        )
        require(0 <= self.seed < 2**32, "seed", f"must be in [0, 2^32), got {self.seed}")
        n = self.robot.kinematics().num_joints if self.faults else 0
        names = set(mark_names(self.target.model)) if self.faults else set()
        for i, fault in enumerate(self.faults):
            require(fault.kind != "push" or len(fault.joint_offsets_deg) == n, f"faults[{i}].joint_offsets_deg",
                    f"needs {n} offsets (one per joint), got {len(fault.joint_offsets_deg)}")
            unknown = [f for f in fault.features if f not in names]
            require(not unknown, f"faults[{i}].features", f"the target has no mark {', '.join(unknown)}")
        require(
            isinstance(self.teach_frames, int) and 1 <= self.teach_frames <= 1000, "teach_frames",
            f"must be an integer in [1, 1000], got {self.teach_frames!r}",
        )
        require(
            0.0 <= self.visibility_margin_px < min(self.camera.width, self.camera.height) / 4,
            "visibility_margin_px",
            f"must be in [0, {min(self.camera.width, self.camera.height) / 4:g}), got {self.visibility_margin_px}",
        )

    # Ground-truth poses (simulator side and metrics only).
    def X_WT(self) -> RigidTransform:
        return self.target.pose.rigid_transform()

    def X_FC(self) -> RigidTransform:
        return self.hand_eye.rigid_transform()

    def X_WC_desired(self) -> RigidTransform:
        return self.X_WT() @ self.desired_camera.rigid_transform()

    def X_WF_desired(self) -> RigidTransform:
        return self.X_WC_desired() @ self.X_FC().inverse()

    def X_WF_start(self) -> RigidTransform:
        return self.X_WF_desired() @ self.initial_offset.rigid_transform()

    def X_WC_start(self) -> RigidTransform:
        return self.X_WF_start() @ self.X_FC()

    def to_mapping(self) -> dict:
        return to_mapping(self)

    def with_changes(self, **changes) -> "Scenario":
        """A copy with some top-level fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)


def scenario_from_mapping(data: dict, name: str = "custom") -> Scenario:
    """A validated Scenario from plain data (as loaded from YAML).

    Raises:
        ConfigError: naming the bad field, or when ``data`` is not a mapping.
    """
    if data is not None and not isinstance(data, dict):
        # dict() would silently accept a list of pairs and fail obscurely on the rest.
        raise ConfigError(f"scenario: expected a mapping of scenario keys, got {type(data).__name__} {data!r}")
    data = dict(data or {})
    data.setdefault("name", name)
    return from_mapping(Scenario, data)


def mark_names(model: str) -> list[str]:
    """The names of a target's marks (plane marks, then edges), as faults name them."""
    from uvs.models.target_model import load_target_model

    target = load_target_model(model)
    return [m.name for m in target.plane_marks] + [e.name for e in target.edge_marks]


class _StrictLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping (YAML would keep the last)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise ConfigError(f"{key}: given twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1})")
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_yaml_mapping(path: Path, what: str) -> dict:
    """The mapping a YAML config file holds; every failure names the file and why.

    Refused: an unreadable file, one that is not text, not valid YAML, empty (or
    comments only: nothing would be configured), not a mapping, or with a key given
    twice in one mapping.
    """
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (YAML) file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read it ({err.strerror or err})") from None
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if data is None:
        raise ConfigError(f"{path}: is empty (no {what}); write the keys to change, e.g. 'initial_offset:'")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of {what}, got {type(data).__name__}")
    return data


def load_scenario(name_or_path: str | Path, check_views: bool = True) -> Scenario:
    """Loads a built-in scenario by name (``case1``, ``case2``) or a YAML file.

    Args:
        name_or_path: a built-in name or a path to a YAML file.
        check_views: refuse a scenario whose desired or start view misses a feature.

    Raises:
        ConfigError: naming the unknown key, mistyped or out-of-range value, a key
            given twice, the features out of view, or a file that is a folder,
            unreadable, not text or empty.
        FileNotFoundError: when neither a built-in name nor an existing file.
    """
    text = str(name_or_path)
    if text in BUILT_IN_SCENARIOS:
        path = model_path(f"scenarios/{text}.yaml")
    else:
        path = Path(text)
        if path.is_dir():
            raise ConfigError(f"scenario {text!r}: is a folder, expected a scenario (YAML) file")
        if not path.is_file():
            raise FileNotFoundError(
                f"scenario {text!r}: not a built-in ({', '.join(BUILT_IN_SCENARIOS)}) and no such file"
            )
    data = read_yaml_mapping(path, "scenario keys")
    scenario = scenario_from_mapping(data, name=path.stem)
    if check_views:
        from uvs.diagrams.views import check_views as _check

        _check(scenario)
    return scenario


def dump_scenario(scenario: Scenario) -> str:
    """YAML text that load_scenario reads back into an equal Scenario."""
    return yaml.safe_dump(scenario.to_mapping(), sort_keys=False)


__all__ = [
    "BUILT_IN_SCENARIOS",
    "CameraConfig",
    "ConfigError",
    "FaultConfig",
    "InitialOffsetConfig",
    "PoseConfig",
    "RobotConfig",
    "Scenario",
    "SimulationConfig",
    "TargetConfig",
    "dump_scenario",
    "load_scenario",
    "scenario_from_mapping",
]
