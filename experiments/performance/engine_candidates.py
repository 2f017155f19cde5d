"""Engine candidates, measured against the fused engine on the paper workload (issue: peer speed).

The fused (numba) engine was chosen over a DrJit one by measurement. This module is the DrJit
candidate: the fused engine's slab compositing written with DrJit's LLVM backend (vectorized and
multi-threaded by DrJit, no compile step to cache, the same code would run on CUDA), for the
views the paper's Blinn–Phong baseline renders (no light buffer, no shadow, front to back). Per
slab it runs the fused engine's algorithm as two kernels: every voxel of the slab's non-empty
box classified once (transfer function, 6-neighbour gradient, Blinn–Phong, the two slices
blended), then every pixel resampled bilinearly and composited (eqs. 15–17). It produces the
fused engine's image (``tests/test_engine_candidates.py``), so its time is comparable.

:class:`DrJitEngine` is a :class:`~ivrom.engine.FusedEngine` whose ``composite`` is this one;
``ivrom bench`` times both on the same prepared volume, alternated
(:func:`compare_engines`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ivrom.engine import FusedEngine
from ivrom.fused.slab import _term_args, slab_args_at, slab_table
from ivrom.fused.transfer import table_args

__all__ = ["DrJitEngine", "compare_engines", "composite_drjit", "drjit_available"]

#: The DrJit backend the candidate runs on.
VARIANT = "llvm"


def drjit_available() -> str | None:
    """``None`` when DrJit's LLVM backend works here, else why not (one line)."""
    try:
        import drjit as dr
        import drjit.llvm as dl

        dr.eval(dl.Float(1.0) + 1.0)
    except Exception as exc:  # any failure means "not here", reported as such
        return f"drjit llvm backend unavailable: {type(exc).__name__}: {exc}".splitlines()[0]
    return None


def _classify(dl, dr, V, X, SH, P, idx):
    """σ_t and the shaded RGB of the voxels of one slice (one lane each, row-major over the
    slab's box, ``P.n_c`` columns from voxel ``(P.j0, P.c0)``): the fused engine's
    ``_fill_row``. Out-of-range voxels take the clamped voxel's colours and σ_t = 0, as the
    fused engine's pad does. Everything that changes per slab is a DrJit variable (``P``), so
    that every slab replays one compiled kernel."""
    vol, (_nk, nj, ni), strides = V
    r = dl.Int32(idx // P["n_c"])
    q = dl.Int32(idx % P["n_c"])
    j = r + P["j0"]
    i = q + P["c0"]
    inside = (j >= 0) & (j < nj) & (i >= 0) & (i < ni)
    jc = dr.clip(j, 0, nj - 1)
    ic = dr.clip(i, 0, ni - 1)
    sk, sj, si = strides

    def at(kk, jj, ii):
        return dr.gather(dl.Float, vol, dl.UInt32(kk * sk + jj * sj + ii * si))

    k = P["k"]
    v = at(k, jc, ic)
    lo, top, inv_step, step, mode = X[0]
    t = (dr.clip(v, lo, top) - lo) * inv_step
    bf = dr.floor(t)
    b = dl.UInt32(bf)
    t = (t - bf) * step
    out = []
    for c in range(4):
        val = dr.gather(dl.Float, X[2][c], b) * t + dr.gather(dl.Float, X[1][c], b)
        if mode:
            split = dr.gather(dl.Float, X[3][0], b)
            val += dr.gather(dl.Float, X[3][c + 1], b) * dr.maximum(t - split, 0.0)
        out.append(val)
    sigma = dr.select(inside, out[0], 0.0)
    if SH is None:
        return sigma, out[1], out[2], out[3]
    c_w, lk, lj, li, hk, hj, hi, inv_hk, inv_hj, inv_hi, n = SH
    fj = dr.select((jc > 0) & (jc < nj - 1), 0.5, 1.0) if nj >= 2 else dl.Float(0.0)
    fi = dr.select((i > 0) & (i < ni - 1), 0.5, 1.0)
    gk = (at(P["k_hi"], jc, ic) - at(P["k_lo"], jc, ic)) * (P["fk"] * inv_hk)
    gj = (at(k, dr.minimum(jc + 1, nj - 1), ic) - at(k, dr.maximum(jc - 1, 0), ic)) * (fj * inv_hj)
    gi = (at(k, jc, dr.clip(i + 1, 0, ni - 1)) - at(k, jc, dr.clip(i - 1, 0, ni - 1))) * (
        fi * inv_hi
    )
    rr = dr.sqrt(gk * gk + gj * gj + gi * gi)
    w = dr.minimum(rr * c_w, 1.0)
    inv = 1.0 / dr.maximum(rr, 1e-18)
    gl = dr.abs(gk * lk + gj * lj + gi * li) * inv
    gh = dr.abs(gk * hk + gj * hj + gi * hi) * inv
    # Li et al. 2008, eqs. (8) and (10), as ivrom.fused.terms.shading_at.
    shade = (gl + dr.power(gh, n) - 1.0) * w + 1.0
    return sigma, out[1] * shade, out[2] * shade, out[3] * shade


def _slab_step(V, X, SH, P, P1, img, tv, idx_c, idx_p, Wi, et, neg_ds):
    """One slab: its voxels classified (slice ``P``, blended with slice ``P1`` where the slab
    lies between two), then its pixels ``idx_p`` resampled and composited into ``img`` (3
    flat channels) and ``tv`` (transmittance) in place."""
    import drjit as dr
    import drjit.llvm as dl

    S = _classify(dl, dr, V, X, SH, P, idx_c)
    if P1 is not None:
        S1 = _classify(dl, dr, V, X, SH, P1, idx_c)
        wo = P1["w"]
        S = tuple(s * (1.0 - wo) + s1 * wo for s, s1 in zip(S, S1, strict=True))
    S = tuple(dr.detach(s) for s in S)
    dr.eval(*S)
    n_c = P["n_c"]
    b = idx_p // P["width"]
    a = idx_p % P["width"]
    c00 = b * n_c + a
    corners = (c00, c00 + n_c, c00 + 1, c00 + n_c + 1)
    fy, fx = P["fy"], P["fx"]
    wts = ((1 - fy) * (1 - fx), fy * (1 - fx), (1 - fy) * fx, fy * fx)

    def bil(ch):
        acc = dr.gather(dl.Float, ch, corners[0]) * wts[0]
        for c, wt in zip(corners[1:], wts[1:], strict=True):
            acc += dr.gather(dl.Float, ch, c) * wt
        return acc

    pix = (b + P["lo"]) * Wi + a + P["a_lo"]
    # Li et al. 2008, eqs. (15)-(17): the slab's opacity, its emission over the front.
    neg_tau = bil(S[0]) * neg_ds
    trans = dr.exp(neg_tau)
    alpha = 1.0 - trans
    t_in = dr.gather(dl.Float, tv, pix)
    t_in = dr.select(t_in >= et, t_in, 0.0)
    wgt = alpha * t_in
    for c in range(3):
        dr.scatter_add(img[c], bil(S[1 + c]) * wgt, pix)
    t_new = t_in * trans
    dr.scatter(tv, dr.select(t_new >= 1e-18, t_new, 0.0), pix)


_FROZEN: list = []


def _frozen_step():
    """:func:`_slab_step` under ``drjit.freeze``, one per process, so that its recordings (one
    per view and slab kind) are replayed across frames."""
    import drjit as dr

    if not _FROZEN:
        _FROZEN.append(dr.freeze(_slab_step, warn_after=1000, limit=256))
    return _FROZEN[0]


def _drjit_inputs(vol, table, terms) -> tuple[Any, Any, Any]:
    """The kernel's inputs as DrJit values: the volume (flat, its shape and strides in the
    view's axis order), the transfer table's scalars and columns, and the shading constants
    (None without shading)."""
    import drjit.llvm as dl

    nk, nj, ni = vol.shape
    arr = np.ascontiguousarray(vol.v, dtype=np.float32)
    s0, s1, s2 = (s // 4 for s in arr.strides)
    strides = (s1, s0, s2) if vol.swap else (s0, s1, s2)
    V = (dl.Float(arr.ravel()), (nk, nj, ni), strides)
    ta = table_args(table)
    X = (
        (*(float(x) for x in ta.tab[:4]), bool(ta.tab[4])),
        tuple(dl.Float(ta.base[:, c]) for c in range(4)),
        tuple(dl.Float(ta.slope[:, c]) for c in range(4)),
        tuple(dl.Float(ta.kink[:, c]) for c in range(5)),
    )
    SH = None
    if terms.direct and terms.shading is not None:
        # The fused engine's own per-view shading constants (ivrom.fused.slab._term_args).
        t = _term_args(vol, terms)
        SH = tuple(float(x) for x in (t.c_w, t.l_k, t.l_j, t.l_i, t.h_k, t.h_j, t.h_i))
        SH += tuple(float(x) for x in (t.inv_hk, t.inv_hj, t.inv_hi, t.n))
    return V, X, SH


def composite_drjit(vol, table, terms, kappa, plane, model, *, frozen: bool = True) -> np.ndarray:
    """The fused engine's :func:`~ivrom.fused.slab.composite_fused` for an unlit, front-to-back
    view (Blinn–Phong or absorption), in DrJit: ``(7, Hi, Wi)`` float32, direct RGB, indirect
    RGB (zero), transmittance.

    ``frozen``: replay each slab from one recorded kernel sequence (``drjit.freeze``) instead
    of tracing it again.

    Raises
    ------
    NotImplementedError
        For a lit view, an indirect term or a view composited back to front: the candidate
        covers the paper's Blinn–Phong baseline only.
    """
    import drjit as dr
    import drjit.llvm as dl

    if terms.lit or terms.indirect is not None or terms.light is not None or model.from_behind:
        raise NotImplementedError("the DrJit candidate composites unlit front-to-back views")
    nk = vol.shape[0]
    V, X, SH = _drjit_inputs(vol, table, terms)
    Hi, Wi = plane.size
    img = [dl.Float(np.zeros(Hi * Wi, np.float32)) for _ in range(3)]
    tv = dl.Float(np.ones(Hi * Wi, np.float32))
    dr.eval(*img, tv, V[0], *X[1], *X[2], *X[3])
    step = _frozen_step() if frozen else _slab_step
    aranges: dict[int, Any] = {}

    def arange(n):
        if n not in aranges:
            aranges[n] = dr.arange(dl.UInt32, n)
            dr.eval(aranges[n])
        return aranges[n]

    def slice_vars(a, j0, c0, ncols, **extra):
        fk = 0.0 if nk < 2 else (0.5 if 0 < a < nk - 1 else 1.0)
        ints = {"k": a, "k_lo": max(a - 1, 0), "k_hi": min(a + 1, nk - 1), "j0": j0, "c0": c0}
        out = {key: dl.Int32(x) for key, x in ints.items()}
        out["n_c"] = dl.UInt32(ncols)
        out["fk"] = dl.Float(fk)
        out.update(extra)
        return out

    # The fused engine's own slab geometry (ivrom.fused.slab.slab_table).
    SI, SF = slab_table(vol, terms, kappa, plane, model, None)
    for q in range(kappa.size):
        sl = slab_args_at(SI, SF, q)
        if sl is None:
            continue
        a0, a1, w = int(sl.a0), int(sl.a1), float(sl.w)
        lo, hi, a_lo, a_hi = (int(x) for x in (sl.lo, sl.hi, sl.a_lo, sl.a_hi))
        if hi <= lo or a_hi <= a_lo:
            continue
        nrows, ncols = hi - lo + 1, a_hi - a_lo + 1
        j0, cc0 = lo + int(sl.y0), a_lo + int(sl.x0)
        P = slice_vars(
            a0,
            j0,
            cc0,
            ncols,
            width=dl.UInt32(a_hi - a_lo),
            lo=dl.UInt32(lo),
            a_lo=dl.UInt32(a_lo),
            fy=dl.Float(float(sl.fy)),
            fx=dl.Float(float(sl.fx)),
        )
        P1 = slice_vars(a1, j0, cc0, ncols, w=dl.Float(w)) if w > 0 else None
        idx_c = arange(nrows * ncols)
        idx_p = arange((hi - lo) * (a_hi - a_lo))
        step(
            V,
            X,
            SH,
            P,
            P1,
            img,
            tv,
            idx_c,
            idx_p,
            Wi,
            float(model.early_termination),
            -float(model.ds_v),
        )
        if not frozen:
            dr.eval(*img, tv)
    out = np.zeros((7, Hi, Wi), dtype=np.float32)
    for c in range(3):
        out[c] = np.asarray(img[c]).reshape(Hi, Wi)
    out[6] = np.asarray(tv).reshape(Hi, Wi)
    return out


class DrJitEngine(FusedEngine):
    """The fused engine with DrJit's slab compositing (:func:`composite_drjit`), from the
    scalar volume (the fused engine's exact path, ``ivrom.normals = "exact"``)."""

    name = "drjit"

    def __init__(self, threads: int = 0):
        super().__init__(threads, normals="exact")

    def composite(
        self, prepared, vol, terms, kappa, plane, slab, light=None, light_plane=None, **_kw
    ) -> np.ndarray:
        if light is not None:
            raise NotImplementedError("the DrJit candidate composites unlit views")
        return composite_drjit(vol, prepared.table, terms, kappa, plane, slab)


def compare_engines(scenes, prepared, model: str = "blinn-phong", repeats: int = 3):
    """Frames of ``model`` with the fused engine's exact path (``ivrom.normals = "exact"``, as
    the candidate shades) and the DrJit candidate on the same prepared volume, alternated view
    by view, with the largest difference between their images.

    Returns
    -------
    dict
        ``frame_s`` per engine (min / median over views × repeats), ``ratio_median``
        (DrJit / fused), ``max_abs_diff_rel`` (relative to the fused image's peak),
        ``drjit_kernel_time`` (per view: a frame's seconds, its kernels' seconds, launches),
        ``drjit_threads``.
    """
    import drjit as dr

    from ivrom.render import render

    times: dict[str, list[float]] = {"fused": [], "drjit": []}
    diff = 0.0
    engines = {"fused": FusedEngine(normals="exact"), "drjit": DrJitEngine()}
    for scene in scenes:
        render(scene, model, prepared=prepared, engine=engines["drjit"])
    for _ in range(repeats):
        for scene in scenes:
            images = {}
            for name, engine in engines.items():
                t0 = time.perf_counter()
                images[name] = render(scene, model, prepared=prepared, engine=engine).image
                times[name].append(time.perf_counter() - t0)
            peak = float(np.abs(images["fused"]).max()) or 1.0
            diff = max(diff, float(np.abs(images["drjit"] - images["fused"]).max()) / peak)
    stats: dict[str, Any] = {
        name: {"min": min(ts), "median": float(np.median(ts))} for name, ts in times.items()
    }
    # One more DrJit frame per view with the kernel history on: how much of a frame its
    # kernels themselves take (the rest is dispatch: Python, freeze's replay, launches).
    kernel_s = []
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for scene in scenes:
            dr.kernel_history()
            t0 = time.perf_counter()
            render(scene, model, prepared=prepared, engine=engines["drjit"])
            wall = time.perf_counter() - t0
            history = dr.kernel_history()
            ms = sum(k.get("execution_time", 0.0) for k in history)
            kernel_s.append({"frame_s": wall, "kernels_s": ms / 1000.0, "launches": len(history)})
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return {
        "model": model,
        "views": len(scenes),
        "repeats": repeats,
        "frame_s": stats,
        "ratio_median": stats["drjit"]["median"] / stats["fused"]["median"],
        "max_abs_diff_rel": diff,
        "drjit_kernel_time": kernel_s,
        "drjit_threads": int(dr.thread_count()),
    }
