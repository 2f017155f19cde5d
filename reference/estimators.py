"""Mitsuba estimators of the scene's radiance, with per-pixel error bars.

Three estimators (docs/design.md §4): *single* scattering is ``volpath`` with
``max_depth = 2`` (camera ray → one scattering event → light), *multiple* is every order (the path
depth and Russian roulette chosen by :func:`roulette`), and *multiple_only* is their difference.
Single and multiple are rendered with the same seed in each pass, so their paths agree up to the
first scattering event and the difference carries only the multiple-scattering noise. Where the
albedo is zero wherever σ_t is not, every order above one vanishes: multiple equals single and is
not rendered.

Integrator: ``volpath``. With a one-channel σ_t its free-flight sampling is exact in every colour
channel, and the RGB albedo only weights the path (``σ_s / σ_t`` at a real collision), so it is
unbiased; ``volpathmis`` (spectral MIS, Miller et al. 2019) exists for spectrally varying σ_t,
agrees with it within noise on such a medium and costs more (``tests/test_reference.py``).

Noise: ``K`` passes with distinct seeds, pass ``p`` with ``n_p`` samples per pixel giving the pixel
mean ``x_p``. The reference is ``m = Σ n_p x_p / N`` (``N = Σ n_p``); the per-sample variance is
estimated by ``s² = Σ n_p (x_p − m)² / (K − 1)`` and the standard error of the mean is
``√(s² / N)`` (for equal passes: the usual ``std(x_p) / √K``).
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ivrom import budget
from ivrom.errors import InputError
from ivrom.exr import read_exr, read_rgb, write_exr
from ivrom.phase import phase_value
from ivrom.provenance import project_commit
from ivrom.scene import IvromSettings, ReferenceTable, Scene, Transfer
from ivrom.volume import declared_shape
from reference.settings import MIN_PASSES, SINGLE_DEPTH, ReferenceSettings
from reference.translate import Translation, integrator_dict, translate
from reference.variant import activate, choose_variant

__all__ = [
    "ESTIMATORS",
    "FORMAT_VERSION",
    "MIN_PASSES",
    "SINGLE_DEPTH",
    "PathTermination",
    "ReferenceResult",
    "pass_seed",
    "plan_paths",
    "read_reference_exr",
    "reference_hash",
    "reference_scene",
    "relative_stderr",
    "render_reference",
    "roulette",
    "scatterings_per_path",
    "truncation_bound",
    "write_reference_exr",
]

ESTIMATORS: tuple[str, ...] = ("single", "multiple", "multiple_only")
#: Bumped whenever the estimators or the mapping of a scene onto Mitsuba (ivrom.frames) change
#: meaning; part of the cache key. 2: the paper's view angles became the camera's own rotations.
#: 3: air between the medium and every cube face; the roulette rule of :func:`roulette`.
#: 4: the sensor tilted off exact axis directions (reference.translate.tilt_off_axes).
#: 5: above albedo 0.95 the depth cap bounds the truncation bias, and albedo 1 has none.
FORMAT_VERSION = 5

#: volpath keeps a path at Russian roulette with probability ``min(max throughput, 0.95)``.
RR_SURVIVAL_CAP = 0.95
#: Mitsuba's default first depth of Russian roulette.
MITSUBA_RR_DEPTH = 5
#: The roulette depth that switches roulette off: volpath rolls only past ``rr_depth`` (a signed
#: int in its properties, compared as uint32), and no path reaches this depth.
NO_ROULETTE = 2**31 - 1
#: Without roulette and below albedo 1, the depth cap is the smallest ``N`` with
#: ``albedo_max^N / (1 − albedo_max)`` at most this: the orders cut off then add at most this
#: fraction of ``max(E) · p_max`` to any pixel (:func:`truncation_bound`).
TRUNCATION_WEIGHT = 1e-4
#: Scattering events of a camera path per unit of optical thickness τ, in a white slab that it
#: leaves only through its faces: 2.39 at τ = 20 and 2.56 at τ = 200 in a random walk of 20 000
#: head-on paths (experiments.checks.white_slab.walk_scatterings). Diffusion theory gives
#: 1.5 (z0 + 0.71): a walk of steps of variance 2/3 per axis leaves [0, τ] from depth z after
#: 1.5 z (τ − z) steps on average, z the first collision's extrapolated depth (z0 = 1). The work
#: estimate takes 3 per unit of the medium's optical diameter, at least the slab's thickness.
SCATTERINGS_PER_OPTICAL_DEPTH = 3.0


@dataclass(frozen=True)
class PathTermination:
    """How the multiple estimator's paths end, and what that may cost in bias.

    Attributes
    ----------
    max_depth : int
        volpath's ``max_depth``: −1 for every order, else scattering orders ``1 … max_depth − 1``.
    rr_depth : int
        volpath's ``rr_depth`` (:data:`NO_ROULETTE`: none).
    rule : str
        The rule and its numbers, for the provenance.
    bias_bound : float or None
        The most the orders beyond ``max_depth`` can add to any pixel, in the units of the
        light's irradiance per steradian (:func:`truncation_bound`): 0 where no order is cut,
        ``None`` where nothing bounds it (a depth cap at albedo 1).
    """

    max_depth: int
    rr_depth: int
    rule: str
    bias_bound: float | None


def truncation_bound(albedo_max: float, max_depth: int, nee_max: float) -> float | None:
    """The largest radiance the scattering orders beyond ``max_depth`` can add to a pixel.

    In volpath the throughput after ``k`` scattering events is the product of their ``k``
    albedos (phase sampling is exact: its weight is 1), at most ``albedo_max^k``, and each event
    adds at most ``throughput · p_max · max(E)`` by next-event estimation (ratio tracking keeps
    the transmittance in [0, 1]). With a cap of ``N`` (orders up to ``N − 1`` kept) the rest add
    at most ``nee_max · Σ_{k ≥ N} albedo_max^k = nee_max · albedo_max^N / (1 − albedo_max)``.
    Roulette does not change this: it is unbiased.

    Parameters
    ----------
    albedo_max : float
        The largest albedo channel wherever σ_t is non-zero.
    max_depth : int
        −1 (every order: the bound is 0) or the cap ≥ 2.
    nee_max : float
        ``max(E) · p_max``: the largest radiance one event adds at unit throughput (1 / sr in
        the units of the irradiance).

    Returns
    -------
    float or None
        ``None`` at albedo 1 with a cap: nothing bounds the orders cut off.
    """
    if max_depth == -1:
        return 0.0
    if albedo_max >= 1.0:
        return None
    return nee_max * albedo_max**max_depth / (1.0 - albedo_max)


def _capped_depth(albedo_max: float) -> int:
    """The smallest ``N`` with ``albedo_max^N / (1 − albedo_max) ≤ TRUNCATION_WEIGHT``, or −1
    (no cap) at albedo 1 and where ``N`` would not fit volpath's int."""
    if albedo_max >= 1.0:
        return -1
    n = math.ceil(math.log(TRUNCATION_WEIGHT * (1.0 - albedo_max)) / math.log(albedo_max))
    while albedo_max**n / (1.0 - albedo_max) > TRUNCATION_WEIGHT:  # log rounding
        n += 1
    return n if n < NO_ROULETTE else -1


def _bound_text(bound: float | None, max_depth: int) -> str:
    if max_depth == -1:
        return "every order: no truncation bias"
    if bound is None:
        return f"orders >= {max_depth} cut off at albedo 1: no bound on the bias"
    return f"orders >= {max_depth} add at most {bound:.3g} to any pixel"


def roulette(
    albedo_max: float,
    max_depth: int = -1,
    rr_depth: int | None = None,
    *,
    nee_max: float = 1.0 / (4.0 * math.pi),
) -> PathTermination:
    """The multiple estimator's path depth and Russian-roulette depth, the rule that chose them
    and the bias it leaves.

    Mitsuba's roulette keeps a path with probability ``q = min(max throughput, 0.95)`` and divides
    its throughput by ``q``. Where every albedo is at most 0.95 this is analogue absorption: the
    weights stay at 1 after the first roulette, so Mitsuba's default (``rr_depth = 5``, unbounded
    depth) is kept. Above 0.95 a surviving weight grows by ``albedo / 0.95`` per bounce and the
    per-pixel standard errors become heavy-tailed: on a semi-infinite albedo-0.99 slab two seeds'
    standard errors differed 2–3×. There roulette is off, and the depth is capped at the smallest
    ``N`` with ``albedo_max^N / (1 − albedo_max) ≤ TRUNCATION_WEIGHT`` (1375 at 0.99, 16 111 at
    0.999): the bias is then at most ``TRUNCATION_WEIGHT · nee_max`` (:func:`truncation_bound`).
    At albedo 1 nothing is cut: paths end only by leaving the medium (their work is
    :func:`scatterings_per_path`), and the estimator is unbiased (docs/design.md §4.2).

    Parameters
    ----------
    albedo_max : float
        The largest albedo channel wherever σ_t is non-zero.
    max_depth : int
        −1 for every order, or an explicit cap ≥ 2 (kept; roulette off above 0.95 albedo).
    rr_depth : int, optional
        An explicit roulette depth overrides the rule.
    nee_max : float
        ``max(E) · p_max`` for :func:`truncation_bound`; default an isotropic phase and E = 1.

    Returns
    -------
    PathTermination
    """
    a = f"albedo_max {albedo_max:.8g}"
    if rr_depth is not None:
        rr, rule = rr_depth, f"roulette from depth {rr_depth} as requested"
    elif albedo_max <= RR_SURVIVAL_CAP:
        rr, rule = MITSUBA_RR_DEPTH, f"{a} <= 0.95: Mitsuba's roulette from depth 5"
    elif max_depth == -1:
        max_depth, rr = _capped_depth(albedo_max), NO_ROULETTE
        if max_depth == -1:
            rule = f"{a} > 0.95: no roulette, no depth cap (paths end by leaving the medium)"
        else:
            rule = (
                f"{a} > 0.95: no roulette, depth cap {max_depth}, the smallest N with "
                f"albedo_max^N / (1 - albedo_max) <= {TRUNCATION_WEIGHT:g}"
            )
    else:
        rr, rule = NO_ROULETTE, f"{a} > 0.95: no roulette, depth cap {max_depth} as requested"
    bound = truncation_bound(albedo_max, max_depth, nee_max)
    return PathTermination(max_depth, rr, f"{rule}; {_bound_text(bound, max_depth)}", bound)


def scatterings_per_path(termination: PathTermination, optical_diameter: float) -> float:
    """The expected scattering events of one multiple-scattering path, estimated on the high
    side: at most the depth cap, at most ``rr_depth`` plus the 1 / (1 − 0.95) = 20 bounces a
    roulette of survival ≤ 0.95 allows on average, and at most
    ``1 + SCATTERINGS_PER_OPTICAL_DEPTH · optical_diameter`` for a path that ends only by
    leaving the medium."""
    cap = math.inf if termination.max_depth == -1 else float(termination.max_depth)
    rr = termination.rr_depth + 1.0 / (1.0 - RR_SURVIVAL_CAP)
    return min(cap, rr, 1.0 + SCATTERINGS_PER_OPTICAL_DEPTH * optical_diameter)


#: Samples (pixels × spp) per ``mi.render`` call; more passes are used beyond it.
MAX_SAMPLES_PER_CALL = 1 << 24

_INTEGRATOR_NOTE = (
    "volpath: unbiased for RGB albedo with a one-channel sigma_t; volpathmis agrees within "
    "noise there and is slower"
)
_STATISTIC = "sqrt(mean(stderr^2)) / mean(mean) over all pixels and channels"


@dataclass(frozen=True)
class ReferenceResult:
    """A Mitsuba reference: per-pixel means and standard errors of each estimator.

    Attributes
    ----------
    mean, stderr : dict of str to ndarray, shape (H, W, 3), float32
        Keys ``single``, ``multiple``, ``multiple_only`` (= multiple − single); radiance in the
        units of the light's irradiance per steradian; ``stderr`` is the standard error of the mean.
    provenance : dict
        JSON-ready record of how the result was made: versions, the project's ``commit``
        (:func:`ivrom.provenance.project_commit`), variant, integrator, the ``spp`` and
        ``passes`` rendered, seeds, depths, the requested ``settings``
        (:meth:`ReferenceSettings.cache_record`), phase, seconds per estimator, medium layout,
        ``scene_toml`` (the scene as rendered: ``[ivrom]`` at its defaults, ``[reference]``
        holding the spp, passes, seed and depth of this render) and ``scene_hash`` (the hash
        the cache key takes: :func:`reference_scene`, both tables at their defaults).
    seconds : float
        Wall seconds the render took (for a cached result: when it was made).
    cached : bool
        Returned from the cache rather than rendered now.
    """

    mean: dict[str, np.ndarray]
    stderr: dict[str, np.ndarray]
    provenance: dict[str, Any] = field(repr=False)
    seconds: float
    cached: bool = False

    @property
    def single(self) -> np.ndarray:
        """Mean single scattering, (H, W, 3)."""
        return self.mean["single"]

    @property
    def multiple(self) -> np.ndarray:
        """Mean multiple scattering (all orders), (H, W, 3)."""
        return self.mean["multiple"]

    def mean_rgb(self, estimator: str) -> list[float]:
        """The image's mean colour for one estimator."""
        return [float(c) for c in self.mean[estimator].reshape(-1, 3).mean(axis=0)]


def reference_scene(scene: Scene) -> Scene:
    """The scene as the reference sees it: the ``[ivrom]`` and ``[reference]`` tables reset to
    their defaults. ``[ivrom]`` does not change the reference, so IVROM parameter changes reuse
    references; ``[reference]`` holds the estimator settings, which the cache key hashes on their
    own (as requested, not as the scene's defaults), so a setting written into the scene and the
    same setting passed as a flag give the same key. ``transfer.sigma_i_ratio`` is IVROM's alone
    (Mitsuba never reads it) and is reset too."""
    transfer = replace(scene.transfer, sigma_i_ratio=Transfer().sigma_i_ratio)
    return scene.replace(ivrom=IvromSettings(), reference=ReferenceTable(), transfer=transfer)


def reference_hash(scene: Scene) -> str:
    """The content hash of what the reference renders: :func:`reference_scene`'s, its
    ``[ivrom]`` table left out altogether (not only reset: IVROM's settings, present or future,
    never move a reference's key)."""
    return reference_scene(scene).content_hash(omit=("ivrom",))


def pass_seed(seed: int, index: int) -> int:
    """The 32-bit seed of pass ``index`` of a reference with seed ``seed``.

    Hashed rather than ``seed + index`` so that references with neighbouring seeds share no pass.
    """
    digest = hashlib.sha256(f"ivrom-reference:{seed}:{index}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def relative_stderr(mean: np.ndarray, stderr: np.ndarray) -> float:
    """The image's relative standard error: ``sqrt(mean(stderr²)) / mean(mean)``.

    The typical pixel's standard error relative to the image's mean brightness; dividing by the
    mean image rather than by each pixel keeps dark pixels from dominating. 0 for an exactly black
    image.
    """
    m = float(np.mean(mean, dtype=np.float64))
    s = float(np.sqrt(np.mean(np.square(stderr, dtype=np.float64))))
    if m <= 0.0:
        return 0.0 if s == 0.0 else math.inf
    return s / m


class _Accumulator:
    """Weighted running mean and sum of squared deviations (West 1979), float64."""

    def __init__(self) -> None:
        self.weight = 0
        self.count = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None

    def add(self, x: np.ndarray, n: int) -> None:
        x = np.asarray(x, dtype=np.float64)
        if self.mean is None:
            self.mean, self.m2 = np.zeros_like(x), np.zeros_like(x)
        self.weight += n
        self.count += 1
        delta = x - self.mean
        self.mean += delta * (n / self.weight)
        self.m2 += n * delta * (x - self.mean)

    def stderr(self) -> np.ndarray:
        if self.count < 2:
            return np.full_like(self.mean, np.inf)
        return np.sqrt(np.maximum(self.m2, 0.0) / (self.count - 1) / self.weight)


def _render(mi, mi_scene, integrator, spp: int, seed: int) -> np.ndarray:
    """One ``mi.render`` call, evaluated: on llvm/cuda ``mi.render`` is lazy, and ``np.array``
    forces the kernel to run before the clock stops (docs/design.md §4)."""
    return np.array(
        mi.render(mi_scene, integrator=integrator, spp=spp, seed=seed), dtype=np.float64
    )


def _pass_sizes(spp: int, passes: int, pixels: int) -> tuple[int, int, int]:
    """Split ``spp`` samples per pixel into at least ``passes`` passes of near-equal size, each at
    most ``MAX_SAMPLES_PER_CALL`` samples: ``(k, base, extra)``, ``k`` passes of which the first
    ``extra`` take ``base + 1`` samples per pixel and the others ``base`` (a plan, not a list:
    its size does not grow with ``spp``)."""
    per_call = max(1, MAX_SAMPLES_PER_CALL // max(pixels, 1))
    k = max(passes, -(-spp // per_call))
    base, extra = divmod(spp, k)
    return k, base, extra


def check_budget(scene: Scene, settings: ReferenceSettings) -> budget.Estimate:
    """Refuse a reference whose estimated memory or samples exceed the budget
    (:mod:`ivrom.budget`), from the declared volume shape, before Mitsuba starts.

    Raises
    ------
    InputError
    """
    c = scene.camera
    pixels = c.width * c.height
    return budget.check(
        budget.reference_estimate(
            scene.name,
            declared_shape(scene),
            pixels,
            settings.spp,
            min(settings.spp * pixels, MAX_SAMPLES_PER_CALL),
        )
    )


def plan_paths(
    scene: Scene, tr: Translation, settings: ReferenceSettings
) -> tuple[PathTermination, dict[str, Any]]:
    """The multiple estimator's :func:`roulette` for a translated scene, and its work checked
    against the budget before Mitsuba renders (:func:`ivrom.budget.scattering_estimate`).

    Returns
    -------
    (termination, work) : PathTermination, dict
        ``work``: the optical diameter, the estimated scattering events per path and in all,
        for the provenance.

    Raises
    ------
    InputError
        The estimated scattering events exceed :data:`ivrom.budget.MAX_REFERENCE_SCATTERINGS`.
    """
    # The phase function's largest value is at one end of [−1, 1], whichever its sign convention.
    p_max = max(phase_value(scene.phase.type, scene.phase.g, c) for c in (-1.0, 1.0))
    nee_max = max(scene.light.irradiance) * p_max
    termination = roulette(tr.albedo_max, settings.max_depth, settings.rr_depth, nee_max=nee_max)
    per_path = scatterings_per_path(termination, tr.optical_diameter)
    paths = scene.camera.width * scene.camera.height * settings.spp
    if tr.albedo_zero or settings.max_depth == SINGLE_DEPTH:
        per_path = 0.0  # multiple is not rendered
    detail = (
        f"{paths} paths × {per_path:.3g} scattering events each, at albedo_max "
        f"{tr.albedo_max:.8g} over optical diameter {tr.optical_diameter:.3g}"
    )
    est = budget.check(budget.scattering_estimate(scene.name, paths, per_path, detail))
    work = {
        "optical_diameter": tr.optical_diameter,
        "scatterings_per_path": per_path,
        "scatterings": est.samples,
        "max_scatterings": budget.MAX_REFERENCE_SCATTERINGS,
    }
    return termination, work


def _bound_record(termination: PathTermination, multiple: np.ndarray) -> dict[str, Any]:
    """The provenance's ``truncation_bound``: the bias bound in radiance and relative to the
    multiple image's mean (over all pixels and channels)."""
    bound = termination.bias_bound
    mean = float(np.mean(multiple, dtype=np.float64))
    rel = None if bound is None else (bound / mean if mean > 0 else (0.0 if bound == 0 else None))
    return {
        "radiance": bound,
        "relative": rel,
        "statistic": "bound / mean(multiple) over all pixels and channels; null: no bound",
    }


def _progress(total: int, enabled: bool | None):
    from tqdm import tqdm

    disable = not sys.stderr.isatty() if enabled is None else not enabled
    return tqdm(total=total, unit="pass", desc="reference", file=sys.stderr, disable=disable)


def render_reference(
    scene: Scene,
    settings: ReferenceSettings | None = None,
    *,
    variant: str | None = None,
    threads: int | None = None,
    progress: bool | None = None,
    probe_cache_dir: Path | None = None,
) -> ReferenceResult:
    """Render the Mitsuba reference of a scene: single, multiple and multiple-only scattering.

    Parameters
    ----------
    scene : Scene
        Its ``[ivrom]`` table is ignored (see :func:`reference_scene`).
    settings : ReferenceSettings, optional
        Samples, passes, seed, integrator, depths, medium layout and the stopping rule; default
        :meth:`ReferenceSettings.from_scene` (the scene's ``[reference]`` table).
    variant : str, optional
        Mitsuba variant; default :func:`reference.variant.choose_variant`.
    threads : int, optional
        DrJit worker threads (``dr.set_thread_count``); default: DrJit's (all cores).
    progress : bool, optional
        A tqdm bar over passes on stderr; default: only when stderr is a terminal.
    probe_cache_dir : Path, optional
        Where the variant probe caches its answer.

    Returns
    -------
    ReferenceResult

    Raises
    ------
    InputError
        An unusable scene or variant (impossible settings cannot be constructed).
    """
    if settings is None:
        settings = ReferenceSettings.from_scene(scene)
    check_budget(scene, settings)
    t_start = time.perf_counter()
    setup = _Setup.load(scene, settings, variant, threads, probe_cache_dir)
    setup_seconds = time.perf_counter() - t_start
    passes = _Passes(setup, settings)
    with _progress(passes.first, progress) as bar:
        passes.run(bar, t_start)
    setup.dr.sync_thread()
    total = time.perf_counter() - t_start
    mean = {k: a.mean.astype(np.float32) for k, a in passes.acc.items()}
    stderr = {k: a.stderr().astype(np.float32) for k, a in passes.acc.items()}
    if setup.skip_reason is not None:
        stderr["multiple_only"] = np.zeros_like(stderr["single"])
    seconds = {"setup": setup_seconds, **passes.seconds, "total": total}
    provenance = _provenance(scene, settings, setup, passes, threads, seconds)
    return ReferenceResult(mean=mean, stderr=stderr, provenance=provenance, seconds=total)


@dataclass(frozen=True)
class _Setup:
    """What every pass of one reference render shares: the variant, the translated scene, the
    path termination and the two integrators (:meth:`load`)."""

    variant: str
    mi: Any
    dr: Any
    ref: Scene
    tr: Translation
    termination: Any
    work: Any
    mi_scene: Any
    single_integrator: Any
    multiple_integrator: Any
    skip_reason: str | None

    @classmethod
    def load(cls, scene, settings: ReferenceSettings, variant, threads, probe_cache_dir):
        variant = choose_variant(variant, cache_dir=probe_cache_dir)
        mi = activate(variant, threads)
        import drjit as dr

        ref = reference_scene(scene)
        tr = translate(
            ref, integrator=settings.integrator, crop=settings.crop, bricks=settings.bricks
        )
        termination, work = plan_paths(ref, tr, settings)
        depth, rr = termination.max_depth, termination.rr_depth
        # Single scattering ends at depth 2, before any roulette.
        single = integrator_dict(settings.integrator, SINGLE_DEPTH, MITSUBA_RR_DEPTH)
        if tr.albedo_zero:
            skip_reason = "albedo is zero wherever sigma_t is not: multiple equals single"
        elif settings.max_depth == SINGLE_DEPTH:
            skip_reason = "max_depth is 2: multiple equals single"
        else:
            skip_reason = None
        return cls(
            variant=variant,
            mi=mi,
            dr=dr,
            ref=ref,
            tr=tr,
            termination=termination,
            work=work,
            mi_scene=mi.load_dict(tr.scene_dict),
            single_integrator=mi.load_dict(single),
            multiple_integrator=mi.load_dict(integrator_dict(settings.integrator, depth, rr)),
            skip_reason=skip_reason,
        )


class _Passes:
    """The independent passes of one reference render and their running estimators: the
    requested passes, then (with a target error) more until it or the time budget is met."""

    def __init__(self, setup: _Setup, settings: ReferenceSettings):
        self.setup, self.settings = setup, settings
        height, width = setup.ref.camera.height, setup.ref.camera.width
        self.first, self.base, self.extra = _pass_sizes(
            settings.spp, settings.passes, width * height
        )
        self.acc = {name: _Accumulator() for name in ESTIMATORS}
        self.seconds = {"single": 0.0, "multiple": 0.0}
        self.seeds: list[int] = []
        self.spp_per_pass: list[int] = []

    def one(self, n: int) -> None:
        """One pass of ``n`` spp: single and multiple with the same seed."""
        st = self.setup
        s = pass_seed(self.settings.seed, len(self.seeds))
        t0 = time.perf_counter()
        single = _render(st.mi, st.mi_scene, st.single_integrator, n, s)
        t1 = time.perf_counter()
        self.seconds["single"] += t1 - t0
        if st.skip_reason is None:
            multiple = _render(st.mi, st.mi_scene, st.multiple_integrator, n, s)
            self.seconds["multiple"] += time.perf_counter() - t1
        else:
            multiple = single
        self.acc["single"].add(single, n)
        self.acc["multiple"].add(multiple, n)
        self.acc["multiple_only"].add(multiple - single, n)
        self.seeds.append(s)
        self.spp_per_pass.append(n)

    def rel(self) -> dict[str, float]:
        """The estimators' relative standard errors so far (multiple's only if rendered)."""
        names = ("single",) if self.setup.skip_reason else ("single", "multiple")
        return {k: relative_stderr(self.acc[k].mean, self.acc[k].stderr()) for k in names}

    def run(self, bar, t_start: float) -> None:
        for i in range(self.first):
            self.one(self.base + (1 if i < self.extra else 0))
            bar.update(1)
        target = self.settings.target_rel_stderr
        if target is None:
            return
        n = self.base + (1 if self.extra else 0)
        while max(self.rel().values()) > target:
            elapsed = time.perf_counter() - t_start
            per_pass = (self.seconds["single"] + self.seconds["multiple"]) / len(self.seeds)
            if elapsed + per_pass > self.settings.budget_seconds:
                break
            bar.total += 1
            self.one(n)
            bar.update(1)


def _provenance(
    scene: Scene,
    settings: ReferenceSettings,
    setup: _Setup,
    passes: _Passes,
    threads: int | None,
    seconds: dict[str, float],
) -> dict[str, Any]:
    """The reference's record of how it was made (its EXR header and the cache's key check)."""
    mi, dr, ref, tr, termination = setup.mi, setup.dr, setup.ref, setup.tr, setup.termination
    spp = int(sum(passes.spp_per_pass))
    # The scene as rendered: [ivrom] reset as the cache sees it, [reference] holding the
    # settings this render used (reference_scene's reset of it is for the key, not the record).
    rendered = ref.replace(
        reference=ReferenceTable(
            spp=spp,
            passes=len(passes.seeds),
            seed=int(settings.seed),
            max_depth=int(settings.max_depth),
        )
    )
    skip_reason = setup.skip_reason
    return {
        "format": FORMAT_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "variant": setup.variant,
        "threads": int(dr.thread_count()) if setup.variant.startswith("llvm") else threads,
        "integrator": settings.integrator,
        "integrator_note": _INTEGRATOR_NOTE,
        "spp": spp,
        "spp_requested": int(settings.spp),
        "passes": len(passes.seeds),
        "spp_per_pass": passes.spp_per_pass,
        "seed": int(settings.seed),
        "seeds": passes.seeds,
        "max_depth": {"single": SINGLE_DEPTH, "multiple": int(termination.max_depth)},
        "max_depth_requested": int(settings.max_depth),
        "rr_depth": int(termination.rr_depth),
        "roulette": termination.rule,
        "truncation_bound": _bound_record(termination, passes.acc["multiple"].mean),
        "work": setup.work,
        "albedo_max": tr.albedo_max,
        "multiple_rendered": skip_reason is None,
        "multiple_note": skip_reason or "same seeds as single",
        "phase": {"type": ref.phase.type, "g": float(ref.phase.g)},
        "commit": project_commit(),
        "settings": settings.cache_record(),
        "scene_name": scene.name,
        "scene_hash": reference_hash(ref),
        "scene_toml": rendered.to_toml(),
        "volume_shape": list(tr.shape_zyx),
        "image": [int(ref.camera.height), int(ref.camera.width)],
        "medium": {
            **tr.summary(),
            "crop_enabled": bool(settings.crop),
            "bricks_setting": settings.bricks,
        },
        "rel_stderr": {"statistic": _STATISTIC, **passes.rel()},
        "target_rel_stderr": settings.target_rel_stderr,
        "max_seconds": settings.budget_seconds,
        "seconds": seconds,
    }


def _channels(result: ReferenceResult) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, c in enumerate("RGB"):
        out[c] = result.mean["multiple"][..., i]
    for name in ESTIMATORS:
        for i, c in enumerate("RGB"):
            out[f"{name}.{c}"] = result.mean[name][..., i]
            out[f"{name}_stderr.{c}"] = result.stderr[name][..., i]
    return out


def write_reference_exr(
    path: str | Path,
    result: ReferenceResult,
    *,
    attributes: dict[str, Any] | None = None,
    extra_channels: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a reference as one float32 EXR (atomically, via :func:`ivrom.exr.write_exr`).

    Channels: ``R, G, B`` (= multiple), and for each estimator ``single``, ``multiple``,
    ``multiple_only``: ``NAME.R/G/B`` (mean) and ``NAME_stderr.R/G/B`` (standard error of the
    mean), plus ``extra_channels`` (``ivrom compare`` adds its ``mask``). The header attribute
    ``reference`` holds the provenance as a JSON string; ``attributes`` adds others (the cache's
    request record, :mod:`reference.cache`).
    """
    channels = _channels(result)
    clash = sorted(set(channels) & set(extra_channels or {}))
    if clash:
        raise ValueError(f"extra channel {clash[0]} would replace a reference channel")
    channels.update(extra_channels or {})
    write_exr(path, channels, {**(attributes or {}), "reference": result.provenance})


def read_reference_exr(path: str | Path) -> ReferenceResult:
    """Read an EXR written by :func:`write_reference_exr`.

    Raises
    ------
    InputError
        Unreadable, not an EXR, no ``reference`` provenance, or a channel missing.
    """
    channels, header = read_exr(path)
    provenance = header.get("reference")
    if not isinstance(provenance, dict):
        raise InputError(f"EXR file {path}: no 'reference' provenance (not an ivrom reference)")
    where = f"EXR file {path}"
    mean = {k: read_rgb(channels, f"{k}.", where=where) for k in ESTIMATORS}
    stderr = {k: read_rgb(channels, f"{k}_stderr.", where=where) for k in ESTIMATORS}
    seconds = float(provenance.get("seconds", {}).get("total", 0.0))
    return ReferenceResult(mean=mean, stderr=stderr, provenance=provenance, seconds=seconds)


def as_cached(result: ReferenceResult) -> ReferenceResult:
    """The same result, marked as returned from the cache."""
    return replace(result, cached=True)
