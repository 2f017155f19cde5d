"""The transport-grounded indirect models (``diffusion``, ``kniss-diffusion``, and
``diffusion`` with its first-order emission, ``diffusion-p1``, rendered unregistered) measured
beside ``indirect``, ``kniss`` and ``oz``: the semi-infinite slab's multiple-only reflectance
against Chandrasekhar's H-function law, and the ``spheres`` and phantom scenes against
Mitsuba's multiple-only estimator (docs/models.md).

Each new model's field ``J`` (``ivrom.diffusion``, ``ivrom.kniss_diffusion``) is a light field
(:attr:`~ivrom.models.Model.light_field`): the view reads it per voxel and emits
``albedo · J · α_v``, then :func:`ivrom.render` scales the image by ``E p(θ)``. The fields hold
their own (isotropic) phase, so the records hand over ``J / p(θ)`` (``p(θ)`` one number for a
directional light and an orthographic view): the image is exactly ``E · Σ albedo · J · α_v · T_v``.

    python -m experiments.checks.transport_models [--out models.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from experiments.checks import slab_law
from experiments.checks.slab_law import semi_infinite_multiple_only
from ivrom.models import REGISTRY, get_model
from ivrom.models.model import per_unit_phase

__all__ = [
    "NEW_MODELS",
    "UNREGISTERED",
    "field",
    "phantom_variants",
    "record",
    "render_field",
    "scene_scores",
    "slab_growth",
    "summary",
]

NEW_MODELS = ("diffusion", "diffusion-p1", "kniss-diffusion")
OLD_MODELS = ("indirect", "kniss", "oz")

#: The slab of :data:`experiments.checks.slab_law.SLAB_SETTINGS` (160 voxels, optical depth 40
#: deep), 8 world units per voxel sideways instead of 1: 48 mean free paths wide. Diffusion, unlike
#: IVROM's models, carries light sideways: at albedo 0.99 its diffusion length
#: ``1/σ_eff`` is 5.8 mean free paths, and the box's sides must lie ≥ 4 of them from the
#: centre for the centre to see an infinitely wide medium (within e^{−4}).
SLAB_SETTINGS = (*slab_law.SLAB_SETTINGS, "volume.spacing=[1.0, 8.0, 8.0]")


def _p1_light_field(prepared, scene, d_v):
    """``diffusion`` with its first-order emission towards ``d_v``
    (:func:`ivrom.diffusion.diffusion_emission`), per unit ``L_g`` like every light field."""
    from ivrom.diffusion import diffusion_light_volume

    g = scene.phase.asymmetry

    def solve():
        c = prepared.voxels()
        spacing = prepared.geometry.spacing_zyx
        return diffusion_light_volume(
            c.sigma_t, c.albedo, scene.light_direction, g, spacing, d_v=d_v
        )[0]

    light, view = (tuple(np.round(d, 12)) for d in (scene.light_direction, d_v))
    return per_unit_phase(prepared, scene, d_v, ("diffusion-p1", light, view, g), solve)


#: The measured variants that are not registered models, as records rendered unregistered.
UNREGISTERED = {
    "diffusion-p1": dataclasses.replace(
        REGISTRY["diffusion"], name="diffusion-p1", light_field=_p1_light_field
    )
}


def record(model: str):
    """The model record measured as ``model``: a registered one or :data:`UNREGISTERED`'s."""
    return UNREGISTERED.get(model) or get_model(model)


def field(scene, prepared, model: str) -> tuple[np.ndarray, float]:
    """A light-field model's ``J[z, y, x, 3]`` for a prepared scene (1 / sr per unit
    irradiance, its phase in it: the record's field times ``p(θ)``) and the seconds it took."""
    from ivrom.phase import cos_scattering_angle, phase_value

    d_v = scene.view(prepared.geometry).d_v
    p = phase_value(
        scene.phase.type, scene.phase.g, cos_scattering_angle(scene.light_direction, d_v)
    )
    prepared.light_volumes.clear()
    t0 = time.perf_counter()
    J = record(model).light_field(prepared, scene, d_v) * np.float32(p)
    return J, time.perf_counter() - t0


def _image(scene, model: str) -> tuple[np.ndarray, float]:
    """The model's indirect image and the seconds of its render, its light (or field) computed
    anew: prepare() is cached by volume, its light volumes too."""
    from ivrom import render
    from ivrom.preparation import prepare

    prepared = prepare(scene)
    prepared.light_volumes.clear()
    t0 = time.perf_counter()
    r = render(scene, record(model), prepared=prepared)
    seconds = time.perf_counter() - t0
    prepared.light_volumes.clear()
    return r.indirect, seconds


def render_field(scene, model: str) -> tuple[np.ndarray, float]:
    """:func:`_image` (the name the measurement path's test reads)."""
    return _image(scene, model)


def slab_growth(models, omegas=(0.5, 0.7, 0.9, 0.95, 0.99)) -> dict:
    """Each model's head-on reflectance of the wide semi-infinite slab (:data:`SLAB_SETTINGS`,
    whole image, red channel) over the H-function law's multiple-only radiance, per albedo,
    and its growth from the first albedo to the last beside the law's."""
    from ivrom import load_scene

    out: dict = {}
    for model in models:
        ratios = {}
        for omega in omegas:
            a = f"[{omega}, {omega}, {omega}]"
            scene = load_scene("slab", [*SLAB_SETTINGS, f"transfer.albedo=[{a}, {a}]"])
            img, _ = _image(scene, model)
            got = float(np.mean(img[..., 0], dtype=np.float64))
            ratios[f"{omega:g}"] = got / semi_infinite_multiple_only(omega)
        first, last = f"{omegas[0]:g}", f"{omegas[-1]:g}"
        law = semi_infinite_multiple_only(omegas[-1]) / semi_infinite_multiple_only(omegas[0])
        out[model] = {
            "ratio": ratios,
            "growth": law * ratios[last] / ratios[first],
            "law_growth": law,
        }
    return out


#: The ``spheres`` scene (two balls of albedo 0.6 and 0.95, lit out of the view plane) and
#: three variants: forward-scattering, lit from behind the balls (the light travels towards the
#: camera), and both balls near-white.
SPHERES_VARIANTS = {
    "spheres": (),
    "spheres g=0.7": ("phase.type='hg'", "phase.g=0.7"),
    "spheres from behind": ("light.direction=[0.45, 0.55, 0.7]",),
    "spheres albedo 0.99": (
        "transfer.albedo=[[0.99, 0.99, 0.99], [0.99, 0.99, 0.99], [0.99, 0.99, 0.99]]",
    ),
}

#: The tracking study's phantom (experiments/sweeps/tracking.toml: 32³, 48², seen from above)
#: lit at 90°, grey albedo 0.5 / 0.9 / 0.99 × its σ_t control points ×0.25 / ×1 / ×4.
PHANTOM_SIGMA_T = (0.0, 0.0, 0.02, 0.02, 0.12, 0.2, 0.4)


def phantom_variants() -> dict[str, tuple[str, ...]]:
    """:data:`PHANTOM_SIGMA_T`'s grid of phantom scenes, by name."""
    out = {}
    for omega in (0.5, 0.9, 0.99):
        for scale in (0.25, 1.0, 4.0):
            grey = f"[{omega}, {omega}, {omega}]"
            sigma = ", ".join(f"{scale * x:g}" for x in PHANTOM_SIGMA_T)
            out[f"phantom albedo {omega:g} sigma x{scale:g}"] = (
                "volume.shape=[32, 32, 32]",
                "camera.width=48",
                "camera.height=48",
                "light.direction=[1.0, 0.0, 0.0]",
                f"transfer.albedo=[{', '.join([grey] * 7)}]",
                f"transfer.sigma_t=[{sigma}]",
            )
    return out


def scene_scores(models, base: str, variants: dict, spp: int, passes: int) -> dict:
    """Per variant of scene ``base`` and model: the energy ratio (``Σ model / Σ reference``,
    all pixels and channels; pixels outside the medium are black in both), the per-pixel
    correlation of luminance against Mitsuba's multiple-only image, and the model's seconds;
    with the reference's energy and its relative standard error."""
    from ivrom import load_scene
    from reference import ReferenceSettings, render_reference

    lum = np.array([0.2126, 0.7152, 0.0722])
    out: dict = {}
    for name, overrides in variants.items():
        scene = load_scene(base, list(overrides))
        ref = render_reference(scene, ReferenceSettings(spp=spp, passes=passes), progress=False)
        reference = np.asarray(ref.mean["multiple_only"], dtype=np.float64)
        stderr = np.asarray(ref.stderr["multiple_only"], dtype=np.float64)
        ref_y = reference @ lum
        row = {
            "reference_energy": float(reference.sum()),
            "reference_energy_rel_stderr": float(np.sqrt(np.sum(stderr**2)) / reference.sum()),
        }
        for model in models:
            img, seconds = _image(scene, model)
            y = img.astype(np.float64) @ lum
            row[model] = {
                "energy_ratio": float(img.sum() / reference.sum()),
                "r": float(np.corrcoef(y.ravel(), ref_y.ravel())[0, 1]),
                "seconds": seconds,
            }
        out[name] = row
    return out


def summary(models, rows: dict) -> dict:
    """Per model over ``rows`` (:func:`scene_scores`' values): the log slope of ln E_model on
    ln E_reference, the median energy ratio and its range, and the median per-pixel r."""
    out = {}
    for model in models:
        e_ref = np.array([row["reference_energy"] for row in rows.values()])
        ratio = np.array([row[model]["energy_ratio"] for row in rows.values()])
        r = np.array([row[model]["r"] for row in rows.values()])
        slope = float(np.polyfit(np.log(e_ref), np.log(e_ref * ratio), 1)[0])
        out[model] = {
            "log_slope": slope,
            "median_ratio": float(np.median(ratio)),
            "min_ratio": float(ratio.min()),
            "max_ratio": float(ratio.max()),
            "median_r": float(np.median(r)),
        }
    return out


def costs(models, repeats: int = 3) -> dict:
    """Seconds per model on the ``spheres`` scene (32³, 48², one thread), best of ``repeats``,
    each render with its light (and, for the new models, its field) computed anew; the new
    models' seconds split into their field and the render through the ``kniss`` path."""
    from ivrom import load_scene

    scene = load_scene("spheres", ["ivrom.threads=1"])
    for model in models:  # the first renders' imports and kernels, outside the timings
        _image(scene, model)
    out = {}
    for model in models:
        out[model] = min(_image(scene, model)[1] for _ in range(repeats))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the results as JSON here")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--passes", type=int, default=8)
    args = ap.parse_args(argv)
    models = (*OLD_MODELS, *NEW_MODELS)
    result = {
        "slab": slab_growth(models),
        "spheres": scene_scores(models, "spheres", SPHERES_VARIANTS, args.spp, args.passes),
        "phantom": scene_scores(models, "phantom", phantom_variants(), args.spp, args.passes),
        "seconds": costs(models),
    }
    result["summary"] = {
        "spheres": summary(models, result["spheres"]),
        "phantom": summary(models, result["phantom"]),
        "all": summary(models, {**result["spheres"], **result["phantom"]}),
    }
    text = json.dumps(result, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
