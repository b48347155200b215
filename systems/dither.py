"""A small, zero-mean joint-space dither: known motions that average the detector's
quantization away (the REFINE phase and the taught image share it)."""

from __future__ import annotations

import numpy as np


def dither_offsets(tau: float, amplitude_rad: float, num_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """Joint offsets and their derivative d/dtau at phase tau of the dither cycle.

    Joint i moves as w_i a sin(k_i tau + phi_i) with harmonics k_i = 1, 2, 3 (cycling)
    and phases spread so the wrist joints (the last three, w = 1) and the others
    (w = 0.3) sweep the image features over a pixel or more in varied directions.
    Sampled at K >= 7 equally spaced phases over a cycle the offsets average to
    exactly zero.
    """
    i = np.arange(num_joints)
    k = 1 + (i % 3)
    phi = 0.5 + 1.1 * i
    w = np.where(i >= num_joints - 3, 1.0, 0.3)
    return amplitude_rad * w * np.sin(k * tau + phi), amplitude_rad * w * k * np.cos(k * tau + phi)


def dither_phases(num_samples: int) -> np.ndarray:
    """The K equally spaced phases at which a cycle is sampled."""
    if num_samples < 7:
        raise ValueError(f"a dither cycle needs at least 7 samples, got {num_samples}")
    return 2.0 * np.pi * np.arange(num_samples) / num_samples
