"""Shared fixtures: small volumes and scenes written to a temporary folder."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))


def blobs(shape=(24, 28, 32)) -> np.ndarray:
    """Two smooth Gaussian blobs, asymmetric in every axis: a big soft one and a small dense
    occluder, cut to exactly zero below 2 % so that empty-space skipping has work to do."""
    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for n in shape), indexing="ij")
    big = np.exp(
        -(
            ((x - 0.45 * nx) / (0.25 * nx)) ** 2
            + ((y - 0.55 * ny) / (0.22 * ny)) ** 2
            + ((z - 0.5 * nz) / (0.25 * nz)) ** 2
        )
    )
    small = np.exp(
        -(
            ((x - 0.68 * nx) / (0.08 * nx)) ** 2
            + ((y - 0.35 * ny) / (0.08 * ny)) ** 2
            + ((z - 0.7 * nz) / (0.1 * nz)) ** 2
        )
    )
    v = 0.6 * big + 1.0 * small
    v[v < 0.02] = 0
    return v.astype(np.float32)


BLOBS_TOML = """
[volume]
source = "blobs.npy"
[transfer]
values = [0.0, 1.0]
sigma_t = [0.0, 0.5]
albedo = [[0.9, 0.7, 0.5], [0.6, 0.8, 0.9]]
[light]
direction = [0.3, -0.2, -1.0]
[camera]
direction = [-0.2, 0.1, -1.0]
width = 48
height = 40
[ivrom]
w_direct = 0.0
w_indirect = 0.0
"""


@pytest.fixture
def blobs_scene(tmp_path: Path) -> Path:
    """A scene TOML over :func:`blobs` (peak σ_t = 0.5 per voxel: a realistic slice density)."""
    np.save(tmp_path / "blobs.npy", blobs())
    path = tmp_path / "blobs.toml"
    path.write_text(BLOBS_TOML)
    return path
