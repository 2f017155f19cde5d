"""The measurement path of experiments/checks/transport_models.py: a new model's field composited by
the renderer's ``kniss`` path is ``E · Σ albedo · J · α_v · T_v`` along the view, with no phase
function (docs/models.md). On the head-on slab the view's slabs are the voxels, so the sum over
one column of voxels is the pixel's value to float32 rounding (``F32`` = 2⁻²⁰, 8 ulp)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.checks.transport_models import SLAB_SETTINGS, field, render_field
from ivrom import load_scene
from ivrom.preparation import prepare

F32 = 2.0**-20


@pytest.mark.parametrize("model", ["diffusion", "kniss-diffusion"])
def test_the_kniss_path_composites_the_field_as_is(model):
    omega, sigma_vox = 0.9, 0.25  # SLAB_SETTINGS: σ_t = 0.25 per voxel along z
    grey = f"[{omega}, {omega}, {omega}]"
    scene = load_scene("slab", [*SLAB_SETTINGS, f"transfer.albedo=[{grey}, {grey}]"])
    image, _ = render_field(scene, model)
    J, _ = field(scene, prepare(scene), model)
    # The light and the eye both enter at the top (z high): the column from there down.
    column = J[::-1, 12, 12, 0].astype(np.float64)
    depth = sigma_vox * np.arange(column.size)
    want = np.sum(omega * column * -math.expm1(-sigma_vox) * np.exp(-depth))
    assert float(image[12, 12, 0]) == pytest.approx(want, rel=F32)
