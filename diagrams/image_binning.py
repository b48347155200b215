"""ImageBinning: a camera sensor that integrates light over each pixel's area."""

from __future__ import annotations

import cv2
import numpy as np
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U
from pydrake.common.value import Value


#: Factors and channel counts for which OpenCV's INTER_AREA resize rounds block means
#: exactly as bin_image does.
_CV2_EXACT_FACTORS = (2, 3)
_CV2_EXACT_CHANNELS = (1, 3, 4)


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
    channels = 1 if rgba.ndim == 2 else rgba.shape[2]
    if factor in _CV2_EXACT_FACTORS and rgba.dtype == np.uint8 and channels in _CV2_EXACT_CHANNELS:
        # OpenCV's area resize of an integer factor gives the block means rounded half up,
        # as below, for these factors and channel counts (tested; at factor 2 with 2 or 5+
        # channels it rounds ties to even, at 4 and 6 it is a level off): ~15x faster at
        # factor 2 (0.4 against 6.7 ms for a 1280x960 RGBA frame).
        return cv2.resize(rgba, (w, h), interpolation=cv2.INTER_AREA).reshape((h, w) + rgba.shape[2:])
    blocks = rgba.reshape(h, factor, w, factor, -1)
    # In-place adds of the f x f sample planes: ~10x faster than one strided
    # astype(uint32).sum(axis=(1, 3)) (30 ms of a 640x480 frame at factor 2), same result.
    n = factor * factor
    dtype = np.uint16 if n * 255 + n // 2 < 2**16 else np.uint32
    rows = blocks[:, 0].astype(dtype)
    for i in range(1, factor):
        rows += blocks[:, i]
    total = rows[:, :, 0].copy()
    for j in range(1, factor):
        total += rows[:, :, j]
    return ((total + n // 2) // n).astype(np.uint8).reshape((h, w) + rgba.shape[2:])


class ImageBinning(LeafSystem):
    """Box-filters a supersampled colour image down to the sensor resolution.

    .. pydrake_system::

        name: ImageBinning
        input_ports:
        - supersampled_image
        output_ports:
        - image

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
        f, (width, height) = self._factor, self._size
        if (source.width(), source.height()) != (width * f, height * f):
            # Otherwise numpy fails with an obscure broadcast error.
            raise ValueError(
                f"ImageBinning expects a {width * f}x{height * f} image (factor {f} for {width}x{height}), "
                f"got {source.width()}x{source.height()}"
            )
        image = output.get_mutable_value()
        image.mutable_data[:] = bin_image(np.asarray(source.data), self._factor)
