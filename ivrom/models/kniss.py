"""``kniss``: Kniss et al. 2003's forward-scattered light, in place of IVROM's indirect term.

The light pass of half-angle slicing: a light field ``J`` (RGB) swept once along the light's own
principal axis, blurred over a cone and chromatically attenuated
(:func:`ivrom.forward_scattering.kniss_light_volume`), emitted as ``albedo · J · α``.
"""

from __future__ import annotations

from ivrom.models.model import Model, Setting

CONE_DEG = Setting(
    "cone_deg",
    30.0,
    0.0,
    89.0,
    unit="degrees",
    doc="The forward-scattering cone half-angle θ: the indirect buffer is blurred each slab "
    "over a disc of radius Δ tan θ (docs/rendering.md).",
    fit=(0.0, 89.0, "linear"),
)
FORWARD = Setting(
    "forward",
    1.0,
    0.0,
    1.0,
    doc="Fraction f of the light scattered out of the direct beam that stays in the forward "
    "cone: the buffer gains f σ_s and is attenuated by the chromatic σ_i = σ_t (1 − f ω) "
    "(1: all forward, σ_i the absorption σ_t (1 − ω)).",
    fit=(0.0, 1.0, "linear"),
)


def light_field(prepared, scene, d_v):
    """The forward-scattered light ``J`` per voxel, swept along the light's principal axis
    (whatever the view ``d_v``).

    Kniss et al. 2003 (reference :func:`ivrom.equations.kniss_indirect_light`).

    Parameters
    ----------
    prepared : ivrom.preparation.Prepared
    scene : ivrom.scene.Scene
    d_v : ndarray, shape (3,)
        The view's travel direction (unused: ``J`` is the light's alone).

    Returns
    -------
    ndarray, shape (nz, ny, nx, 3)
        ``J`` per unit irradiance, in ``ivrom.storage``'s dtype.
    """
    # Deferred: the scene format imports this module, and must not load the renderer.
    from ivrom.classification import STORAGE
    from ivrom.forward_scattering import kniss_light_volume
    from ivrom.shearwarp import factorize

    s = scene.ivrom
    fac_l = factorize(prepared.geometry, scene.light_direction)
    return kniss_light_volume(
        prepared.layout(fac_l.axis, s.storage),
        prepared.geometry,
        scene.light_direction,
        cone_deg=s.kniss_cone_deg,
        forward=s.kniss_forward,
        sample_spacing=s.sample_spacing,
        dtype=STORAGE[s.storage],
        refine=prepared.refine,
    )


MODEL = Model(
    name="kniss",
    description="Kniss et al. 2003's forward-scattered light instead of IVROM's indirect term",
    citation="Kniss et al. 2003, §4",
    subject="Kniss et al.'s forward-scattered light",
    indirect_model=True,
    fused=True,
    settings=(CONE_DEG, FORWARD),
    light_field=light_field,
)
