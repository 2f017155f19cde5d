"""The reference's path termination on slabs near albedo 1: the default rule of
:func:`reference.estimators.roulette` and the rule it replaced, against the slab laws
(docs/reference.md, "Albedo near 1").

A homogeneous, isotropically scattering slab ``depth_mfp`` mean free paths deep and ``width_mfp``
wide, lit at ``μ0`` (``--lights``; 1: along the normal, 0.5: at 60°) and seen along the normal
over its central 4 × 4 pixels (40 mfp across). Each case is rendered with two seeds under each
rule of ``--rules``, one after the other:

- *before*: FORMAT_VERSION 4's rule, roulette off above albedo 0.95 and the depth capped at
  ``ceil(ln 1e-4 / ln ω)`` clipped to [64, 2048] (2048 at ω = 1), passed as an explicit
  ``max_depth``;
- *after*: the default settings (``max_depth = −1``, the rule of today).

Each result is compared with Chandrasekhar's H-function law of the semi-infinite slab and with
the finite slab's adding–doubling solution at the slab's depth
(:mod:`experiments.checks.slab_law`); σ is the pooled standard error of the 16 pixels. A random walk
(:func:`walk_scatterings`) counts the scattering events of a camera path at albedo 1.

Run: ``python -m experiments.checks.white_slab [--depth 1000 --spp 8192 --lights 1 0.5 --rules after
--threads 1]``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from experiments.checks.slab_law import finite_slab_reflectance, semi_infinite_reflectance

__all__ = ["SlabRun", "before_cap", "main", "run_case", "walk_scatterings", "white_slab_scene"]

#: The image: 4 × 4 pixels over the central 40 mean free paths.
PIXELS, EXTENT_MFP = 4, 40.0


def before_cap(omega: float) -> int:
    """FORMAT_VERSION 4's depth cap above albedo 0.95: where ``ω^cap ≤ 1e-4``, clipped to
    [64, 2048] (2048 at ω = 1, where the weight never falls)."""
    if omega >= 1.0:
        return 2048
    return int(min(max(math.ceil(math.log(1e-4) / math.log(omega)), 64), 2048))


def white_slab_scene(omega: float, mu0: float, depth_mfp: float, width_mfp: float):
    """The slab as a scene: 8³ voxels, σ_t = 1 per world unit, grey albedo ``omega``, light at
    cosine ``mu0`` in the x–z plane, camera along −z."""
    from ivrom.scene import load_scene

    sin0 = math.sqrt(max(0.0, 1.0 - mu0 * mu0))
    grey = f"[{omega},{omega},{omega}]"
    return load_scene(
        "slab",
        [
            "volume.shape=[8,8,8]",
            f"volume.spacing=[{depth_mfp / 8},{width_mfp / 8},{width_mfp / 8}]",
            "transfer.values=[0.0,1.0]",
            "transfer.sigma_t=[0.0,1.0]",
            f"transfer.albedo=[{grey},{grey}]",
            f"light.direction=[{sin0},0.0,{-mu0}]",
            "camera.direction=[0.0,0.0,-1.0]",
            f"camera.width={PIXELS}",
            f"camera.height={PIXELS}",
            f"camera.extent={EXTENT_MFP}",
        ],
    )


@dataclass(frozen=True)
class SlabRun:
    """One render: the pooled mean of the red channel over the pixels, its standard error, the
    reference's wall seconds and the depth cap it used (−1: none)."""

    omega: float
    mu0: float
    rule: str
    seed: int
    mean: float
    stderr: float
    seconds: float
    max_depth: int
    paths: int


def run_case(omega: float, mu0: float, rule: str, seed: int, args: argparse.Namespace) -> SlabRun:
    """Render one case under ``rule`` (``before`` or ``after``)."""
    from reference import ReferenceSettings, render_reference

    scene = white_slab_scene(omega, mu0, args.depth, args.width)
    max_depth = before_cap(omega) if rule == "before" else -1
    settings = ReferenceSettings(spp=args.spp, passes=args.passes, seed=seed, max_depth=max_depth)
    t0 = time.perf_counter()
    r = render_reference(scene, settings, threads=args.threads, progress=False)
    seconds = time.perf_counter() - t0
    m = r.mean["multiple"][..., 0].astype(np.float64)
    e = r.stderr["multiple"][..., 0].astype(np.float64)
    depth = int(r.provenance["max_depth"]["multiple"])
    return SlabRun(
        omega,
        mu0,
        rule,
        seed,
        m.mean(),
        math.sqrt(np.mean(e**2) / m.size),
        seconds,
        depth,
        int(r.provenance["spp"]) * m.size,
    )


def walk_scatterings(mu0: float, depth_mfp: float, paths: int, seed: int = 0) -> np.ndarray:
    """Scattering events of ``paths`` camera paths in a white, isotropically scattering slab
    ``depth_mfp`` deep, by a random walk of their depth alone: a camera path enters head-on
    (the light's angle does not change where it goes), flies an exponential free path, and
    scatters into a uniform direction cosine until it leaves through either face. A volpath path
    makes one next-event estimate per event, so this is its work (the lateral extent is infinite
    here, as the scene's is to the walk's 1e-13).

    Returns
    -------
    ndarray of int64, shape (paths,)
    """
    del mu0  # the camera, not the light, starts the path
    rng = np.random.default_rng(seed)
    z = rng.exponential(size=paths)
    n = np.zeros(paths, dtype=np.int64)
    alive = np.flatnonzero(z < depth_mfp)
    while alive.size:
        n[alive] += 1
        z[alive] += rng.uniform(-1.0, 1.0, alive.size) * rng.exponential(size=alive.size)
        alive = alive[(z[alive] > 0.0) & (z[alive] < depth_mfp)]
    return n


def _rows(runs: list[SlabRun], depth_mfp: float, events: dict[str, float]) -> list[str]:
    """The table: per case and rule, each seed's mean and σ, their agreement, the pooled mean
    against both laws, the wall seconds and the scattering events per path."""
    out = [
        "| albedo | light | rule | cap | seed A | seed B | A − B | pooled ± σ | H-law | vs H-law | "
        f"finite slab τ={depth_mfp:g} | vs finite | seconds (A, B) | µs per path |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cases = sorted({(r.omega, r.mu0, r.rule) for r in runs}, key=lambda c: (c[0], -c[1], c[2]))
    for omega, mu0, rule in cases:
        a, b = (r for r in runs if (r.omega, r.mu0, r.rule) == (omega, mu0, rule))
        law = semi_infinite_reflectance(omega, mu0, 1.0)
        finite = finite_slab_reflectance(depth_mfp, omega, mu0, 1.0)
        mean = 0.5 * (a.mean + b.mean)
        se = 0.5 * math.hypot(a.stderr, b.stderr)

        def vs(m: float, s: float, ref: float) -> str:
            return f"{100 * (m / ref - 1):+.2f} % ({(m - ref) / s:+.1f} σ)"

        light = "normal" if mu0 == 1.0 else f"{math.degrees(math.acos(mu0)):.0f}°"
        cap = "none" if a.max_depth == -1 else str(a.max_depth)
        us = 1e6 * (a.seconds + b.seconds) / (a.paths + b.paths)
        out.append(
            f"| {omega:g} | {light} | {rule} | {cap} | {a.mean:.5f} ± {a.stderr:.5f} | "
            f"{b.mean:.5f} ± {b.stderr:.5f} | "
            f"{(a.mean - b.mean) / math.hypot(a.stderr, b.stderr):+.1f} σ | "
            f"{mean:.5f} ± {se:.5f} | {law:.5f} | {vs(mean, se, law)} | {finite:.5f} | "
            f"{vs(mean, se, finite)} | {a.seconds:.0f}, {b.seconds:.0f} | {us:.0f} |"
        )
    for rule, per_path in events.items():
        out.append(f"\nScattering events per camera path ({rule}, random walk): {per_path}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.checks.white_slab", description=__doc__)
    p.add_argument("--depth", type=float, default=1000.0, help="slab depth, mean free paths")
    p.add_argument("--width", type=float, default=10000.0, help="slab width, mean free paths")
    p.add_argument("--spp", type=int, default=8192)
    p.add_argument("--passes", type=int, default=16)
    p.add_argument("--seeds", type=int, nargs=2, default=[1, 2])
    p.add_argument("--albedos", type=float, nargs="+", default=[1.0])
    p.add_argument("--lights", type=float, nargs="+", default=[1.0, 0.5], help="light cosines μ0")
    p.add_argument("--rules", nargs="+", choices=("before", "after"), default=["after"])
    p.add_argument("--walk-paths", type=int, default=20_000, help="random-walk paths, 0: none")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    runs = []
    for omega in args.albedos:
        for mu0 in args.lights:
            for rule in args.rules:
                for seed in args.seeds:
                    runs.append(run_case(omega, mu0, rule, seed, args))
                    r = runs[-1]
                    print(
                        f"albedo {omega:g} mu0 {mu0:g} {rule} seed {seed}: {r.mean:.6f} "
                        f"± {r.stderr:.6f} in {r.seconds:.1f} s (cap {r.max_depth})",
                        file=sys.stderr,
                        flush=True,
                    )
    events = {}
    if args.walk_paths and 1.0 in args.albedos:
        n = walk_scatterings(1.0, args.depth, args.walk_paths)
        summary = (
            f"mean {n.mean():.0f} ({n.mean() / args.depth:.2f} τ), median {np.median(n):.0f}, "
            f"{np.mean(n >= 2048):.3%} of paths reach 2048"
        )
        events = {f"albedo 1, {args.walk_paths} paths": summary}
    print("\n".join(_rows(runs, args.depth, events)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
