"""What a model is: :class:`Model`, its :class:`Setting` s and the ranges a fit searches.

A model is a frozen record, one per file of :mod:`ivrom.models`: its name, description and
citation, its settings (``[ivrom]`` keys that its own record parses and range-checks), what it
needs of the renderer, whether the fused engine renders it, and the hooks the NumPy engine calls
for its indirect term: a precomputed light field ``J`` (the light-volume pass of
:mod:`ivrom.forward_scattering`'s kind) and a per-view emission of the indirect term.

This module and the model files import nothing heavier than NumPy at module level: the scene
format (:mod:`ivrom.scene`) reads the settings from here, and ``ivrom scene`` loads no renderer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ivrom.errors import InputError

__all__ = ["FitRange", "Model", "Setting", "per_unit_phase"]

#: How a fit's unit interval maps onto a range (:class:`experiments.studies.calibrate.Parameter`).
SCALES = ("linear", "log", "log1p")


@dataclass(frozen=True)
class FitRange:
    """One scene key a fit of the model searches, and its range.

    Attributes
    ----------
    key : str
        ``TABLE.KEY`` as ``--set`` spells it.
    lower, upper : float
        The search range, in the key's units (inside the key's valid range).
    scale : str
        One of :data:`SCALES` (:class:`experiments.studies.calibrate.Parameter` says how each maps).
    """

    key: str
    lower: float
    upper: float
    scale: str = "linear"


@dataclass(frozen=True)
class Setting:
    """One setting of a model: the ``[ivrom]`` key ``<model>_<name>`` (``kniss_cone_deg``).

    Attributes
    ----------
    name : str
        The setting's name within its model (``cone_deg``).
    default : int or float
        Its value when the scene does not set it; its type is the key's (an ``int`` default
        makes an integer key).
    lower, upper : float
        The valid range, closed unless ``open_lower`` / ``open_upper``.
    unit : str
        Appended to the range in the error message (``degrees``).
    doc : str
        What it is, in a sentence (docs/scene-format.md and docs/tracking.md say it at length).
    fit : tuple of (float, float, str), optional
        ``(lower, upper, scale)``: the range ``ivrom heldout`` searches (:class:`FitRange`).
    """

    name: str
    default: int | float
    lower: float
    upper: float
    open_lower: bool = False
    open_upper: bool = False
    unit: str = ""
    doc: str = ""
    fit: tuple[float, float, str] | None = None

    def range_text(self) -> str:
        """The valid range as the error message states it: ``[0, 89] degrees``, ``1..16``."""
        if isinstance(self.default, int):
            return f"an integer in {int(self.lower)}..{int(self.upper)}"
        lo = "(" if self.open_lower else "["
        hi = ")" if self.open_upper else "]"
        unit = f" {self.unit}" if self.unit else ""
        return f"in {lo}{self.lower:g}, {self.upper:g}{hi}{unit}"

    def check(self, key: str, value: float) -> None:
        """Refuse ``value`` of the key ``ivrom.<key>`` outside the valid range.

        Raises
        ------
        InputError
            ``scene: ivrom.<key> must be in [lo, hi]`` (one line).
        """
        above = value > self.lower if self.open_lower else value >= self.lower
        below = value < self.upper if self.open_upper else value <= self.upper
        if not (above and below and math.isfinite(value)):
            raise InputError(f"scene: ivrom.{key} must be {self.range_text()}")


@dataclass(frozen=True)
class Model:
    """One optical model of the renderer (``--model``).

    Attributes
    ----------
    name : str
        ``--model``'s value and the registry's key.
    description : str
        One line: what it renders.
    citation : str
        Where its equations are from (``Li et al. 2008, eqs. (8)–(11), (16)–(18)``).
    subject : str
        How a sentence names its image (experiments/comparison/verdict.py), e.g. ``the oz octaves``.
    lit : bool
        It reads the direct light's optical depth (the light buffer or volume's shadow).
    shaded : bool
        Its direct colour is shaded by the gradient (eqs. 8–10): it needs gradients.
    indirect_buffer : bool
        It composites IVROM's blurred indirect buffer (eqs. 12–15, 19–20).
    indirect_model : bool
        It replaces IVROM's indirect term: no direct term, compared (like ``indirect``) with
        multiple − single scattering.
    fused : bool
        The fused engine renders it (else the NumPy engine always does).
    settings : tuple of Setting
        Its own ``[ivrom]`` keys, ``<name>_<setting>``.
    fit : tuple of FitRange
        The keys ``ivrom heldout`` fits beyond its settings' own ``fit`` ranges (those first).
    fit_fixed : tuple of str
        ``--set`` items every fit holds (``ivrom.indirect_post=false``).
    light_field : callable, optional
        ``light_field(prepared, scene, d_v) -> J``: the model's indirect light, precomputed per
        voxel of the prepared volume (``prepared.geometry.shape_zyx``: the refined grid at
        ``ivrom.refine > 1``) for the view ``d_v`` (unit travel direction, world),
        ``(nz, ny, nx, 3)`` float per unit ``L_g = E p(θ)`` (the render scales every model's
        image by ``L_g``: a field that carries its own angular factor divides by ``p(θ)``),
        emitted as ``albedo · J · α`` (Kniss et al. 2003's form). The render computes it
        through :meth:`ivrom.engine.Engine.light_field` once per light and settings (once per
        view as well where ``view_dependent``) and needs no light buffer.
    view_dependent : bool
        Its light field depends on ``d_v`` (else it is reused across views).
    emission : callable, optional
        ``emission(scene, d_v) -> IndirectEmission`` (:class:`ivrom.compositing.IndirectEmission`)
        for the view ``d_v``: the NumPy engine's per-voxel indirect colour and weight, where the
        model's indirect term is neither IVROM's buffer nor a light field.
    indirect_bound : callable, optional
        ``indirect_bound(scene, cos_theta) -> float``: the most its indirect term may give, in
        units of ``B`` (experiments/checks/stress.py); default 1 for a model with an indirect term.
    """

    name: str
    description: str
    citation: str
    subject: str
    lit: bool = False
    shaded: bool = False
    indirect_buffer: bool = False
    indirect_model: bool = False
    fused: bool = True
    settings: tuple[Setting, ...] = ()
    fit: tuple[FitRange, ...] = ()
    fit_fixed: tuple[str, ...] = ()
    light_field: Callable[[Any, Any, Any], Any] | None = None
    view_dependent: bool = False
    emission: Callable[[Any, Any], Any] | None = None
    indirect_bound: Callable[[Any, float], float] | None = None

    @property
    def direct(self) -> bool:
        """It composites a direct term (every model but the indirect models)."""
        return not self.indirect_model

    @property
    def has_indirect(self) -> bool:
        """It composites an indirect term of some form."""
        return self.indirect_buffer or self.light_field is not None or self.emission is not None

    def key(self, setting: Setting) -> str:
        """The ``[ivrom]`` key of one of its settings: ``kniss_cone_deg``."""
        return f"{self.name.replace('-', '_')}_{setting.name}"

    def values(self, ivrom) -> dict[str, int | float]:
        """Its settings' values in an :class:`ivrom.scene.IvromSettings`, by setting name."""
        return {s.name: getattr(ivrom, self.key(s)) for s in self.settings}

    def fit_ranges(self) -> tuple[FitRange, ...]:
        """What ``ivrom heldout`` fits: its settings' ``fit`` ranges, then :attr:`fit`."""
        own = tuple(
            FitRange(f"ivrom.{self.key(s)}", *s.fit) for s in self.settings if s.fit is not None
        )
        return own + self.fit

    def energy_factor(self, scene, cos_theta: float) -> float:
        """The most radiance it may give, in units of ``B = max(E) p(θ) max(albedo)``
        (experiments/checks/stress.py): its direct term's (1; 2 when shaded, eq. 8's
        ``p_D = |N·ω'| + |N·h|^n`` reaching 2) plus its indirect term's."""
        direct = 0.0
        if self.direct:
            direct = 2.0 if self.shaded and scene.ivrom.w_direct != 0 else 1.0
        if self.indirect_bound is not None:
            return direct + self.indirect_bound(scene, cos_theta)
        return direct + 1.0 if self.has_indirect else direct


def per_unit_phase(prepared, scene, d_v, key: tuple, solve: Callable[[], Any]):
    """A light field that holds its own phase (multiply scattered light emitted isotropically),
    handed over per unit ``L_g = E p(θ)`` for the view ``d_v``, as :attr:`Model.light_field`
    returns every field: ``solve()`` once per light under ``key`` in
    ``prepared.light_volumes``, divided by the view's ``p(θ)``.

    Returns
    -------
    ndarray, shape (nz, ny, nx, 3), float32
    """
    # Deferred: the scene format imports this module, and must not load the renderer.
    import numpy as np

    from ivrom.phase import cos_scattering_angle, phase_value

    J = prepared.light_volumes.get(key)
    if J is None:
        J = prepared.light_volumes[key] = solve()
    cos_theta = cos_scattering_angle(scene.light_direction, d_v)
    p = phase_value(scene.phase.type, scene.phase.g, cos_theta)
    return (J / np.float32(p)).astype(np.float32)
