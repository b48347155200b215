"""ImageBinning: pixel-area integration of a supersampled render (block means)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import ImageRgba8U

from uvs.diagrams.image_binning import ImageBinning, bin_image


def random_image(rng: np.random.Generator, h: int, w: int, c: int = 4) -> np.ndarray:
    return rng.integers(0, 256, size=(h, w, c), dtype=np.uint8)


@pytest.mark.parametrize("factor", [1, 2, 3, 4, 17])
def test_a_constant_image_bins_to_that_constant(factor: int) -> None:
    image = np.empty((6 * factor, 5 * factor, 4), dtype=np.uint8)
    image[...] = [17, 200, 93, 255]
    out = bin_image(image, factor)
    assert out.shape == (6, 5, 4) and out.dtype == np.uint8
    assert np.all(out == [17, 200, 93, 255])


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_each_pixel_is_the_rounded_mean_of_its_block(factor: int) -> None:
    rng = np.random.default_rng(factor)
    image = random_image(rng, 7 * factor, 9 * factor)
    out = bin_image(image, factor)
    for j in range(7):
        for i in range(9):
            block = image[j * factor : (j + 1) * factor, i * factor : (i + 1) * factor].reshape(-1, 4)
            mean = block.astype(float).mean(axis=0)
            # Round half up, never more than half a level off.
            np.testing.assert_array_equal(out[j, i], np.floor(mean + 0.5).astype(np.uint8))


@pytest.mark.parametrize("channels", [1, 2, 3, 4, 5, 8])
def test_a_reference_block_mean_on_a_large_random_image(channels: int) -> None:
    rng = np.random.default_rng(9)
    for factor in (2, 3, 4, 6, 17):
        image = random_image(rng, 12 * factor, 10 * factor, channels)
        reference = image.reshape(12, factor, 10, factor, channels).astype(np.float64).mean(axis=(1, 3))
        np.testing.assert_array_equal(bin_image(image, factor), np.floor(reference + 0.5).astype(np.uint8))


def test_a_single_channel_image_keeps_its_shape() -> None:
    image = np.arange(36, dtype=np.uint8).reshape(6, 6)
    out = bin_image(image, 3)
    assert out.shape == (2, 2)
    np.testing.assert_array_equal(out, [[7, 10], [25, 28]])


def test_binning_preserves_the_mean_level_and_the_sub_pixel_centre() -> None:
    # A bright square at a known supersampled position: its coverage-weighted centre
    # in sensor pixels is the same continuous point (pixel i covers [i, i+1)).
    factor = 3
    image = np.zeros((30 * factor, 30 * factor, 4), dtype=np.uint8)
    image[31:44, 40:52] = 255  # supersampled rows 31..43, cols 40..51
    out = bin_image(image, factor).astype(float)[..., 0]
    v, u = np.mgrid[0:30, 0:30] + 0.5
    centre = np.array([(out * u).sum(), (out * v).sum()]) / out.sum()
    np.testing.assert_allclose(centre, [(40 + 52) / 2 / factor, (31 + 44) / 2 / factor], atol=0.02)
    assert out.sum() == pytest.approx(image[..., 0].astype(float).sum() / factor**2, rel=0.01)


def test_factor_one_is_the_identity_and_returns_a_copy() -> None:
    image = random_image(np.random.default_rng(0), 5, 4)
    out = bin_image(image, 1)
    np.testing.assert_array_equal(out, image)
    out[0, 0, 0] ^= 1
    assert out[0, 0, 0] != image[0, 0, 0]


def test_bad_sizes_and_factors_raise() -> None:
    image = np.zeros((10, 9, 4), dtype=np.uint8)
    with pytest.raises(ValueError, match="not a multiple"):
        bin_image(image, 2)
    with pytest.raises(ValueError, match="factor"):
        bin_image(image, 0)
    with pytest.raises(ValueError, match="factor"):
        ImageBinning(4, 3, 0)


def drake_image(rgba: np.ndarray) -> ImageRgba8U:
    image = ImageRgba8U(rgba.shape[1], rgba.shape[0])
    image.mutable_data[:] = rgba
    return image


@pytest.mark.parametrize("factor", [1, 2])
def test_the_system_outputs_the_binned_image(factor: int) -> None:
    rng = np.random.default_rng(5)
    source = random_image(rng, 6 * factor, 8 * factor)
    system = ImageBinning(8, 6, factor)
    context = system.CreateDefaultContext()
    system.get_input_port(0).FixValue(context, drake_image(source))
    out = system.get_output_port(0).Eval(context)
    assert (out.width(), out.height()) == (8, 6)
    np.testing.assert_array_equal(np.asarray(out.data), bin_image(source, factor))


def test_the_system_refuses_an_input_of_the_wrong_size() -> None:
    system = ImageBinning(8, 6, 2)
    context = system.CreateDefaultContext()
    system.get_input_port(0).FixValue(context, drake_image(np.zeros((12, 18, 4), dtype=np.uint8)))
    with pytest.raises(ValueError, match="16x12"):
        system.get_output_port(0).Eval(context)


def test_the_system_in_a_simulated_diagram() -> None:
    builder = DiagramBuilder()
    binning = builder.AddSystem(ImageBinning(4, 2, 2))
    builder.ExportInput(binning.get_input_port(0), "image")
    builder.ExportOutput(binning.get_output_port(0), "binned")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    source = np.full((4, 8, 4), 100, dtype=np.uint8)
    source[:2, :2] = 200  # the top-left sensor pixel
    diagram.get_input_port(0).FixValue(context, drake_image(source))
    simulator.AdvanceTo(0.1)
    out = np.asarray(diagram.get_output_port(0).Eval(context).data)
    assert out[0, 0, 0] == 200 and np.all(out[..., 0].ravel()[1:] == 100)
