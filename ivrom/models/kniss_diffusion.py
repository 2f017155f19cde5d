"""``kniss-diffusion``: Kniss et al. 2003's light pass with transport theory's corrections, in
place of IVROM's indirect term.

The multiply scattered light is swept forward along the light and blurred over a cone as in
``kniss``, but attenuated with diffusion's ``σ_eff = √(3 σ_a σ_t′)``, ``σ_t′ = σ_a + σ_s(1 − g)``
(Ishimaru 1978), and emitted isotropically: after ``n`` scattering events the light's mean
cosine is ``gⁿ`` (:func:`ivrom.kniss_diffusion.kniss_diffusion_light_volume`, docs/models.md).
"""

from __future__ import annotations

import numpy as np

from ivrom.models import kniss
from ivrom.models.model import Model, per_unit_phase

# The same cone as kniss's (its own key, kniss_diffusion_cone_deg): one definition of θ.
CONE_DEG = kniss.CONE_DEG


def light_field(prepared, scene, d_v):
    """The swept, isotropically emitted light ``J`` per unit ``L_g = E p(θ)`` for the view
    ``d_v`` (the renderer scales every model by ``E p(θ)``; ``J`` holds its own phase).

    Kniss et al. 2003, §4, with σ_eff (Ishimaru 1978, ch. 9).

    Parameters
    ----------
    prepared : ivrom.preparation.Prepared
    scene : ivrom.scene.Scene
    d_v : ndarray, shape (3,)
        The view's travel direction.

    Returns
    -------
    ndarray, shape (nz, ny, nx, 3), float32
        On the prepared volume's grid (the refined one at ``ivrom.refine > 1``).
    """
    # Deferred: the scene format imports this module, and must not load the renderer.
    from ivrom.kniss_diffusion import KnissDiffusionSettings, kniss_diffusion_light_volume

    g = scene.phase.asymmetry
    cone = float(scene.ivrom.kniss_diffusion_cone_deg)

    def sweep():
        c = prepared.voxels()
        return kniss_diffusion_light_volume(
            c.sigma_t,
            c.albedo,
            scene.light_direction,
            g,
            prepared.geometry.spacing_zyx,
            KnissDiffusionSettings(cone_deg=cone),
            refine=prepared.refine,
        )

    key = ("kniss-diffusion-sweep", tuple(np.round(scene.light_direction, 12)), g, cone)
    return per_unit_phase(prepared, scene, d_v, key, sweep)


def indirect_bound(scene, cos_theta: float) -> float:
    """Its most radiance in units of ``B = max(E) p(θ) max(albedo)``: ``1 / (4π p(θ))``. The
    swept light and the beam together never exceed what came in (each half step moves at most
    what the beam loses into ``J`` and ``σ_eff ≥ 0`` only removes; the cone blur averages), so
    ``J ≤ 1/(4π)`` per unit irradiance, emitted with at most the ray's opacity."""
    from ivrom.phase import phase_value

    return 1.0 / (4.0 * np.pi * phase_value(scene.phase.type, scene.phase.g, cos_theta))


MODEL = Model(
    name="kniss-diffusion",
    description="Kniss et al. 2003's light pass with diffusion's attenuation and an isotropic "
    "phase instead of IVROM's indirect term",
    citation="Kniss et al. 2003, §4; Ishimaru 1978, ch. 9",
    subject="Kniss et al.'s light pass, corrected",
    indirect_model=True,
    fused=True,
    settings=(CONE_DEG,),
    light_field=light_field,
    indirect_bound=indirect_bound,
    # The field is handed over per unit p(θ), which the view sets (the sweep is per light).
    view_dependent=True,
)
