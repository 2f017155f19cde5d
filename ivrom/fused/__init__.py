"""The fused engine: IVROM's per-slab work as compiled loops (numba).

The NumPy engine (:mod:`ivrom.compositing` with the layouts of :mod:`ivrom.classification`)
spends ~90 whole-window array passes per slab, each through memory. Here a slab is composited
tile by tile: a tile's voxel rows are classified into a small scratch buffer, then each pixel
row runs as a few short loops whose intermediates stay in cache. Classification itself moves
into the loop: a slab's σ_t, albedo, gradient and shading (Li et al. 2008, eqs. 8, 10, 12) are
computed from the scalar values as the slab is composited, so each principal axis needs only
the volume itself, laid out so that its slices' rows are contiguous (:class:`AxisVolume`),
instead of ~14–28 bytes of classified channels per voxel. The image is the NumPy engine's to
float32 rounding (``tests/test_fused.py``).

Modules, one per concept:

- :mod:`~ivrom.fused.fastmath`: float16 bits, exp / expm1 / integer powers that vectorize;
- :mod:`~ivrom.fused.transfer`: the transfer function as per-bin pieces with bends;
- :mod:`~ivrom.fused.terms`: the per-sample equations (eqs. 8, 10, 12, 15, 16, 20), each
  tested against :mod:`ivrom.equations` (eq. 19's attenuation is in :mod:`~ivrom.fused.light`);
- :mod:`~ivrom.fused.volume`: the per-axis volume layout and its preprocessing;
- :mod:`~ivrom.fused.light`: the interleaved light buffer and the light volume;
- :mod:`~ivrom.fused.slab`: compositing a view's slabs;
- :mod:`~ivrom.fused.warp`: the warp onto the camera's grid;
- :mod:`~ivrom.fused.kernel_cache`: where the compiled kernels are cached (the user's cache
  folder, keyed by the sources' content, so a fresh clone does not compile them again).
"""

# The kernel cache's locator first: every kernel below is compiled (or loaded) through it.
from ivrom.fused.kernel_cache import install

install()

from ivrom.fused.fastmath import set_threads  # noqa: E402
from ivrom.fused.light import LightBuffers, light_volume_fused  # noqa: E402
from ivrom.fused.slab import composite_fused  # noqa: E402
from ivrom.fused.volume import AxisVolume, axis_volume, gradient_peak, pad_layout  # noqa: E402
from ivrom.fused.warp import warp_fused  # noqa: E402

__all__ = [
    "AxisVolume",
    "LightBuffers",
    "axis_volume",
    "composite_fused",
    "gradient_peak",
    "light_volume_fused",
    "pad_layout",
    "set_threads",
    "warp_fused",
]
