"""Named transfer-function presets for CT (Hounsfield units) and MRI (volume percentiles).

A scene selects one with ``transfer.preset = "ct-head"``; it replaces ``values``, ``sigma_t`` and
``albedo`` (``sigma_i_ratio`` stays the scene's). :func:`resolve_transfer` is the one place this
happens, for both renderers.

The σ_t are in 1 / world unit for millimetre spacing (what NIfTI, NRRD and DICOM give) and are
display-oriented choices — thin enough that a 200 mm head stays translucent — not physical
tissue attenuation coefficients. CT control points: air −1000 HU, lung −500, fat −100, water 0,
soft tissue +40…+80, bone +400…+1000 and beyond (values past the ends clamp).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["PRESETS", "Preset", "preset_points", "resolve_transfer"]

_SKIN = (0.9, 0.6, 0.5)
_FAT = (0.95, 0.85, 0.55)
_SOFT = (0.85, 0.4, 0.35)
_BONE = (0.95, 0.93, 0.88)
_WHITE = (0.9, 0.9, 0.9)


@dataclass(frozen=True)
class Preset:
    """One preset; ``values`` are HU for CT, percentiles (0–100) of the volume for ``relative``."""

    name: str
    about: str
    values: tuple[float, ...]
    sigma_t: tuple[float, ...]
    albedo: tuple[tuple[float, float, float], ...]
    relative: bool = False


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "ct-head",
            "CT head: faint skin and soft tissue, translucent skull (HU)",
            (-1000.0, -500.0, -100.0, 0.0, 40.0, 80.0, 400.0, 1000.0, 2000.0),
            (0.0, 0.0, 0.0, 0.002, 0.01, 0.02, 0.1, 0.3, 0.5),
            (_SKIN, _SKIN, _FAT, _SOFT, _SOFT, _SOFT, _BONE, _BONE, _BONE),
        ),
        Preset(
            "ct-bone",
            "CT bone: soft tissue hidden, bone opaque-ish (HU)",
            (-1000.0, 150.0, 400.0, 1000.0, 2000.0),
            (0.0, 0.0, 0.15, 0.4, 0.6),
            (_BONE, _BONE, _BONE, _BONE, _BONE),
        ),
        Preset(
            "ct-soft-tissue",
            "CT soft tissue: fat and muscle/organs, bone dimmed (HU)",
            (-1000.0, -500.0, -100.0, 0.0, 40.0, 80.0, 300.0, 1000.0),
            (0.0, 0.0, 0.005, 0.01, 0.02, 0.04, 0.05, 0.05),
            (_SKIN, _SKIN, _FAT, _SOFT, _SOFT, _SOFT, _BONE, _BONE),
        ),
        Preset(
            "mri-t1",
            "MRI T1: from the volume's percentiles (background < p20; brightest tissue p99)",
            (0.0, 20.0, 50.0, 80.0, 95.0, 99.0),
            (0.0, 0.0, 0.01, 0.03, 0.06, 0.1),
            (_WHITE, _WHITE, _SOFT, _WHITE, _WHITE, _WHITE),
            relative=True,
        ),
    )
}


def preset_points(preset: Preset, v: np.ndarray | None = None) -> tuple[float, ...]:
    """The preset's control values: HU as given, or the volume's percentiles for ``relative``
    presets (nudged to be strictly ascending)."""
    if not preset.relative:
        return preset.values
    if v is None:
        raise ValueError(f"preset {preset.name} needs the volume")
    flat = np.asarray(v).ravel()
    step = max(1, flat.size // 4_000_000)  # a strided sample bounds the sort on big volumes
    q = np.percentile(flat[::step].astype(np.float64), preset.values)
    span = max(float(q[-1] - q[0]), 1e-6)
    out = [float(q[0])]
    for x in q[1:]:
        out.append(max(float(x), out[-1] + 1e-6 * span))
    return tuple(out)


def resolve_transfer(scene, v: np.ndarray | None = None):
    """The scene's effective :class:`~ivrom.scene.Transfer`: its own, or its preset's control
    points (``mri-t1`` computed from ``v``, default the scene's volume)."""
    t = scene.transfer
    if t.preset is None:
        return t
    p = PRESETS[t.preset]
    if not p.relative:
        return replace(t, values=p.values, sigma_t=p.sigma_t, albedo=p.albedo, preset=None)
    if v is None:
        from ivrom.volume import load_volume

        v = load_volume(scene)
    # Percentiles once per (read-only, cached) volume: prepare() resolves on every render.
    hit = _RELATIVE.get((id(v), p.name))
    if hit is None or hit[0] is not v:
        if len(_RELATIVE) > 8:
            _RELATIVE.clear()
        hit = _RELATIVE[(id(v), p.name)] = (v, preset_points(p, v))
    return replace(t, values=hit[1], sigma_t=p.sigma_t, albedo=p.albedo, preset=None)


_RELATIVE: dict[tuple[int, str], tuple[np.ndarray, tuple[float, ...]]] = {}
