"""ImageBinning: a camera sensor that integrates light over each pixel's area."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U
from pydrake.common.value import Value


def bin_image(rgba: np.ndarray, factor: int) -> np.ndarray:
    """Averages ``factor x factor`` blocks of an (H*f, W*f, C) uint8 image into (H, W, C).

    A renderer samples each pixel at one point; averaging f x f samples models a
    sensor whose pixels integrate over their area (anti-aliased edges).
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    rgba = np.asarray(rgba)
    if factor == 1:
        return rgba.copy()
    h, w = rgba.shape[0] // factor, rgba.shape[1] // factor
    if (h * factor, w * factor) != rgba.shape[:2]:
        raise ValueError(f"image {rgba.shape[1]}x{rgba.shape[0]} is not a multiple of factor {factor}")
    blocks = rgba.reshape(h, factor, w, factor, -1).astype(np.uint32).sum(axis=(1, 3))
    n = factor * factor
    return ((blocks + n // 2) // n).astype(np.uint8)


class ImageBinning(LeafSystem):
    """Box-filters a supersampled colour image down to the sensor resolution.

    Input ``supersampled_image`` (ImageRgba8U, factor*width x factor*height);
    output ``image`` (ImageRgba8U, width x height).

    Args:
        width, height: the sensor's resolution in pixels.
        factor: samples per pixel along each axis (1 passes the image through).
    """

    def __init__(self, width: int, height: int, factor: int) -> None:
        super().__init__()
        if factor < 1:
            raise ValueError(f"ImageBinning factor must be >= 1, got {factor}")
        self._factor = factor
        self._size = (width, height)
        self.DeclareAbstractInputPort(
            "supersampled_image", Value(ImageRgba8U(width * factor, height * factor))
        )
        self.DeclareAbstractOutputPort("image", lambda: Value(ImageRgba8U(width, height)), self._calc)

    def _calc(self, context, output) -> None:
        source = self.get_input_port(0).Eval(context)
        image = output.get_mutable_value()
        image.mutable_data[:] = bin_image(np.asarray(source.data), self._factor)
