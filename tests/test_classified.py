"""The fused engine's classified volume (:mod:`ivrom.fused.classified`) and its quantized normals
(:mod:`ivrom.fused.normals`) against the engine's exact path (``ivrom.normals = "exact"``,
which ``tests/test_fused.py`` holds to the NumPy engine at float32 rounding).

What the classified path changes, and so what each test expects:

- the terms that read no normal (σ_t, the albedo, eq. (12)'s ``w_I``, the light's attenuation)
  come from the same float32 values through the same float32 operations, and the voxels it
  leaves out are transparent with transparent neighbours, whose samples have opacity exactly 0:
  so the unshaded images are bit-identical, and so is an image composited from every voxel;
- the shaded direct term reads each normal from its 16-bit code's centre, at most
  ``MAX_CODE_DEG`` (0.56°) from the gradient's direction, and ``|∇v| / max|∇v|`` in 16-bit fixed
  point: the image moves by relMSE ≤ ``RELMSE_QUANTIZED`` (the bound issue 26 sets; 4.5e-8 to
  6.7e-7 measured on the paper workload, docs/performance.md).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from numba import njit

from experiments.comparison.metrics import relmse
from ivrom import load_scene, preparation, prepare, render
from ivrom.classification import classify
from ivrom.fused.classified import GRADIENT_LEVELS, SEEN, classify_axis, seen_voxels
from ivrom.fused.normals import CODE_LEVELS, code_normals, encode_normal
from ivrom.shearwarp import factorize

#: The image error the quantized normals may cost, relMSE against the exact path (issue 26).
RELMSE_QUANTIZED = 1e-4
#: Largest angle between a direction and its code's centre: a cell's corner, ``(1, 1) / 255``
#: from its centre in ``(u, v)``, is ``(1, 0) / 255`` in ``(p_x, p_y)``, √2/255 along the
#: octahedron's face, which the normalization stretches by ``1/|p| ≤ √3`` (at the face centres):
#: √6/255 rad = 0.550° to first order; 1 % for the second order and float32 encoding.
MAX_CODE_DEG = 1.01 * float(np.degrees(np.sqrt(6.0) / (CODE_LEVELS - 1)))

SHAPE = "volume.shape=[40, 44, 48]"

#: Light and view settings: the two light sources, both compositing orders, between slices,
#: another principal axis.
CASES = {
    "interleaved, light from the front": [],
    "interleaved, light from behind": ["light.direction=[0.3, 0.2, 1.0]"],
    "light volume": ["ivrom.light_mode=volume"],
    "between slices (sample_spacing 0.7)": ["ivrom.sample_spacing=0.7"],
    "view along x": ["camera.direction=[-1.0, 0.1, 0.2]"],
}


def _scene(normals: str, overrides=(), shape=SHAPE):
    return load_scene("phantom", [shape, f"ivrom.normals={normals}", *overrides])


def _fresh(prepared):
    """``prepared`` without its per-axis volumes and light volumes (same voxels, same table)."""
    return dataclasses.replace(
        prepared, layouts={}, light_volumes={}, volumes={}, classified_volumes={}
    )


@njit
def _encode(n):
    out = np.empty(n.shape[0], dtype=np.uint16)
    for c in range(n.shape[0]):
        out[c] = encode_normal(n[c, 0], n[c, 1], n[c, 2])
    return out


def test_normal_codes_are_within_their_cell():
    rng = np.random.default_rng(26)
    n = rng.normal(size=(200_000, 3)).astype(np.float32)
    # The axes and the octahedron's edges, where the map folds.
    n = np.concatenate([n, np.eye(3), -np.eye(3), [[1, 1, 0], [1, -1, 0], [0, 1, 1]]])
    n = n.astype(np.float32)
    codes = _encode(n)
    centre = code_normals()[codes].astype(np.float64)
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    # N and −N shade alike (eq. 8 reads |N·ω'| and |N·h|): the code folds onto n_z ≥ 0.
    cos = np.abs(np.sum(unit * centre, axis=1))
    worst = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    assert worst <= MAX_CODE_DEG
    # The codes cover the grid: a map onto few codes would pass the bound only by luck.
    assert np.unique(codes).size > 0.5 * CODE_LEVELS**2


def _dilated(mask):
    """``mask`` grown by one voxel along each axis: its 3 × 3 × 3 neighbourhood."""
    out = mask
    for axis in range(3):
        src = np.moveaxis(out, axis, 0)
        grown = src.copy()
        grown[1:] |= src[:-1]
        grown[:-1] |= src[1:]
        out = np.moveaxis(grown, 0, axis)
    return out


def test_seen_voxels_are_the_neighbourhood_of_the_non_transparent():
    p = prepare(_scene("quantized"))
    occ = seen_voxels(p.v, p.table)
    opaque = classify(p.v, p.transfer).sigma_t > 0
    np.testing.assert_array_equal((occ & 1) != 0, opaque)
    seen = (occ & SEEN) != 0
    np.testing.assert_array_equal(seen, _dilated(opaque))
    # The phantom's air is left out: the skipping the other tests hold to the same image.
    assert 0 < seen.mean() < 0.9


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_classified_rows_hold_the_seen_voxels_in_order(axis):
    p = prepare(_scene("quantized"))
    occ = seen_voxels(p.v, p.table)
    cv = classify_axis(p.v, occ, p.spacing, axis, p.grad_peak)
    # The slice frame (k, j, i) of world axes cv.world_axes (0 = x): array dims 2 − axis.
    perm = [2 - w for w in cv.world_axes]
    v_kji = np.transpose(p.v, perm)
    seen_kji = np.transpose((occ & SEEN) != 0, perm)
    g = np.gradient(p.v.astype(np.float64), *p.spacing)
    mag_kji = np.transpose(np.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2), perm)
    nk, nj, ni = cv.shape
    assert cv.shape == v_kji.shape
    values = np.zeros(cv.shape, dtype=np.float32)
    grad = np.zeros(cv.shape)
    held = np.zeros(cv.shape, dtype=bool)
    for s in range(nk * nj):
        k, j = divmod(s, nj)
        at = cv.line_start[s]
        ends = []
        for i0, i1 in cv.runs[cv.run_start[s] : cv.run_start[s + 1]]:
            assert 0 <= i0 < i1 <= ni
            ends.append((i0, i1))
            values[k, j, i0:i1] = cv.values[at : at + i1 - i0]
            grad[k, j, i0:i1] = cv.gradient[at : at + i1 - i0]
            held[k, j, i0:i1] = True
            at += i1 - i0
        assert at == cv.line_start[s + 1]
        # Runs are maximal and in order: a run ends where a gap begins.
        assert all(a[1] < b[0] for a, b in itertools.pairwise(ends))
    np.testing.assert_array_equal(held, seen_kji)
    np.testing.assert_array_equal(values[held], v_kji[held])
    # 16-bit fixed point: half a level of rounding, plus the float32 magnitude's few ulp
    # (8 ulp of 65535 levels, 0.03 of a level) against this float64 one.
    expected = mag_kji[held] / p.grad_peak * GRADIENT_LEVELS
    np.testing.assert_allclose(grad[held], expected, rtol=0, atol=0.5 + 8 * 2.0**-24 * 65535)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("model", ["absorption", "indirect"])
def test_unshaded_terms_are_the_exact_paths_bit_for_bit(case, model):
    quantized = _scene("quantized", CASES[case])
    p = _fresh(prepare(quantized))
    a = render(quantized, model, prepared=p)
    # The classified path composited it (an exact-path image would pass trivially).
    assert p.classified_volumes
    b = render(_scene("exact", CASES[case]), model, prepared=_fresh(p))
    assert float(np.abs(b.image).max()) > 0
    np.testing.assert_array_equal(a.image, b.image)


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["light.direction=[0.3, 0.2, 1.0]"],
        ["ivrom.light_mode=volume"],
        ["camera.beta_deg=60", "transfer.sigma_t=[0, 0, 0.5, 0.5, 2, 3, 8]"],
        ["camera.direction=[0.1, 0.2, -1.0]", "ivrom.specular_exponent=7.5"],
    ],
    ids=["front light", "light behind", "light volume", "oblique, dense", "along z, n=7.5"],
)
@pytest.mark.parametrize("model", ["blinn-phong", "ivrom"])
def test_quantized_normals_stay_within_the_bound(overrides, model):
    shape = "volume.shape=[64, 64, 64]"
    exact = render(_scene("exact", overrides, shape), model).image
    quantized = render(_scene("quantized", overrides, shape), model).image
    err = relmse(exact, quantized)
    assert err <= RELMSE_QUANTIZED
    # The codes are in use: the shaded image moves, by far less than the bound.
    assert err > 0


@pytest.mark.parametrize("overrides", [[], ["ivrom.light_mode=volume"]])
def test_skipping_transparent_voxels_changes_nothing(overrides):
    scene = _scene("quantized", overrides)
    skipping = _fresh(prepare(scene))
    every = _fresh(skipping)
    axis = factorize(skipping.geometry, scene.view_direction).axis
    occ = seen_voxels(every.v, every.table)
    # Every voxel "seen": the transparent ones are decoded and composited too.
    full = classify_axis(every.v, occ | SEEN, every.spacing, axis, every.grad_peak)
    every.classified_volumes[axis] = full
    a = render(scene, "ivrom", prepared=skipping)
    b = render(scene, "ivrom", prepared=every)
    assert skipping.classified_volumes[axis].values.size < full.values.size == every.v.size
    np.testing.assert_array_equal(a.image, b.image)


def test_classification_is_reused_across_views_models_and_weights(monkeypatch):
    calls = {"seen": 0, "axes": []}

    def counted_seen(*args):
        calls["seen"] += 1
        return seen_voxels(*args)

    def counted_classify(v, occ, spacing, axis, peak):
        calls["axes"].append(axis)
        return classify_axis(v, occ, spacing, axis, peak)

    monkeypatch.setattr(preparation, "seen_voxels", counted_seen)
    monkeypatch.setattr(preparation, "classify_axis", counted_classify)
    monkeypatch.setattr(preparation, "_PREPARED", {})
    views = [
        ("ivrom", []),
        ("ivrom", ["camera.alpha_deg=20"]),
        ("blinn-phong", ["ivrom.specular_exponent=7.5"]),
        ("ivrom", ["ivrom.w_direct=0.5", "ivrom.w_indirect=2.0"]),
        ("absorption", ["camera.direction=[-1.0, 0.1, 0.2]"]),
        ("ivrom", ["camera.direction=[-1.0, 0.2, 0.1]", "ivrom.light_mode=volume"]),
    ]
    axes = set()
    for model, overrides in views:
        scene = _scene("quantized", overrides)
        prepared = prepare(scene)
        render(scene, model, prepared=prepared)
        axes.add(factorize(prepared.geometry, scene.view_direction).axis)
    # Views share axes (so reuse is tested), and each axis was classified once.
    assert len(axes) < len(views)
    assert calls["seen"] == len(axes)
    assert sorted(calls["axes"]) == sorted(axes)
