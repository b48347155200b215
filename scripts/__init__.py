"""uvs: uncalibrated visual servoing for robot arms, as a Drake systems Diagram.

Subpackages:
  uvs.systems   LeafSystems and the pure functions under them (vision geometry,
                feature detection, Jacobian estimation, control).
  uvs.diagrams  Scenario configs and the Diagrams built from them.
  uvs.models    Our own robot, camera-mount and target model files.

The console command is ``uvs`` (see ``uvs --help``).
"""

__version__ = "0.1.0"
