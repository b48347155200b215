"""LeafSystems of the servo and the pure functions under them.

Every LeafSystem lives in its own module and is a thin wrapper over pure
numpy/scipy/OpenCV functions that are tested without a simulator.
"""
