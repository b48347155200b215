"""FeatureVectorizer: ImageFeatures as a plain vector, for loggers and plots."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from uvs.systems.features import ImageFeatures, empty_features
from uvs.systems.ports import TypedInputPort


def feature_vector(features: ImageFeatures) -> np.ndarray:
    """[u0, v0, ..., u_{N-1}, v_{N-1}, valid_0, ..., valid_{N-1}] (NaN pixels where invalid)."""
    points = np.where(features.point_valid[:, None], features.points, np.nan)
    return np.concatenate([points.reshape(-1), features.point_valid.astype(float)])


class FeatureVectorizer(LeafSystem):
    """ImageFeatures as a plain vector, for loggers and plots.

    .. pydrake_system::

        name: FeatureVectorizer
        input_ports:
        - features
        output_ports:
        - feature_vector

    Input ``features`` (ImageFeatures, N points); output ``feature_vector`` (3N):
    see :func:`feature_vector`.

    Args:
        num_points: N, the number of plane marks.
    """

    def __init__(self, num_points: int) -> None:
        super().__init__()
        self._n = int(num_points)
        model = empty_features(self._n)
        self._input = TypedInputPort(self, "features", model)
        self.DeclareVectorOutputPort("feature_vector", BasicVector(3 * self._n), self._calc)

    def _calc(self, context, output) -> None:
        features = self._input.Eval(context)
        if features.num_points != self._n:
            raise ValueError(f"FeatureVectorizer built for {self._n} points, got {features.num_points}")
        output.SetFromVector(feature_vector(features))
