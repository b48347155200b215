"""ServoFeatureSelector: the point features the servo regulates, from a full feature set."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from uvs.systems.features import ImageFeatures, empty_features, servo_features
from uvs.systems.ports import TypedInputPort


class ServoFeatureSelector(LeafSystem):
    """The plane marks followed by the rig edges' midpoints, as one point set.

    .. pydrake_system::

        name: ServoFeatureSelector
        input_ports:
        - features
        output_ports:
        - servo_features

    ``servo_features`` is :func:`~uvs.systems.features.servo_features` of the
    input (invalid edges give invalid points). The FeatureDetector has this
    output of its own; this system gives it to a user's own detector.

    Args:
        num_points: N, plane marks in the feature set.
        num_segments: M, rig edges in the feature set.
        image_size: (width, height) of the images.
    """

    def __init__(self, num_points: int, num_segments: int, image_size: tuple[int, int]) -> None:
        super().__init__()
        model = empty_features(num_points, num_segments, image_size)
        self._num_points, self._num_segments = int(num_points), int(num_segments)
        self._input = TypedInputPort(self, "features", model)
        self.DeclareAbstractOutputPort(
            "servo_features", lambda: AbstractValue.Make(servo_features(model)), self._calc,
            {self._input.ticket()},
        )

    def _calc(self, context, output) -> None:
        features: ImageFeatures = self._input.Eval(context)
        if features.num_points != self._num_points or features.num_segments != self._num_segments:
            raise ValueError(
                f"ServoFeatureSelector input 'features': expected {self._num_points} points and "
                f"{self._num_segments} segments, got {features.num_points} and {features.num_segments}"
            )
        output.set_value(servo_features(features))
