"""Float arithmetic for the compiled loops: float16 storage as raw bits, and exp / expm1 / powers
that inline and vectorize where numba's libm calls do not.

numba has no float16 arithmetic on the CPU, so float16 arrays travel as their uint16 bits and
are decoded here, bit for bit as :func:`ivrom.classification.as_float32` and
:func:`ivrom.classification.as_storage` do.
"""

from __future__ import annotations

import threading

import numba
import numpy as np
from numba import njit
from numba.extending import overload

__all__ = ["LOCK", "TINY", "set_threads"]

#: Values below this are flushed to zero (or held there): a float32 product that underflows
#: costs ~100× a normal one on x86 (a microcode assist), and nothing this small changes an
#: image. Its square (1e-36) is still a normal float32.
TINY = np.float32(1e-18)

#: numba's default threading layer must not be entered from two Python threads at once.
LOCK = threading.Lock()


def set_threads(n: int) -> None:
    """Worker threads for the compiled loops (capped at numba's pool size)."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def f32(x):
    """A stored value as float32: float16 bits (uint16) are decoded, float32 passes."""


@overload(f32)
def _f32_impl(x):
    from numba.core import types

    if isinstance(x, types.Integer):

        def decode(x):
            # The 15 exponent-and-mantissa bits shifted into float32's places are the value
            # times 2^-112 (non-negative data: no sign bit).
            u = np.uint32(x) & np.uint32(0x7FFF)
            return np.uint32(u << np.uint32(13)).view(np.float32) * np.float32(2.0**112)

        return decode
    return lambda x: np.float32(x)


def f32_signed(x):
    """:func:`f32` for data that may be negative (extrapolated optical depths)."""


@overload(f32_signed)
def _f32_signed_impl(x):
    from numba.core import types

    if isinstance(x, types.Integer):

        def decode(x):
            u = np.uint32(x)
            mag = np.uint32((u & np.uint32(0x7FFF)) << np.uint32(13)).view(np.float32)
            v = mag * np.float32(2.0**112)
            return -v if (u & np.uint32(0x8000)) != 0 else v

        return decode
    return lambda x: np.float32(x)


@njit(cache=True, inline="always", error_model="numpy")
def f16_bits(x):
    """float32 → float16 bits, round half to even, as ``ivrom.classification.as_storage``."""
    u = np.float32(x).view(np.uint32)
    sign = np.uint32((u >> np.uint32(16)) & np.uint32(0x8000))
    a = np.uint32(u & np.uint32(0x7FFFFFFF))
    mag = a.view(np.float32)
    h = np.int64(a) + 0x0FFF + ((np.int64(a) >> 13) & 1)
    hi = (h >> 13) - (112 << 10)
    hi = min(max(hi, 0), 0x7C00)
    # Below 2^-14: the subnormal m · 2^-24, m = round-half-even(x · 2^24); a select, not a
    # branch, so the loops around it vectorize.
    sub = np.int64(np.rint(mag * np.float32(2.0**24)))
    tiny = (0 < hi < 0x0400) or (mag > 0 and hi == 0)
    hi = sub if tiny else hi
    return np.uint16(hi) | np.uint16(sign)


def store(dst, k, j, i, x):
    """``dst[k, j, i] = x``, float16 bits (uint16) encoded, float32 as it is."""


@overload(store)
def _store_impl(dst, k, j, i, x):
    from numba.core import types

    if isinstance(dst.dtype, types.Integer):

        def put(dst, k, j, i, x):
            dst[k, j, i] = f16_bits(x)

        return put

    def put32(dst, k, j, i, x):
        dst[k, j, i] = np.float32(x)

    return put32


@njit(cache=True, inline="always", error_model="numpy")
def exp_parts(x):
    """``(2^k, expm1(r))`` with ``x = k ln 2 + r``, ``|r| ≤ ln 2 / 2``: float32 exp and expm1
    to ~1.5 ulp in a few multiplications, where numba's libm calls cost 3–7 ns a value.

    Cody–Waite reduction (ln 2 split in a 13-bit head and a tail, so ``k ln2_hi`` is exact)
    and the Taylor series of expm1 to ``r^7/7!`` (remainder below 2e-8 relative at ``|r| ≤
    0.347``). ``x`` is clamped to [−41, 88]: ``e^{−41} ≈ 1.6e-18`` is :data:`TINY`, and
    products stay clear of underflow.
    """
    x = min(max(x, np.float32(-41.0)), np.float32(88.0))
    k = np.float32(np.rint(x * np.float32(1.4426950408889634)))
    r = x - k * np.float32(0.693145751953125)
    r = r - k * np.float32(1.428606765330187e-06)
    p = np.float32(1.0 / 5040.0)
    p = p * r + np.float32(1.0 / 720.0)
    p = p * r + np.float32(1.0 / 120.0)
    p = p * r + np.float32(1.0 / 24.0)
    p = p * r + np.float32(1.0 / 6.0)
    p = p * r + np.float32(0.5)
    p = p * r * r + r
    two_k = np.uint32((np.int32(k) + 127) << 23).view(np.float32)
    return two_k, p


@njit(cache=True, inline="always", error_model="numpy")
def exp(x):
    """``e^x`` (float32)."""
    t, p = exp_parts(x)
    return t * (np.float32(1.0) + p)


@njit(cache=True, inline="always", error_model="numpy")
def expm1(x):
    """``e^x − 1`` (float32), accurate for small ``|x|``: ``2^k expm1(r) + (2^k − 1)``."""
    t, p = exp_parts(x)
    return t * p + (t - np.float32(1.0))


@njit(cache=True, inline="always", error_model="numpy")
def powi(x, n_int):
    """``x**n`` for an integer ``0 ≤ n < 2048`` by binary exponentiation over a fixed 11 bits
    (the products of :func:`ivrom.classification.power`, in its order; a fixed trip count, so
    the loops around it vectorize). Powers are held at ≥ :data:`TINY` (no subnormals), an
    absolute change below 1e-18."""
    result = np.float32(1.0)
    base = x
    for bit in range(11):
        if (n_int >> bit) & 1:
            result = max(result * base, TINY)
        base = max(base * base, TINY)
    return result


@njit(cache=True, inline="always", error_model="numpy")
def copy_clamped(dst, src, start):
    """``dst[q] = src[clip(start + q, 0, len(src) − 1)]``: a contiguous copy in the middle,
    the edge values repeated outside."""
    n, m = dst.size, src.size
    qa = min(max(-start, 0), n)
    qb = max(min(m - start, n), qa)
    for q in range(qa):
        dst[q] = src[0]
    dst[qa:qb] = src[start + qa : start + qb]
    for q in range(qb, n):
        dst[q] = src[m - 1]
