"""``ivrom stress``: adversarial scenes through every IVROM model, each against a named invariant.

Every case builds small scenes (volumes written as ``.npy`` to a temporary folder), renders them
with the models it names and returns its worst deviation from its invariant and the tolerance
that deviation must stay within. On top of each case's own invariant, every image rendered is
checked for what must hold in any scene: finite, non-negative, and no brighter than the light
can make it (:func:`energy_bound`). A case fails when any of these breaks or when it raises.

Bounds per model (``B = max(E)·p(θ)·max(albedo)``, the radiance of an opaque emitter of the
brightest albedo under the light):

- ``absorption`` and ``direct`` with ``w_direct = 0``: ``B`` (emission ``a·L_g`` weighted by
  opacities whose front-to-back sum is at most 1);
- ``blinn-phong`` and ``direct``: ``2B``, since eq. (8)'s ``p_D = |N·ω'| + |N·h|^n`` reaches 2
  and is used unnormalized, as printed (README, "The models");
- ``indirect``: ``B`` (its buffer starts at 1 and is only attenuated);
- ``ivrom``: the sum of the last two, ``3B``;
- ``kniss``: ``B`` (its forward-scattered light ``J`` is at most the light the direct beam
  lost, ``J + e^{−τ} ≤ 1``, and it is emitted with the slab's opacity);
- ``oz``: ``B Σ_i b^i p(c^i g) / p(g)`` (each octave is single scattering under a brighter
  shadow, emitted with at most the slab's opacity).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ivrom.models import MODELS, get_model
from ivrom.phase import cos_scattering_angle, phase_value
from ivrom.render import render
from ivrom.scene import Scene, scene_from_dict

__all__ = [
    "CATALOGUE",
    "Outcome",
    "StressCase",
    "StressContext",
    "energy_bound",
    "format_table",
    "run_stress",
]

# Relative float32 slack on the energy bound and on closed forms that are exact in exact
# arithmetic: a few ulps per slice times a few hundred slices.
_F32 = 1e-4
# Image difference allowed where the principal axis switches (or the octant changes) on a smooth
# volume: two different bilinear resamplings of the same field, as a fraction of the peak.
_INTERP = 0.05


@dataclass(frozen=True)
class Check:
    """What a case measured: its worst deviation, the tolerance, and a human-readable note."""

    deviation: float
    tolerance: float
    detail: str = ""


@dataclass(frozen=True)
class StressCase:
    """One adversarial case.

    Attributes
    ----------
    name : str
    invariant : str
        What must hold, in words (printed in the table and the README).
    run : callable
        ``run(ctx) -> Check``; renders through ``ctx`` so that generic checks see every image.
    quick : bool
        Part of ``--quick``.
    """

    name: str
    invariant: str
    run: Callable[[StressContext], Check]
    quick: bool = True


@dataclass(frozen=True)
class Outcome:
    """A case's result, as printed and as written to ``stress.json``."""

    name: str
    invariant: str
    deviation: float
    tolerance: float
    passed: bool
    detail: str
    problems: tuple[str, ...]
    renders: int
    seconds: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON data (non-finite numbers as strings, since JSON has none)."""

        def num(x: float) -> float | str:
            return float(x) if math.isfinite(x) else str(x)

        return {
            "name": self.name,
            "invariant": self.invariant,
            "deviation": num(self.deviation),
            "tolerance": num(self.tolerance),
            "passed": self.passed,
            "detail": self.detail,
            "problems": list(self.problems),
            "renders": self.renders,
            "seconds": round(self.seconds, 3),
        }


def energy_bound(scene: Scene, model: str) -> float:
    """The most radiance ``model`` may give in ``scene`` (module docstring), irradiance units/sr:
    ``B`` times the model's :meth:`~ivrom.models.Model.energy_factor`."""
    cos_theta = cos_scattering_angle(scene.light_direction, scene.view_direction)
    p = phase_value(scene.phase.type, scene.phase.g, cos_theta)
    b = max(scene.light.irradiance) * p * max(max(rgb) for rgb in scene.transfer.albedo)
    return get_model(model).energy_factor(scene, cos_theta) * b


@dataclass
class StressContext:
    """Scenes and renders for the cases; records a problem for every image that breaks the
    generic checks (non-finite, negative, above :func:`energy_bound`)."""

    folder: Path
    quick: bool
    problems: list[str] = field(default_factory=list)
    renders: int = 0
    _volumes: int = 0

    def volume(self, array: np.ndarray) -> str:
        """Write ``array`` as a ``.npy`` file; return its path for ``volume.source``."""
        self._volumes += 1
        path = self.folder / f"v{self._volumes}.npy"
        np.save(path, np.asarray(array, dtype=np.float32))
        return str(path)

    def scene(self, data: np.ndarray | str, /, **tables: dict[str, Any]) -> Scene:
        """A scene over ``data`` (an array, written to a file) with TOML tables as dicts.

        Defaults suited to closed forms: σ_t 0 → 1 over values 0 → 1, grey albedo 0.8, an 8×8
        image, head-on light, no surface or indirect weight unless a table sets them.
        """
        source = data if isinstance(data, str) else self.volume(data)
        raw: dict[str, Any] = {
            "volume": {"source": source},
            "transfer": {
                "values": [0.0, 1.0],
                "sigma_t": [0.0, 1.0],
                "albedo": [[0.8, 0.8, 0.8], [0.8, 0.8, 0.8]],
            },
            "light": {"direction": [0.0, 0.0, -1.0]},
            "camera": {"width": 8, "height": 8},
            "ivrom": {"w_direct": 0.0, "w_indirect": 0.0, "threads": 1},
        }
        for table, values in tables.items():
            raw.setdefault(table, {}).update(values)
        return scene_from_dict(raw, name="stress")

    def render(self, scene: Scene, model: str) -> np.ndarray:
        """Render and run the generic checks; returns the image as float64 (H, W, 3)."""
        self.renders += 1
        img = np.asarray(render(scene, model).image, dtype=np.float64)
        where = f"{model}"
        if not np.all(np.isfinite(img)):
            self.problems.append(f"{where}: {int(np.sum(~np.isfinite(img)))} NaN/Inf pixels")
            return img
        if img.min() < 0:
            self.problems.append(f"{where}: negative radiance {img.min():.3g}")
        bound = energy_bound(scene, model)
        if img.max() > bound * (1 + _F32) + 1e-30:
            self.problems.append(f"{where}: {img.max():.6g} above the energy bound {bound:.6g}")
        return img

    def render_all(self, scene: Scene, models: Iterable[str] = MODELS) -> dict[str, np.ndarray]:
        """``render`` for each model."""
        return {m: self.render(scene, m) for m in models}


# -- helpers for the cases -----------------------------------------------------------------------
def _iso() -> float:
    return 1.0 / (4.0 * math.pi)


def _rel(a: np.ndarray | float, b: np.ndarray | float) -> float:
    """Worst relative deviation of ``a`` from ``b`` (absolute where ``b`` is 0)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = np.where(b == 0, 1.0, np.abs(b))
    return float(np.max(np.abs(a - b) / scale))


def _blobs(n: int = 12) -> np.ndarray:
    """A smooth, asymmetric blob in ``n³`` (a soft big one and a dense small one)."""
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5,) * 3, indexing="ij")
    big = np.exp(-(((x - 0.45 * n) / 0.3 / n) ** 2 + ((y - 0.55 * n) / 0.28 / n) ** 2))
    big = big * np.exp(-(((z - 0.5 * n) / 0.3 / n) ** 2))
    small = np.exp(-(((x - 0.7 * n) ** 2 + (y - 0.35 * n) ** 2 + (z - 0.6 * n) ** 2) / 2.0))
    return 0.7 * big + small


def _ball(n: int = 12) -> np.ndarray:
    """A centred smooth ball, symmetric under every reflection of the box."""
    c = np.arange(n) + 0.5 - n / 2
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    return np.exp(-(x**2 + y**2 + z**2) / (0.3 * n) ** 2)


def _slab_forms(a: float, e: float, sigma: float, depth: float) -> tuple[float, float]:
    """Closed forms (float64) for a homogeneous slab lit head-on (docs/design.md §2): absorption
    ``a E p (1 − e^{−σD})`` and shadowed single scattering ``a E p (1 − e^{−2σD}) / 2``."""
    p = _iso()
    return a * e * p * -math.expm1(-sigma * depth), a * e * p * -math.expm1(-2 * sigma * depth) / 2


def _slab_check(ctx: StressContext, sigma: float, n: int = 8, **tables: dict[str, Any]) -> Check:
    """Absorption and direct (``w_D = 0``) of an ``n³`` unit slab against the closed forms on
    every pixel (the 8×8 grid's pixel centres lie on voxel centres), all models through the
    generic checks."""
    s = ctx.scene(
        np.ones((n, n, n)),
        transfer={"sigma_t": [0.0, sigma]},
        camera={"width": n, "height": n, "extent": float(n), "direction": [0.0, 0.0, -1.0]},
        **tables,
    )
    imgs = ctx.render_all(s)
    absorption, direct = _slab_forms(0.8, 1.0, sigma, float(n))
    dev = max(_rel(imgs["absorption"], absorption), _rel(imgs["direct"], direct))
    if sigma == 0:
        nonzero = [m for m, img in imgs.items() if np.any(img != 0)]
        dev = max(dev, float(bool(nonzero)))
        return Check(dev, 0.0, "not black: " + ", ".join(nonzero) if nonzero else "all black")
    return Check(dev, 1e-3, f"absorption {absorption:.6g}, direct {direct:.6g} expected")


# -- the cases -----------------------------------------------------------------------------------
def _extinction(sigma: float) -> Callable[[StressContext], Check]:
    return lambda ctx: _slab_check(ctx, sigma)


def _opaque_voxel(ctx: StressContext) -> Check:
    v = np.zeros((5, 5, 5))
    v[2, 2, 2] = 1.0
    s = ctx.scene(
        v,
        transfer={"sigma_t": [0.0, 1e6]},
        camera={"width": 5, "height": 5, "extent": 5.0, "direction": [0.0, 0.0, -1.0]},
    )
    imgs = ctx.render_all(s)
    want = 0.8 * _iso()
    dev = _rel(imgs["absorption"][2, 2], want)
    return Check(dev, 1e-3, f"centre pixel {imgs['absorption'][2, 2, 0]:.6g}, want {want:.6g}")


def _spacing(spacing: float, sigma: float) -> Callable[[StressContext], Check]:
    # Homogeneous slabs are exact for any sample spacing (absorption + emission and the exact
    # shadow are both exact for piecewise-constant media), so the closed form must not move.
    return lambda ctx: _slab_check(ctx, sigma, ivrom={"sample_spacing": spacing})


def _float32_slab(ctx: StressContext) -> Check:
    n = 2000
    sigmas = (1e-3,) if ctx.quick else (1e-4, 1e-3, 1e-2)
    worst = {"absorption": 0.0, "direct": 0.0, "direct-behind": 0.0}
    for sigma in sigmas:
        s = ctx.scene(
            np.ones((n, 4, 4)),
            transfer={"sigma_t": [0.0, sigma]},
            camera={"width": 4, "height": 4, "extent": 4.0, "direction": [0.0, 0.0, -1.0]},
        )
        absorption, direct = _slab_forms(0.8, 1.0, sigma, float(n))
        # Light from straight behind: T_v·T_l = e^{−σD} at every depth, L = a E p σ D e^{−σD}.
        behind = 0.8 * _iso() * sigma * n * math.exp(-sigma * n)
        got = {
            "absorption": (ctx.render(s, "absorption"), absorption),
            "direct": (ctx.render(s, "direct"), direct),
            "direct-behind": (
                ctx.render(s.with_overrides(["light.direction=[0, 0, 1]"]), "direct"),
                behind,
            ),
        }
        for key, (img, want) in got.items():
            worst[key] = max(worst[key], _rel(img, want))
    parts = ", ".join(f"{k} {v:.2e}" for k, v in worst.items())
    # A priori float32 bound for a product of N per-slice factors: each factor's exp() and each
    # multiplication round by at most u = 2^-24, and a homogeneous slab rounds the same way
    # every slice, so the errors add: 2·N·u.
    bound = 2 * n * 2.0**-24
    return Check(
        max(worst.values()),
        bound,
        f"float32 renderer vs float64 closed form over {n} slices, σ_t in {list(sigmas)}: "
        f"{parts} (relative)",
    )


def _gradient(kind: str) -> Callable[[StressContext], Check]:
    def run(ctx: StressContext) -> Check:
        n = 10
        if kind == "constant":
            v = np.full((n, n, n), 0.5)
        elif kind == "step":
            v = np.zeros((n, n, n))
            v[:, :, n // 2 :] = 1.0
        else:
            v = np.random.default_rng(6).uniform(0.0, 1.0, (n, n, n))
        tables = {
            "camera": {"direction": [0.3, -0.2, -1.0]},
            "light": {"direction": [-0.2, -0.3, -1.0]},
            "transfer": {"albedo": [[0.9, 0.5, 0.2], [0.3, 0.7, 1.0]]},
        }
        flat = ctx.scene(v, **tables)
        shaded = flat.with_overrides(["ivrom.w_direct=1.0", "ivrom.w_indirect=1.0"])
        ctx.render_all(shaded)
        if kind != "constant":
            return Check(0.0, 0.0, "finite, non-negative, bounded")
        # No gradient anywhere means w_D = 0 everywhere: shading must change nothing.
        a = ctx.render(flat, "absorption")
        b = ctx.render(shaded, "blinn-phong")
        return Check(_rel(b, a), _F32, "blinn-phong with w_direct = 1 vs absorption")

    return run


def _march(scene: Scene, ds: float = 0.1) -> np.ndarray:
    """Shadowed single scattering by brute-force ray marching (no slices, no shear, no warp):
    the yardstick for the interpolation error of the Shear-Warp, independent of its code.

    Midpoint rule along each camera ray through the cell-centred trilinear σ_t and albedo grids
    (clamped inside the box, zero outside), marching again towards the light at every step.
    """
    from scipy import ndimage

    from ivrom.classification import classify
    from ivrom.presets import resolve_transfer
    from ivrom.volume import load_volume

    v = load_volume(scene)
    cls = classify(v, resolve_transfer(scene, v))
    geometry = scene.geometry(v.shape)
    view = scene.view(geometry)
    d_v, d_l = view.d_v, scene.light_direction
    lo, hi = geometry.box_min, -geometry.box_min

    def lookup(grid: np.ndarray, pts: np.ndarray) -> np.ndarray:
        q = geometry.world_to_index(pts)
        coords = np.stack([q[:, 2], q[:, 1], q[:, 0]])
        vals = ndimage.map_coordinates(grid, coords, order=1, mode="nearest", prefilter=False)
        return np.where(np.all((pts >= lo) & (pts <= hi), axis=-1), vals, 0.0)

    r = geometry.radius
    origins = view.pixel_centres().reshape(-1, 3) - d_v * r
    steps = np.arange(int(np.ceil(2 * r / ds))) + 0.5
    t_view = np.ones(len(origins))
    out = np.zeros((len(origins), 3))
    for s in steps:
        x = origins + d_v * (s * ds)
        sigma = lookup(cls.sigma_t, x)
        live = sigma > 0
        if not live.any():
            continue
        xs = x[live]
        tau_l = sum(lookup(cls.sigma_t, xs - d_l * (m * ds)) for m in steps) * ds
        albedo = np.stack([lookup(cls.albedo[..., c], xs) for c in range(3)], axis=-1)
        tau = sigma[live] * ds
        out[live] += (t_view[live] * np.exp(-0.5 * tau) * tau * np.exp(-tau_l))[:, None] * albedo
        t_view[live] *= np.exp(-tau)
    p = phase_value(scene.phase.type, scene.phase.g, cos_scattering_angle(d_l, d_v))
    return (out * p * np.asarray(scene.light.irradiance)).reshape(view.height, view.width, 3)


def _tie_views(ctx: StressContext, directions: list[np.ndarray], spacing=(1.0, 1.0, 1.0)) -> Check:
    """The jump of ``direct`` (``w_D = 0``, shadowed single scattering) across a tie of
    principal axes, against the interpolation error: how far either side is from the
    brute-force march at the tie (:func:`_march`). Every model goes through the generic checks.
    """
    s = ctx.scene(_blobs(), camera={"width": 16, "height": 16}, volume={"spacing": list(spacing)})
    imgs, scenes = [], []
    for d in directions:
        d = d / np.linalg.norm(d)
        scene = s.with_overrides(
            [f"camera.direction={list(map(float, d))}", f"light.direction={list(map(float, d))}"]
        )
        scenes.append(scene)
        imgs.append(ctx.render_all(scene))
    marched = _march(scenes[0])
    peak = float(marched.max())
    interp = max(float(np.max(np.abs(i["direct"] - marched))) for i in imgs) / peak
    jump = max(float(np.max(np.abs(i["direct"] - imgs[0]["direct"]))) for i in imgs) / peak
    others = {
        m: max(float(np.max(np.abs(i[m] - imgs[0][m]))) for i in imgs)
        / (float(imgs[0][m].max()) or 1)
        for m in ("absorption", "ivrom")
    }
    return Check(
        jump,
        interp,
        f"direct jump {jump:.3f} of peak vs interpolation error {interp:.3f} "
        f"(max |side − march|); absorption jump {others['absorption']:.3f}, "
        f"ivrom jump {others['ivrom']:.3f}",
    )


def _tie(plane: str, spacing=(1.0, 1.0, 1.0)) -> Callable[[StressContext], Check]:
    # Two axes tie where their voxel-scaled ray components are equal: at 45° for cubic voxels,
    # elsewhere for anisotropic ones. Render just either side of the tie.
    a, b = {"xz": (0, 2), "yz": (1, 2), "xy": (0, 1)}[plane]
    sxyz = np.array(spacing[::-1])

    def run(ctx: StressContext) -> Check:
        eps = 1e-6
        dirs = []
        for t in (math.pi / 4 - eps, math.pi / 4 + eps):
            d = np.zeros(3)
            d[a], d[b] = -math.sin(t) * sxyz[a], -math.cos(t) * sxyz[b]
            # A small third component keeps the view off every symmetry of the volume.
            d[3 - a - b] = 0.05
            dirs.append(d)
        return _tie_views(ctx, dirs, spacing)

    return run


def _tie547(ctx: StressContext) -> Check:
    eps = 1e-6
    base = np.array([1.0, 1.0, -1.0])
    return _tie_views(ctx, [base + eps * np.eye(3)[i] * np.sign(base[i]) for i in range(3)])


def _light_tie(ctx: StressContext) -> Check:
    # The view stays near −z; the light crosses the x/z tie, where `auto` switches from the
    # interleaved buffer to the light volume: the jump must stay within the interpolation error
    # (docs/design.md §3: where both methods apply they agree to interpolation error).
    eps = 1e-6
    s = ctx.scene(
        _blobs(),
        camera={"width": 16, "height": 16, "direction": [0.1, -0.05, -1.0]},
        ivrom={"w_indirect": 1.0},
    )
    imgs, scenes = [], []
    for b in (math.pi / 4 - eps, math.pi / 4 + eps):
        d = [-math.sin(b), 0.0, -math.cos(b)]
        scenes.append(s.with_overrides([f"light.direction={d}"]))
        imgs.append(ctx.render_all(scenes[-1]))
    marched = _march(scenes[0])
    peak = float(marched.max())
    interp = max(float(np.max(np.abs(i["direct"] - marched))) for i in imgs) / peak
    jump = float(np.max(np.abs(imgs[1]["direct"] - imgs[0]["direct"]))) / peak
    ivrom_jump = float(np.max(np.abs(imgs[1]["ivrom"] - imgs[0]["ivrom"]))) / float(
        imgs[0]["ivrom"].max()
    )
    return Check(
        jump,
        interp,
        f"direct jump {jump:.3f} of peak (interleaved vs light volume) vs interpolation error "
        f"{interp:.3f}; ivrom jump {ivrom_jump:.3f}",
    )


def _axis_aligned(ctx: StressContext) -> Check:
    s = ctx.scene(_blobs())
    for d in ([0, 0, -1], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
        ctx.render_all(s.with_overrides([f"camera.direction={d}", f"light.direction={d}"]))
    return Check(0.0, 0.0, "six axis views: finite, non-negative, bounded")


def _octants(ctx: StressContext) -> Check:
    # A centred ball under a headlight looks the same from every octant up to mirroring, so the
    # mean radiance must agree.
    s = ctx.scene(_ball(), camera={"width": 16, "height": 16})
    means = []
    for sx in (1, -1):
        for sy in (1, -1):
            for sz in (1, -1):
                d = [0.5 * sx, 0.3 * sy, -1.0 * sz]
                scene = s.with_overrides([f"camera.direction={d}", f"light.direction={d}"])
                imgs = ctx.render_all(scene, ("absorption", "direct", "ivrom"))
                means.append([float(imgs[m].mean()) for m in ("absorption", "direct", "ivrom")])
    m = np.array(means)
    dev = float(np.max(np.abs(m - m[0]) / m[0]))
    return Check(dev, 0.01, "spread of mean radiance over the eight octants")


def _light_cases(ctx: StressContext) -> Check:
    n, sigma = 16, 0.1
    s = ctx.scene(
        np.ones((n, n, n)),
        transfer={"sigma_t": [0.0, sigma]},
        camera={"width": n, "height": n, "extent": float(n), "direction": [0.0, 0.0, -1.0]},
    )
    a, p = 0.8, _iso()
    devs = []
    # Equal to the view (head-on): the closed form of docs/design.md §2.
    got = ctx.render_all(s)["direct"]
    devs.append(_rel(got, _slab_forms(a, 1.0, sigma, n)[1]))
    # Exactly opposite the viewer: T_v T_l = e^{−σD} at every depth, so L = a E p σ D e^{−σD}.
    back = s.with_overrides(["light.direction=[0, 0, 1]"])
    got = ctx.render_all(back)["direct"]
    devs.append(_rel(got, a * p * sigma * n * math.exp(-sigma * n)))
    # Perpendicular (travelling −x): L = a E p (1 − e^{−σD}) e^{−σ (x_max − x)} per column.
    side = s.with_overrides(["light.direction=[-1, 0, 0]"])
    got = ctx.render_all(side)["direct"]
    depth_x = n - (np.arange(n) + 0.5)
    want = a * p * -math.expm1(-sigma * n) * np.exp(-sigma * depth_x)
    devs.append(_rel(got[..., 0], np.broadcast_to(want, (n, n))))
    return Check(
        max(devs),
        0.01,
        "direct w_D=0 vs closed forms: head-on {:.2e}, opposite {:.2e}, "
        "perpendicular {:.2e}".format(*devs),
    )


def _shape(shape: tuple[int, int, int], spacing=(1.0, 1.0, 1.0)) -> Callable:
    def run(ctx: StressContext) -> Check:
        s = ctx.scene(
            np.ones(shape),
            volume={"spacing": list(spacing)},
            transfer={"sigma_t": [0.0, 0.3 / min(spacing)]},
            camera={"direction": [0.0, 0.0, -1.0], "width": 9, "height": 9},
        )
        imgs = ctx.render_all(s)
        # The centre pixel sees the full depth of the box along z.
        depth = shape[0] * spacing[0]
        want = _slab_forms(0.8, 1.0, s.transfer.sigma_t[1], depth)[0]
        dev = _rel(imgs["absorption"][4, 4], want)
        tilted = s.with_overrides(["camera.direction=[0.3, -0.4, -1.0]", "ivrom.w_direct=1"])
        ctx.render_all(tilted)
        return Check(dev, 1e-3, f"centre pixel vs a E p (1 − e^(−σ·{depth:g}))")

    return run


def _specular(n: float) -> Callable[[StressContext], Check]:
    def run(ctx: StressContext) -> Check:
        s = ctx.scene(
            _blobs(),
            camera={"direction": [0.3, -0.2, -1.0]},
            light={"direction": [-0.4, 0.1, -1.0]},
            ivrom={"w_direct": 1.0, "w_indirect": 1.0, "specular_exponent": n},
        )
        ctx.render_all(s)
        return Check(0.0, 0.0, "finite, non-negative, within 2B (p_D ≤ 2)")

    return run


def _albedo(value: float) -> Callable[[StressContext], Check]:
    def run(ctx: StressContext) -> Check:
        from reference import ReferenceSettings, render_reference

        s = ctx.scene(
            _blobs(8),
            transfer={"albedo": [[value] * 3] * 2, "sigma_t": [0.0, 4.0]},
            ivrom={"w_direct": 1.0, "w_indirect": 1.0},
            reference={"max_depth": -1},
        )
        imgs = ctx.render_all(s)
        t0 = time.perf_counter()
        ref = render_reference(s, ReferenceSettings(spp=16, passes=4, seed=0))
        seconds = time.perf_counter() - t0
        parts = {"single": np.asarray(ref.single), "multiple": np.asarray(ref.multiple)}
        for name, img in parts.items():
            if not np.all(np.isfinite(img)):
                ctx.problems.append(f"reference {name}: NaN/Inf pixels")
            elif img.min() < 0:
                ctx.problems.append(f"reference {name}: negative radiance {img.min():.3g}")
        if value == 0:
            dev = max(float(np.abs(i).max()) for i in [*imgs.values(), *parts.values()])
            return Check(dev, 0.0, f"everything black; reference {seconds:.2f} s")
        # Time is the invariant here: unbounded paths in a white medium must still terminate.
        return Check(seconds, 60.0, f"reference (spp 16, max_depth −1) took {seconds:.2f} s")

    return run


def _irradiance(ctx: StressContext) -> Check:
    levels = (1e-6, 1e6) if ctx.quick else (1e-6, 1e-3, 1e3, 1e6)
    s = ctx.scene(
        _blobs(),
        camera={"direction": [0.3, -0.2, -1.0]},
        ivrom={"w_direct": 1.0, "w_indirect": 1.0},
    )
    base = ctx.render_all(s)
    worst = 0.0
    for k in levels:
        scaled = ctx.render_all(s.with_overrides([f"light.irradiance=[{k}, {k}, {k}]"]))
        for m, img in scaled.items():
            peak = float(base[m].max()) or 1.0
            worst = max(worst, float(np.max(np.abs(img / k - base[m]))) / peak)
    return Check(worst, _F32, f"max |L(kE)/k − L(E)| / peak for k in {list(levels)}")


def _monotone(ctx: StressContext) -> Check:
    scales = np.geomspace(1e-3, 1e3, 7 if ctx.quick else 25)
    v = _blobs()
    prev: dict[str, float] = {}
    worst = 0.0
    for k in scales:
        s = ctx.scene(v, transfer={"sigma_t": [0.0, float(k)]})
        imgs = ctx.render_all(s, ("absorption", "direct"))
        for m in ("absorption",):
            # Absorption + emission of a uniform-albedo medium is a·E·p·(1 − T): it grows as
            # the transmittance T falls, at every pixel.
            mean = float(imgs[m].mean())
            if m in prev:
                worst = max(worst, (prev[m] - mean) / max(prev[m], 1e-300))
            prev[m] = mean
    return Check(worst, _F32, "largest fall of mean absorption radiance as σ_t scale grows")


def _energy(ctx: StressContext) -> Check:
    rng = np.random.default_rng(11)
    for _ in range(3 if ctx.quick else 40):
        d_v = rng.normal(size=3)
        d_l = rng.normal(size=3)
        s = ctx.scene(
            rng.uniform(0, 1, (8, 8, 8)) * (rng.uniform(size=(8, 8, 8)) > 0.5),
            transfer={"sigma_t": [0.0, float(rng.uniform(0.1, 10))]},
            camera={"direction": list(map(float, d_v))},
            light={"direction": list(map(float, d_l)), "irradiance": [3.0, 1.0, 0.5]},
            phase={"type": "hg", "g": float(rng.uniform(-0.9, 0.9))},
            ivrom={"w_direct": 1.0, "w_indirect": 1.0},
        )
        ctx.render_all(s)
        ctx.render_all(s.with_overrides(["ivrom.w_direct=0"]), ("absorption", "direct"))
    return Check(0.0, 0.0, "random volumes, views, lights, HG phases: within the bounds")


CATALOGUE: list[StressCase] = [
    StressCase("extinction-0", "all models exactly black", _extinction(0.0)),
    StressCase("extinction-1e-8", "slab closed forms (rel 1e-3)", _extinction(1e-8)),
    StressCase("extinction-1e3", "slab closed forms (rel 1e-3)", _extinction(1e3)),
    StressCase("extinction-1e6", "slab closed forms (rel 1e-3)", _extinction(1e6)),
    StressCase("opaque-voxel", "centre pixel = a·E·p (rel 1e-3)", _opaque_voxel),
    StressCase(
        "spacing-1e-2", "slab closed forms at 100 samples/voxel (rel 1e-3)", _spacing(1e-2, 0.5)
    ),
    StressCase(
        "spacing-1e-3",
        "slab closed forms at 1000 samples/voxel (rel 1e-3)",
        _spacing(1e-3, 0.5),
        quick=False,
    ),
    StressCase(
        "spacing-4-underflow", "α → 1, exp underflows: closed forms (rel 1e-3)", _spacing(4.0, 1e6)
    ),
    StressCase(
        "float32-2000-slices", "float32 vs float64 closed form (≤ 2·N·u = 2.4e-4)", _float32_slab
    ),
    StressCase("gradient-constant", "w_direct changes nothing (rel 1e-4)", _gradient("constant")),
    StressCase("gradient-step", "finite, ≥ 0, bounded", _gradient("step")),
    StressCase("gradient-noise", "finite, ≥ 0, bounded", _gradient("noise")),
    StressCase("view-axis-aligned", "finite, ≥ 0, bounded", _axis_aligned),
    StressCase(
        "view-tie-45-xz", "no jump across the x/z tie ± 1e-6 rad (≤ interp. error)", _tie("xz")
    ),
    StressCase(
        "view-tie-45-yz",
        "no jump across the y/z tie ± 1e-6 rad (≤ interp. error)",
        _tie("yz"),
        quick=False,
    ),
    StressCase(
        "view-tie-45-xy",
        "no jump across the x/y tie ± 1e-6 rad (≤ interp. error)",
        _tie("xy"),
        quick=False,
    ),
    StressCase(
        "view-tie-anisotropic",
        "spacing 1:1:2, no jump across the voxel-scaled x/z tie (≤ interp. error)",
        _tie("xz", (1.0, 1.0, 2.0)),
    ),
    StressCase("view-tie-54.7", "no jump across the x/y/z tie ± 1e-6 (≤ interp. error)", _tie547),
    StressCase(
        "light-tie-45", "no jump where the light mode switches (≤ interp. error)", _light_tie
    ),
    StressCase("view-octants", "ball: equal mean radiance in all 8 octants (1 %)", _octants),
    StressCase("light-head-on-opposite-perpendicular", "closed forms (1 %)", _light_cases),
    StressCase("shape-1x1x1", "centre pixel closed form (rel 1e-3)", _shape((1, 1, 1))),
    StressCase("shape-1xNxN", "centre pixel closed form (rel 1e-3)", _shape((1, 9, 9))),
    StressCase("shape-2x2x2", "centre pixel closed form (rel 1e-3)", _shape((2, 2, 2))),
    StressCase("shape-7x300x13", "centre pixel closed form (rel 1e-3)", _shape((7, 300, 13))),
    StressCase(
        "spacing-anisotropic",
        "spacing 0.1:1:10, centre pixel closed form (rel 1e-3)",
        _shape((8, 8, 8), (0.1, 1.0, 10.0)),
    ),
    StressCase("specular-0", "finite, ≥ 0, bounded", _specular(0.0)),
    StressCase("specular-1e4", "finite, ≥ 0, bounded", _specular(1e4)),
    StressCase("albedo-0", "IVROM and reference exactly black", _albedo(0.0)),
    StressCase("albedo-1", "reference terminates (< 60 s), finite, ≥ 0", _albedo(1.0)),
    StressCase("irradiance-scaling", "L(kE) = k·L(E) (rel 1e-4 of peak)", _irradiance),
    StressCase("monotone-sigma", "absorption grows with σ_t scale", _monotone),
    StressCase("energy-bound", "L ≤ factor·max(E)·p·max(a) (see docstring)", _energy),
]


def run_case(case: StressCase, *, quick: bool, folder: Path) -> Outcome:
    """Run one case, catching everything it raises (an exception is a failure, not a crash)."""
    # A folder per case: volume files are named by count, and the volume loader caches by path
    # and file stamp, so two cases must never write the same name.
    ctx = StressContext(folder=Path(tempfile.mkdtemp(dir=folder)), quick=quick)
    t0 = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            check = case.run(ctx)
    except Exception as e:  # any exception is a finding: recorded, never a crash
        check = Check(math.inf, 0.0, "")
        ctx.problems.append(f"raised {type(e).__name__}: {e}")
    dev = check.deviation
    ok_dev = math.isfinite(dev) and dev <= check.tolerance
    if not math.isfinite(dev):
        ctx.problems.append(f"deviation is {dev}")
    return Outcome(
        name=case.name,
        invariant=case.invariant,
        deviation=dev,
        tolerance=check.tolerance,
        passed=ok_dev and not ctx.problems,
        detail=check.detail,
        problems=tuple(ctx.problems),
        renders=ctx.renders,
        seconds=time.perf_counter() - t0,
    )


def run_stress(*, quick: bool = False, cases: Iterable[StressCase] | None = None) -> dict[str, Any]:
    """Run the catalogue (or ``cases``) and return the ``stress.json`` data.

    Parameters
    ----------
    quick : bool
        Only the cases marked ``quick``, with smaller sweeps (under a minute).
    cases : iterable of StressCase, optional
        Instead of :data:`CATALOGUE`.
    """
    chosen = [c for c in (CATALOGUE if cases is None else cases) if c.quick or not quick]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ivrom-stress-") as tmp:
        outcomes = [run_case(c, quick=quick, folder=Path(tmp)) for c in chosen]
    return {
        "quick": quick,
        "passed": all(o.passed for o in outcomes),
        "failed": [o.name for o in outcomes if not o.passed],
        "seconds": round(time.perf_counter() - t0, 2),
        "cases": [o.to_json() for o in outcomes],
    }


def format_table(data: dict[str, Any], *, verbose: bool = False) -> list[str]:
    """The printed table of the failing cases (every case with ``verbose``): case, invariant,
    worst deviation / tolerance, status, problems; then a one-line summary."""
    shown = [c for c in data["cases"] if verbose or not c["passed"]]
    lines = (
        [f"{'case':38s} {'invariant':58s} {'deviation':>10s} {'tol':>8s}  status"] if shown else []
    )
    for c in shown:
        dev, tol = c["deviation"], c["tolerance"]
        dev_s = f"{dev:10.3g}" if isinstance(dev, float) else f"{dev:>10s}"
        tol_s = f"{tol:8.2g}" if isinstance(tol, float) else f"{tol:>8s}"
        status = "ok" if c["passed"] else "FAIL"
        lines.append(f"{c['name']:38s} {c['invariant'][:58]:58s} {dev_s} {tol_s}  {status}")
        if c["detail"]:
            lines.append(f"    {c['detail']}")
        lines.extend(f"    problem: {p}" for p in c["problems"])
    n_fail = len(data["failed"])
    lines.append(
        f"stress: {len(data['cases']) - n_fail}/{len(data['cases'])} cases passed in "
        f"{data['seconds']} s"
        + (f"; failing: {', '.join(data['failed'])}" if n_fail else "")
        + ("" if verbose else " (--verbose: every case)")
    )
    return lines
