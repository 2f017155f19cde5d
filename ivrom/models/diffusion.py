"""``diffusion``: Stam 1995's diffusion approximation solved on the grid, in place of IVROM's
indirect term.

The fluence ``φ`` of light scattered at least once solves ``−∇·(D∇φ) + σ_a φ = Q₀ − ∇·(3D Q₁)``
with ``D = 1/(3σ_t′)`` and the reduced intensity's sources, Milne's boundary at the medium's
surface (:func:`ivrom.diffusion.diffusion_fields`, once per light); its in-scattering
``σ_s φ/(4π)`` is light scattered two or more times, emitted isotropically as
``albedo · J · α`` (:func:`ivrom.diffusion.diffusion_emission`). The solve is a continuum
model's: a refined level solves the same equation on a finer grid, within its cell budget.
"""

from __future__ import annotations

import numpy as np

from ivrom.models.model import Model, Setting, per_unit_phase

MAX_CELLS = Setting(
    "max_cells",
    64**3,
    8,
    256**3,
    doc="The solve's budget in cells: a larger grid is block-averaged by the smallest integer "
    "factor that fits, solved there and upsampled trilinearly (docs/models.md).",
)


def light_field(prepared, scene, d_v):
    """The diffusion model's ``J`` (its isotropic emission, 1 / sr per unit irradiance) for the
    scene's light, solved once per light and settings, per unit ``L_g`` for the view ``d_v``
    (:func:`~ivrom.models.model.per_unit_phase`).

    Stam 1995, §3 (:func:`ivrom.diffusion.diffusion_light_volume`).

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
    from ivrom.diffusion import DiffusionSettings, diffusion_light_volume

    g = scene.phase.asymmetry
    max_cells = int(scene.ivrom.diffusion_max_cells)

    def solve():
        c = prepared.voxels()
        spacing = prepared.geometry.spacing_zyx
        settings = DiffusionSettings(max_cells=max_cells)
        return diffusion_light_volume(
            c.sigma_t, c.albedo, scene.light_direction, g, spacing, settings
        )[0]

    key = ("diffusion-solve", tuple(np.round(scene.light_direction, 12)), g, max_cells)
    return per_unit_phase(prepared, scene, d_v, key, solve)


def indirect_bound(scene, cos_theta: float) -> float:
    """Its most radiance in units of ``B = max(E) p(θ) max(albedo)``: ``1 / (π p(θ))``, from
    ``φ ≤ 4E``: where nothing is absorbed, the partial currents in and out of the lit face are
    both ``E`` and diffusion's fluence there is ``2 (J₊ + J₋) = 4E``, the most it reaches
    (absorption and leakage only lower it); ``J = φ / (4π)``, emitted with at most the ray's
    opacity. A bound for the solver's sanity (experiments/checks/stress.py), not a proof for every
    heterogeneous medium."""
    from ivrom.phase import phase_value

    return 1.0 / (np.pi * phase_value(scene.phase.type, scene.phase.g, cos_theta))


MODEL = Model(
    name="diffusion",
    description="Stam 1995's diffusion approximation on the grid instead of IVROM's indirect term",
    citation="Stam 1995, §3",
    subject="the diffusion approximation",
    indirect_model=True,
    fused=True,
    settings=(MAX_CELLS,),
    light_field=light_field,
    indirect_bound=indirect_bound,
    # The field is handed over per unit p(θ), which the view sets (the solve is per light).
    view_dependent=True,
)
