"""The scene format both renderers read: TOML in, frozen dataclasses out.

Config is parsed here, at the edge; everything downstream takes a :class:`Scene`. Unknown tables
or keys, wrong types and impossible values raise :class:`~ivrom.errors.InputError` naming the key.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import tomllib
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields, make_dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ivrom.errors import InputError
from ivrom.fingerprint import volume_digest
from ivrom.formats import raw_bytes
from ivrom.frames import LENGTH_RANGE as _LENGTH_RANGE
from ivrom.frames import (
    VolumeGeometry,
    camera_frame,
    check_spacing,
    make_view,
    view_direction,
)
from ivrom.models import REGISTRY
from ivrom.transfer import Transfer

__all__ = [
    "Camera",
    "IvromSettings",
    "Light",
    "Phase",
    "ReferenceTable",
    "Scene",
    "Transfer",
    "VolumeSpec",
    "builtin_scenes",
    "flat_key",
    "load_scene",
    "parse_override",
    "scene_from_dict",
]

_MAX_PIXELS_PER_AXIS = 16384
#: Float32's largest finite value: the renderers compute in float32, so every number of a scene
#: must fit it (docs/scene-format.md, "Numbers that fit").
_F32_MAX = float(np.finfo(np.float32).max)
#: What a product the renderers form from scene values may reach (radiance bound, transfer
#: slopes, transfer values): eight orders of magnitude below float32's limit, room for the sums
#: and the few factors (≤ 3 for the models, √3 · 4 for an oblique sample) applied on top.
_HEADROOM = 1e30
#: Factors on w_D and w_I: beyond this every voxel saturates at 1 (they are clipped) and their
#: ratio to a small gradient peak would overflow float32.
_MAX_WEIGHT = 1e6
#: Control points of one transfer function: far beyond any preset (they have a few dozen) or a
#: measured table, and few enough that parsing, checking and the tables stay well under a second.
MAX_TRANSFER_POINTS = 4096
#: A scene file's size: a TOML of the longest transfer function is about 0.2 MB.
MAX_SCENE_BYTES = 1 << 20
#: ivrom.refine: the level of :mod:`ivrom.refinement` (m³ the voxels).
_MAX_REFINE = 9
#: The reference needs this many passes for its standard errors; equals
#: ``reference.settings.MIN_PASSES`` (a test checks), kept here so the scene format does not
#: import the reference.
_MIN_REFERENCE_PASSES = 4
#: ... and at most this many (``reference.settings.MAX_PASSES``).
_MAX_REFERENCE_PASSES = 1 << 16


@dataclass(frozen=True)
class VolumeSpec:
    """``[volume]``: where the scalar field comes from.

    ``source`` is a built-in generator name or a path (resolved against ``base_dir``, the folder
    of the scene file): ``.npy``/``.npz``, NIfTI ``.nii``/``.nii.gz``, NRRD ``.nrrd``/``.nhdr``,
    headerless ``.raw`` or a DICOM series directory (:mod:`ivrom.formats`); ``shape``
    ``[z, y, x]`` applies to generators and ``.raw`` files only; ``spacing`` is ``[z, y, x]`` in
    world units per voxel, ``None`` (omitted) meaning the file's own spacing, else 1
    (:func:`ivrom.volume.volume_spacing`); ``dtype`` is a ``.raw`` file's NumPy dtype
    (``"uint16"``, ``"<i2"``, ``"float32"``).
    """

    source: str = "phantom"
    shape: tuple[int, int, int] = (64, 64, 64)
    spacing: tuple[float, float, float] | None = None
    dtype: str | None = None


@dataclass(frozen=True)
class Light:
    """``[light]``: one directional light; ``direction`` is the unit *travel* direction."""

    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    irradiance: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Camera:
    """``[camera]``: orthographic; ``direction`` (ray travel) overrides the paper's angles."""

    alpha_deg: float = 0.0
    beta_deg: float = 0.0
    direction: tuple[float, float, float] | None = None
    width: int = 128
    height: int = 128
    extent: float = 0.0


@dataclass(frozen=True)
class Phase:
    """``[phase]``: ``isotropic`` or Henyey–Greenstein ``hg`` with asymmetry ``g``."""

    type: str = "isotropic"
    g: float = 0.0

    @property
    def asymmetry(self) -> float:
        """The mean cosine of scattering: ``g`` for ``hg``, 0 for ``isotropic``."""
        return float(self.g) if self.type == "hg" else 0.0


@dataclass(frozen=True)
class _IvromBase:
    """``[ivrom]``: the optical model's parameters and the Shear-Warp's quality knobs.

    :class:`IvromSettings` adds each model's own settings after these (:mod:`ivrom.models`,
    ``<model>_<setting>``: the ``kniss`` model's ``kniss_cone_deg``, ``kniss_forward``; the
    ``oz`` model's ``oz_octaves``, ``oz_a``, ``oz_b``, ``oz_c``), declared, documented and
    range-checked by the model's record; a scene may also give them as the table
    ``[ivrom.<model>]`` (:func:`_model_tables`).

    Attributes
    ----------
    w_direct, w_indirect : float
        Factors on ``w_D ∝ |∇v| / max|∇v|`` and ``w_I ∝ v / max v`` (docs/design.md §6); 0 turns the
        surface or the indirect scattering off.
    specular_exponent : float
        ``n`` of eq. (8).
    light_mode : str
        ``interleaved`` (per-slice light buffer), ``volume`` (light volume along the light's own
        principal axis) or ``auto``.
    shadow : str
        ``exact``: the light's attenuation integrated inside each slab (docs/design.md §2);
        ``paper``: eq. (16) as printed, lighting the slab with the light before it.
    indirect_post : bool
        Eq. (20) as printed multiplies by both ``I_post`` and ``I_a``; ``False`` drops ``I_post``.
    sample_spacing : float
        Distance between samples along the principal axis, in voxels (1 = one per slice).
    early_termination : float
        A ray stops once its transmittance falls below this; the light it then misses is at most
        this fraction of what an opaque emitter of the brightest colour would give.
    storage : str
        ``float32`` or ``float16``: the dtype of the classified channels laid out per principal
        axis (float16 halves their memory and costs ~1e-3 relative precision; arithmetic stays
        float32).
    intermediate_scale : float
        Resolution of the intermediate image in the slice plane, ``1/m`` for an integer ``m``:
        ``0.5`` composites ``2 × 2`` block means of the voxels (a quality knob: faster, blurrier).
    threads : int
        Worker threads over row bands of the intermediate image; 0 = ``os.cpu_count()`` (capped
        at 8). The image does not depend on it.
    engine : str
        ``fused``: compiled loops, one call a frame, that decode (or classify), shade and
        composite in one pass (:mod:`ivrom.fused`); ``numpy``: whole-window array passes over
        classified layouts (:mod:`ivrom.compositing`). The same image to float32 rounding (with
        ``normals = "exact"``); ``intermediate_scale`` below 1 always uses ``numpy``.
    normals : str
        The fused engine's shading: ``quantized`` (the volume classified once per principal
        axis, each voxel's normal a 16-bit code shaded from a per-view table: at most 0.55°
        of normal, relMSE ≤ 1e-4 of the image) or ``exact`` (normals from the scalar values in
        every frame, as the ``numpy`` engine; the engines then agree to float32 rounding).
    refine : int
        Refinement level ``m ≥ 1`` of every discretization together (:mod:`ivrom.refinement`):
        the medium resampled ``m×`` finer on the field Mitsuba interpolates, slabs ``1/m`` as
        thick, an ``m×`` finer image box-filtered into each pixel. Cost ≈ ``m³``; levels above 1
        render with the ``numpy`` engine. ``ivrom converge`` compares the levels.
    """

    w_direct: float = 1.0
    w_indirect: float = 1.0
    specular_exponent: float = 20.0
    light_mode: str = "auto"
    shadow: str = "exact"
    indirect_post: bool = True
    sample_spacing: float = 1.0
    early_termination: float = 1e-5
    storage: str = "float32"
    intermediate_scale: float = 1.0
    threads: int = 0
    engine: str = "fused"
    normals: str = "quantized"
    refine: int = 1


def _model_fields() -> list[tuple[str, type, Any]]:
    """The registered models' settings as ``[ivrom]`` fields ``(key, type, field)``, in the
    registry's order and each model's."""
    return [
        (m.key(st), type(st.default), field(default=st.default))
        for m in REGISTRY.values()
        for st in m.settings
    ]


IvromSettings = make_dataclass(
    "IvromSettings",
    _model_fields(),
    bases=(_IvromBase,),
    frozen=True,
    namespace={"__doc__": _IvromBase.__doc__, "__module__": __name__},
)


@dataclass(frozen=True)
class ReferenceTable:
    """``[reference]``: the Mitsuba reference's estimator settings for this scene.

    ``reference.ReferenceSettings.from_scene`` turns them into the reference's settings object,
    whose other fields have no place in a scene; these defaults are that object's defaults too.
    ``ivrom reference`` and ``ivrom compare`` take them as the defaults of ``--spp``, ``--passes``
    and ``--seed`` (``ivrom reference`` also of ``--max-depth``; ``ivrom calibrate`` fits the
    unbounded estimator and refuses a cap); sweeps vary them as ``reference.spp`` and so on.
    They do not enter the reference scene's hash (the cache hashes the estimator settings on
    their own).

    Attributes
    ----------
    spp : int
        Samples per pixel in total, over all passes (at least ``passes``).
    passes : int
        Independent passes with distinct seeds, at least 4 (the standard errors need them).
    seed : int
        Base seed, non-negative.
    max_depth : int
        Path depth of the multiple-scattering estimator: −1 unbounded, or a cap ≥ 2.
    """

    spp: int = 1024
    passes: int = 8
    seed: int = 0
    max_depth: int = -1


@dataclass(frozen=True)
class Scene:
    """A whole scene: the medium, its classification, light, camera, phase and IVROM settings."""

    volume: VolumeSpec = VolumeSpec()
    transfer: Transfer = field(default_factory=Transfer)
    light: Light = Light()
    camera: Camera = Camera()
    phase: Phase = Phase()
    ivrom: IvromSettings = field(default_factory=IvromSettings)
    reference: ReferenceTable = ReferenceTable()
    name: str = "scene"
    base_dir: str = "."

    # -- derived -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The scene's tables as plain TOML-ready data (no ``name`` or ``base_dir``)."""
        out: dict[str, Any] = {}
        for table in _TABLES:
            data = asdict(getattr(self, table))
            out[table] = {k: _plain(v) for k, v in data.items() if v is not None}
        return out

    def to_toml(self) -> str:
        """The full scene as TOML, every key spelled out, loadable by :func:`load_scene`."""
        return tomli_w.dumps(self.to_dict())

    def content_hash(self, omit: tuple[str, ...] = ()) -> str:
        """SHA-256 (hex, 16 chars) of the canonical TOML plus, for a volume file, every byte the
        volume is read from (:func:`ivrom.fingerprint.volume_digest`: a detached NRRD's data
        file and every file of a DICOM folder included).

        ``omit``: top-level tables left out of the TOML hashed (the reference's key leaves out
        ``ivrom``, so that a new IVROM setting does not move every reference's key)."""
        table = {k: v for k, v in self.to_dict().items() if k not in omit}
        # A file name's undecodable bytes (surrogate escapes) hash as the bytes they stand for.
        h = hashlib.sha256(tomli_w.dumps(table).encode("utf-8", "surrogateescape"))
        path = self.volume_path()
        if path is not None:
            h.update(volume_digest(path, self._raw_bytes()).encode())
        return h.hexdigest()[:16]

    def _raw_bytes(self) -> int | None:
        """A ``.raw`` volume's expected size in bytes (``None``: not a ``.raw``, or no valid
        dtype yet: the reader says why)."""
        path = self.volume_path()
        if path is None or path.suffix.lower() != ".raw":
            return None
        return raw_bytes(self.volume.dtype, self.volume.shape)

    def volume_path(self) -> Path | None:
        """The volume file, or ``None`` for a built-in generator."""
        from ivrom.volume import GENERATORS

        if self.volume.source in GENERATORS:
            return None
        p = Path(self.volume.source).expanduser()
        if not p.is_absolute():
            candidate = Path(self.base_dir) / p
            p = candidate if candidate.exists() or not p.exists() else p
        return p

    @property
    def light_direction(self) -> np.ndarray:
        """Unit travel direction of the light, world ``(x, y, z)``."""
        return _unit(self.light.direction)

    @property
    def view_direction(self) -> np.ndarray:
        """Unit direction the camera rays travel, world ``(x, y, z)``."""
        if self.camera.direction is not None:
            return _unit(self.camera.direction)
        return view_direction(self.camera.alpha_deg, self.camera.beta_deg)

    @property
    def view_up(self) -> np.ndarray:
        """The camera's up vector for the angle form (:func:`~ivrom.frames.camera_frame`)."""
        return camera_frame(self.camera.alpha_deg, self.camera.beta_deg)[1]

    def geometry(self, shape_zyx: tuple[int, int, int] | None = None) -> VolumeGeometry:
        """Box geometry for a volume of ``shape_zyx`` (default: the generator's shape)."""
        from ivrom.volume import volume_spacing

        shape = tuple(shape_zyx) if shape_zyx is not None else self.volume.shape
        return VolumeGeometry(shape_zyx=shape, spacing_zyx=volume_spacing(self))

    def view(self, geometry: VolumeGeometry):
        """The camera's :class:`~ivrom.frames.View`; extent 0 means the bounding-sphere diameter."""
        extent = self.camera.extent if self.camera.extent > 0 else 2.0 * geometry.radius
        up = None if self.camera.direction is not None else self.view_up
        return make_view(self.view_direction, self.camera.width, self.camera.height, extent, up)

    def with_overrides(self, overrides: Iterable[str]) -> Scene:
        """A copy with ``KEY=VALUE`` overrides applied (dotted TOML keys)."""
        raw = self.to_dict()
        for item in overrides:
            _apply_override(raw, item)
        return scene_from_dict(raw, name=self.name, base_dir=self.base_dir)

    def replace(self, **tables: Any) -> Scene:
        """``dataclasses.replace`` on tables, e.g. ``scene.replace(ivrom=...)``."""
        return replace(self, **tables)


_TABLES: dict[str, type] = {
    "volume": VolumeSpec,
    "transfer": Transfer,
    "light": Light,
    "camera": Camera,
    "phase": Phase,
    "ivrom": IvromSettings,
    "reference": ReferenceTable,
}

_CHOICES = {
    ("phase", "type"): ("isotropic", "hg"),
    ("ivrom", "light_mode"): ("auto", "interleaved", "volume"),
    ("ivrom", "shadow"): ("exact", "paper"),
    ("ivrom", "storage"): ("float32", "float16"),
    ("ivrom", "engine"): ("fused", "numpy"),
    ("ivrom", "normals"): ("quantized", "exact"),
}


def _unit(d) -> np.ndarray:
    """``d / |d|``, scaled by its largest component first, so that neither a huge (1e308) nor a
    tiny (subnormal) vector overflows or loses its direction in the norm."""
    d = np.asarray(d, dtype=float)
    d = d / np.max(np.abs(d))
    return d / np.linalg.norm(d)


def _hg_peak(g: float) -> float:
    """The largest value of the phase function in 1/sr: ``1/(4π)`` isotropic, Henyey–Greenstein's
    ``(1 + |g|) / (4π (1 − |g|)²)`` at θ = 0 (g > 0) or π (g < 0)."""
    return (1.0 + abs(g)) / (4.0 * math.pi * (1.0 - abs(g)) ** 2)


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


# -- parsing -------------------------------------------------------------------------------------
def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"scene: {key} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise InputError(f"scene: {key} must be finite, got {v!r}")
    if abs(v) > _F32_MAX:
        raise InputError(f"scene: {key} = {v!r} does not fit float32 (|x| ≤ {_F32_MAX:.4g})")
    return float(v)


def _integer(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(f"scene: {key} must be an integer, got {v!r}")
    return int(v)


def _vector(key: str, v: Any, n: int | None) -> tuple[float, ...]:
    if not isinstance(v, list | tuple):
        raise InputError(f"scene: {key} must be a list of numbers, got {v!r}")
    if n is not None and len(v) != n:
        raise InputError(f"scene: {key} must have {n} entries, got {len(v)}")
    return tuple(_number(f"{key}[{i}]", x) for i, x in enumerate(v))


def _convert(table: str, key: str, default: Any, v: Any) -> Any:
    name = f"{table}.{key}"
    if table == "transfer" and isinstance(v, list | tuple) and len(v) > MAX_TRANSFER_POINTS:
        raise InputError(
            f"scene: {name} has {len(v)} entries, more than the {MAX_TRANSFER_POINTS} control "
            "points a transfer function may have"
        )
    if (table, key) in (("camera", "direction"), ("volume", "spacing")):
        return _vector(name, v, 3)
    if (table, key) in (("volume", "dtype"), ("transfer", "preset")):
        if not isinstance(v, str):
            raise InputError(f"scene: {name} must be a string, got {v!r}")
        return v or None
    if (table, key) == ("transfer", "albedo"):
        if not isinstance(v, list | tuple):
            raise InputError(f"scene: {name} must be a list of [r, g, b] triples")
        return tuple(_vector(f"{name}[{i}]", x, 3) for i, x in enumerate(v))
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise InputError(f"scene: {name} must be true or false, got {v!r}")
        return v
    if isinstance(default, str):
        if not isinstance(v, str):
            raise InputError(f"scene: {name} must be a string, got {v!r}")
        choices = _CHOICES.get((table, key))
        if choices and v not in choices:
            raise InputError(f"scene: {name} must be one of {', '.join(choices)}, got {v!r}")
        return v
    if isinstance(default, int):
        return _integer(name, v)
    if isinstance(default, float):
        return _number(name, v)
    if isinstance(default, tuple):
        n = None if table == "transfer" else len(default)
        if isinstance(default[0], int) and not isinstance(default[0], bool):
            if not isinstance(v, list | tuple) or (n is not None and len(v) != n):
                raise InputError(f"scene: {name} must be a list of {n} integers, got {v!r}")
            return tuple(_integer(f"{name}[{i}]", x) for i, x in enumerate(v))
        return _vector(name, v, n)
    raise AssertionError(f"no converter for {name}")  # pragma: no cover


def _model_tables(raw: dict[str, Any]) -> dict[str, Any]:
    """``[ivrom]`` with each ``[ivrom.<model>]`` table (``[ivrom.kniss] cone_deg = 10``) read as
    its flat keys (``kniss_cone_deg = 10``), the form every scene is written in.

    Raises
    ------
    InputError
        A table's key is not one of the model's settings, or a setting is given both ways.
    """
    out = {k: v for k, v in raw.items() if not (k in REGISTRY and isinstance(v, dict))}
    for name, sub in raw.items():
        if name not in out:
            for key, value in sub.items():
                try:
                    flat = _model_setting_key(name, key)
                except InputError as e:
                    raise InputError(f"scene: {e}") from None
                if flat in out:
                    raise InputError(
                        f"scene: ivrom.{flat} is set twice (also as ivrom.{name}.{key})"
                    )
                out[flat] = value
    return out


def _build_table(table: str, raw: Any) -> Any:
    cls = _TABLES[table]
    if not isinstance(raw, dict):
        raise InputError(f"scene: [{table}] must be a table")
    if table == "ivrom":
        raw = _model_tables(raw)
    defaults = cls()
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise InputError(
            f"scene: unknown key {table}.{unknown[0]}{_key_suggestion(table, unknown[0])}"
        )
    values = {}
    for f in fields(cls):
        if f.name in raw:
            values[f.name] = _convert(table, f.name, getattr(defaults, f.name), raw[f.name])
    return cls(**values)


def _validate(s: Scene) -> None:
    v = s.volume
    if any(n <= 0 for n in v.shape):
        raise InputError(f"scene: volume.shape must be positive, got {list(v.shape)}")
    if v.spacing is not None:
        check_spacing(v.spacing, "scene: volume.spacing")
    t = s.transfer
    n = len(t.values)
    if n < 1:
        raise InputError("scene: transfer.values needs at least one control point")
    if any(b <= a for a, b in zip(t.values, t.values[1:], strict=False)):
        raise InputError("scene: transfer.values must be strictly ascending")
    if any(abs(x) > _HEADROOM for x in t.values):
        raise InputError(f"scene: transfer.values must lie in [-{_HEADROOM:g}, {_HEADROOM:g}]")
    as32 = np.asarray(t.values, dtype=np.float32)
    if np.any(as32[1:] <= as32[:-1]):
        i = int(np.argmax(as32[1:] <= as32[:-1]))
        raise InputError(
            f"scene: transfer.values {t.values[i]!r} and {t.values[i + 1]!r} are one float32 "
            "number (the renderers classify in float32); space them further"
        )
    for key in ("sigma_t", "albedo"):
        if len(getattr(t, key)) != n:
            raise InputError(
                f"scene: transfer.{key} must have one entry per value ({n}), "
                f"got {len(getattr(t, key))}"
            )
    if any(x < 0 for x in t.sigma_t):
        raise InputError("scene: transfer.sigma_t must be non-negative")
    if any(x > _HEADROOM for x in t.sigma_t):
        raise InputError(f"scene: transfer.sigma_t must be at most {_HEADROOM:g} per world unit")
    if any(c < 0 or c > 1 for rgb in t.albedo for c in rgb):
        raise InputError("scene: transfer.albedo must lie in [0, 1]")
    if not 0 <= t.sigma_i_ratio <= _MAX_WEIGHT:
        raise InputError(f"scene: transfer.sigma_i_ratio must be in [0, {_MAX_WEIGHT:g}]")
    if n > 1:
        # The piecewise-linear function's steepest piece: the tables' per-bin slopes (and the
        # fused engine's bends, chords of these pieces) must fit float32.
        x = np.asarray(t.values, dtype=float)
        f = np.column_stack([np.asarray(t.sigma_t, dtype=float), np.asarray(t.albedo, dtype=float)])
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            steepest = float(np.max(np.abs(np.diff(f, axis=0)) / np.diff(x)[:, None]))
        if not steepest <= _HEADROOM:
            raise InputError(
                f"scene: transfer rises by {steepest:.3g} per unit value between two control "
                f"points, beyond {_HEADROOM:g} (float32 tables); space transfer.values further"
            )
    if t.preset is not None:
        from ivrom.presets import PRESETS

        if t.preset not in PRESETS:
            raise InputError(
                f"scene: transfer.preset must be one of {', '.join(PRESETS)}, got {t.preset!r}"
            )
    if not any(s.light.direction):
        raise InputError("scene: light.direction must not be zero")
    if any(x < 0 for x in s.light.irradiance):
        raise InputError("scene: light.irradiance must be non-negative")
    if not -1.0 < s.phase.g < 1.0:
        raise InputError("scene: phase.g must lie in (-1, 1)")
    peak = _hg_peak(s.phase.asymmetry)
    brightest = max(s.light.irradiance) * peak
    if not brightest <= _HEADROOM:
        raise InputError(
            f"scene: light.irradiance × the phase function's peak ({peak:.3g}/sr) reaches "
            f"{brightest:.3g}, beyond {_HEADROOM:g} (float32 radiance)"
        )
    c = s.camera
    if c.direction is not None and not any(c.direction):
        raise InputError("scene: camera.direction must not be zero")
    for key in ("width", "height"):
        if not 0 < getattr(c, key) <= _MAX_PIXELS_PER_AXIS:
            raise InputError(f"scene: camera.{key} must be in 1..{_MAX_PIXELS_PER_AXIS}")
    lo, hi = _LENGTH_RANGE
    if c.extent < 0 or (c.extent > 0 and not lo <= c.extent <= hi):
        raise InputError(
            f"scene: camera.extent must be 0 (bounding sphere) or in [{lo:g}, {hi:g}] world units"
        )
    _validate_ivrom(s.ivrom, c)
    _validate_reference(s.reference)


def _validate_ivrom(iv: IvromSettings, c: Camera) -> None:
    """``[ivrom]``'s ranges; each model's own settings are checked by its record
    (:meth:`ivrom.models.Setting.check`), in the registry's order."""
    for key in ("w_direct", "w_indirect", "specular_exponent"):
        if not 0 <= getattr(iv, key) <= _MAX_WEIGHT:
            raise InputError(f"scene: ivrom.{key} must be in [0, {_MAX_WEIGHT:g}]")
    if not 0.0 < iv.sample_spacing <= 4.0:
        raise InputError("scene: ivrom.sample_spacing must be in (0, 4] voxels")
    if not 0.0 <= iv.early_termination < 1.0:
        raise InputError("scene: ivrom.early_termination must be in [0, 1)")
    m = 1.0 / iv.intermediate_scale if iv.intermediate_scale > 0 else math.inf
    if not (1.0 <= m <= 16.0 and abs(m - round(m)) < 1e-6):
        raise InputError(
            "scene: ivrom.intermediate_scale must be 1/m for an integer m in 1..16 "
            f"(1, 0.5, 0.25, …), got {iv.intermediate_scale!r}"
        )
    if not 0 <= iv.threads <= 256:
        raise InputError("scene: ivrom.threads must be in 0..256 (0 = one per CPU)")
    if not 1 <= iv.refine <= _MAX_REFINE:
        raise InputError(f"scene: ivrom.refine must be an integer in 1..{_MAX_REFINE}")
    for model in REGISTRY.values():
        for st in model.settings:
            st.check(model.key(st), getattr(iv, model.key(st)))
    if iv.refine > 1 and iv.intermediate_scale != 1.0:
        raise InputError("scene: ivrom.refine > 1 needs ivrom.intermediate_scale = 1")
    for key in ("width", "height"):
        if getattr(c, key) * iv.refine > _MAX_PIXELS_PER_AXIS:
            raise InputError(
                f"scene: camera.{key} × ivrom.refine must be at most {_MAX_PIXELS_PER_AXIS}"
            )


def _validate_reference(r: ReferenceTable) -> None:
    # The same rules as reference.settings.ReferenceSettings (a test checks), so that a scene
    # that loads is a scene whose reference can be rendered; repeated here because the scene
    # format may not import the reference.
    if not _MIN_REFERENCE_PASSES <= r.passes <= _MAX_REFERENCE_PASSES:
        raise InputError(
            f"scene: reference.passes must be in {_MIN_REFERENCE_PASSES}..{_MAX_REFERENCE_PASSES}"
        )
    if r.spp < r.passes:
        raise InputError(f"scene: reference.spp must be at least reference.passes ({r.passes})")
    if r.seed < 0:
        raise InputError("scene: reference.seed must be non-negative")
    if r.max_depth != -1 and r.max_depth < 2:
        raise InputError("scene: reference.max_depth must be -1 (unbounded) or at least 2")


def _suggestion(word: str, choices: Iterable[str]) -> str:
    """``" (did you mean X?)"`` for the closest of ``choices`` to a mistyped ``word``, or ``""``."""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def _key_suggestion(table: str, key: str) -> str:
    """The closest key of ``[table]``, else the same key in another table (``camera.albedo``:
    ``transfer.albedo``)."""
    hint = _suggestion(key, [f.name for f in fields(_TABLES[table])])
    if hint:
        return hint.replace("mean ", f"mean {table}.")
    elsewhere = [t for t, cls in _TABLES.items() if key in {f.name for f in fields(cls)}]
    return f" (did you mean {elsewhere[0]}.{key}?)" if elsewhere else ""


def scene_from_dict(raw: dict[str, Any], *, name: str = "scene", base_dir: str = ".") -> Scene:
    """Validate parsed TOML and build a :class:`Scene`."""
    unknown = sorted(set(raw) - set(_TABLES))
    if unknown:
        raise InputError(f"scene: unknown table [{unknown[0]}]{_suggestion(unknown[0], _TABLES)}")
    tables = {t: _build_table(t, raw.get(t, {})) for t in _TABLES}
    scene = Scene(**tables, name=name, base_dir=base_dir)
    _validate(scene)
    return scene


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"ivrom.w_direct=0"`` → ``(["ivrom", "w_direct"], 0)``; values in TOML syntax, a bare
    word is a string. A model's setting may be named as in its table, ``ivrom.kniss.cone_deg``,
    and comes back as its flat key (``["ivrom", "kniss_cone_deg"]``)."""
    if "=" not in item:
        raise InputError(f"--set {item!r}: expected KEY=VALUE")
    if any(c in item for c in "\n\r\0"):
        # TOML would read a second line as another key (or cut the value): refuse, never trim.
        raise InputError(f"--set {item!r}: a value must be one line (no newline or NUL)")
    key, value = item.split("=", 1)
    try:
        path = [p.strip() for p in flat_key(key).strip().split(".")]
    except InputError as e:
        raise InputError(f"--set {item!r}: {e}") from None
    if len(path) != 2 or not all(path):
        raise InputError(
            f"--set {item!r}: KEY must be TABLE.KEY (or ivrom.MODEL.SETTING), e.g. ivrom.w_direct"
        )
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    except RecursionError:
        raise InputError(f"--set {key.strip()}: value nested too deeply") from None
    return path, parsed


def flat_key(key: str) -> str:
    """A dotted scene key as ``TABLE.KEY``: a model's setting named as in its table,
    ``ivrom.kniss.cone_deg``, becomes its flat key ``ivrom.kniss_cone_deg`` (as a scene's
    ``[ivrom.<model>]`` reads, :func:`_model_tables`); any other key comes back as it is.

    Raises
    ------
    InputError
        ``unknown key ivrom.kniss.cone (did you mean cone_deg?)``.
    """
    parts = [p.strip() for p in key.strip().split(".")]
    if len(parts) == 3 and parts[0] == "ivrom" and parts[1] in REGISTRY and parts[2]:
        return f"ivrom.{_model_setting_key(parts[1], parts[2])}"
    return key


def _model_setting_key(name: str, setting: str) -> str:
    """The flat ``[ivrom]`` key of model ``name``'s setting ``setting`` (``kniss``, ``cone_deg``
    → ``kniss_cone_deg``); an unknown setting names the closest."""
    model = REGISTRY[name]
    keys = {st.name: model.key(st) for st in model.settings}
    if setting not in keys:
        raise InputError(f"unknown key ivrom.{name}.{setting}{_suggestion(setting, keys)}")
    return keys[setting]


def _apply_override(raw: dict[str, Any], item: str) -> None:
    (table, key), value = parse_override(item)
    if table not in _TABLES:
        raise InputError(f"--set {item!r}: unknown table [{table}]{_suggestion(table, _TABLES)}")
    if key not in {f.name for f in fields(_TABLES[table])}:
        raise InputError(f"--set {item!r}: unknown key {table}.{key}{_key_suggestion(table, key)}")
    raw.setdefault(table, {})[key] = value


def builtin_scenes() -> dict[str, str]:
    """Built-in scene names → their one-line descriptions (the TOML's first comment)."""
    out = {}
    for entry in sorted(resources.files("ivrom.scenes").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            first = entry.read_text().splitlines()[0].lstrip("# ").strip()
            out[entry.name.removesuffix(".toml")] = first
    return out


def load_scene(name_or_path: str | Path, overrides: Iterable[str] = ()) -> Scene:
    """Load a built-in scene by name or a scene TOML by path, then apply ``--set`` overrides.

    Parameters
    ----------
    name_or_path : str or Path
        A built-in scene (``phantom``, ``slab``, ``hollow``, ``spheres``: see
        :func:`builtin_scenes`) or a ``.toml`` file.
    overrides : iterable of str
        ``TABLE.KEY=VALUE`` items, values in TOML syntax.

    Raises
    ------
    InputError
        Unknown name, unreadable file, malformed TOML or an invalid scene.
    """
    name_or_path = str(name_or_path)
    if name_or_path in builtin_scenes():
        text = (resources.files("ivrom.scenes") / f"{name_or_path}.toml").read_text()
        name, base_dir, where = name_or_path, ".", f"built-in scene {name_or_path}"
    else:
        path = Path(name_or_path)
        if not path.suffix == ".toml" and not path.exists():
            known = ", ".join(builtin_scenes())
            hint = _suggestion(name_or_path, builtin_scenes())
            raise InputError(
                f"unknown scene {name_or_path!r}{hint} (built-in: {known}; or a .toml path)"
            )
        from ivrom.volume import check_regular_file

        check_regular_file(path, f"scene file {path}")
        try:
            if path.stat().st_size > MAX_SCENE_BYTES:
                raise InputError(
                    f"scene file {path}: {path.stat().st_size} bytes, more than the "
                    f"{MAX_SCENE_BYTES} a scene may have"
                )
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"scene file {path}: {getattr(e, 'strerror', None) or e}") from None
        name, base_dir, where = path.stem, str(path.parent), f"scene file {path}"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{where}: malformed TOML: {e}") from None
    except RecursionError:
        raise InputError(f"{where}: malformed TOML: nested too deeply") from None
    try:
        scene = scene_from_dict(raw, name=name, base_dir=base_dir)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    return scene.with_overrides(overrides) if overrides else scene
