"""uvs: uncalibrated visual servoing for robot arms, as a Drake systems Diagram.

What a script needs, from the root package::

    from uvs import UncalibratedServo, ServoConfig, load_scenario, run_servo_task

Subpackages:
  uvs.systems   the servo side: the UncalibratedServo block, its LeafSystems and
                the pure functions under them (vision geometry, feature detection,
                Jacobian estimation, control). Reads no ground truth.
  uvs.diagrams  the simulator side: scenario configs, our station (arm, camera,
                target), the ideal-camera stand-in, the servo loop, runner, metrics.
  uvs.models    our own robot and target model files and built-in scenarios.

The console command is ``uvs`` (see ``uvs --help``).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# Resolved on first use, so that ``import uvs`` (and ``uvs --help``) stays quick.
_EXPORTS = {
    "UncalibratedServo": "uvs.systems.uncalibrated_servo",
    "ServoConfig": "uvs.systems.servo_config",
    "SupervisorStatus": "uvs.systems.supervision",
    "RobotKinematics": "uvs.systems.robot_kinematics",
    "ImageFeatures": "uvs.systems.features",
    "taught_dither_offsets": "uvs.systems.uncalibrated_servo",
    "Scenario": "uvs.diagrams.scenario",
    "load_scenario": "uvs.diagrams.scenario",
    "build_servo_loop": "uvs.diagrams.servo_diagram",
    "run_servo_task": "uvs.diagrams.runner",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'uvs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
