"""The simulated camera's per-pixel render arithmetic, compiled with numba.

Why: the render process shares the rig's two cores with the daemon and the measurement,
and a frame was ~4-5 ms of CPU: eleven `cv2.remap` calls (road levels k and k+1 per
level group, the tyre) and a dozen numpy passes over ~300k pixels around them (lookup
coordinates, moving them into the tile, the blend, the gains, the scatter, the noise,
the rounding), each a round trip through memory. Here each part of the frame is one
kernel: the road (coordinates, wrap, bilinear samples of both levels, blend, gain), the
tyre (rotated coordinates, bilinear sample, gain) and the finish (blur mean, noise field,
+0.5, clip, uint8). The road and the tyre go in chunks of `_CHUNK` pixels, four loops
each: coordinates to texel offsets and fractions, the texel loads, the arithmetic, the
scatter into the image; the first and third are SIMD, which the loads and the scatter
would prevent if the loops were fused.

The arithmetic is the numpy/OpenCV code's, step for step in float32 (no fast-math: no
reassociation, no contraction of numpy's separately rounded steps), so the images are
those of the cv2.remap renderer (tests/test_sim_render_kernels.py keeps it as the
reference and compares). The bilinear sample is what OpenCV 5.1's `cv2.remap`
INTER_LINEAR computes for a uint8 image and float32 maps (measured: identical on 25
million random lookups inside and far outside the tile): no 1/32 px weight table any
more, but f = x - floor(x) in float32, v0 = fma(fx, p01 - p00, p00), v1 likewise,
fma(fy, v1 - v0, v0), rounded half to even to uint8 (two roundings per step instead of
the fused multiply-add differ from it by one grey level in a few samples per million). The
road's wrap is the integer texel index modulo the tile (the sample remap's BORDER_WRAP
takes, and the one after moving a coordinate into the tile by whole tiles where that is
exact), the tyre's border replicated (BORDER_REPLICATE).

The texel loads: the tables are padded so that a pixel's 2x2 texels are always at
offsets o, o + 1, o + S, o + S + 1 (S the padded row): the road tile with its first
column and row repeated after the last (the wrap), the wheel with its border replicated
on every side; and viewed as uint16 at byte steps, so that one load gives a texel and
its right neighbour (x86 and ARM load unaligned; little-endian: the low byte is
the left texel): half the loads, the cost that remains after the SIMD loops.

Compiled once per machine (`cache=True`: under __pycache__, or NUMBA_CACHE_DIR where the
package directory is read-only); `warm_up()` compiles or loads the signatures the scene
uses, so that the first frame does not pay for it. `nogil`: a thread rendering does not
stall the others.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any, cast

import numba
import numpy as np
import numpy.typing as npt
from llvmlite import ir  # type: ignore[import-untyped]
from numba.core import types
from numba.extending import intrinsic

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]

_F32 = np.float32
# Unsigned indices in the inner loops: numba wraps negative signed indices around, a
# select per access (every index here is in range by construction).
_U = np.uintp
_CHUNK = 256  # pixels per chunk: its buffers (~6 KB) stay in L1


# -- tables (built once per scene) --------------------------------------------------------
def _pair_table(shape: tuple[int, ...]) -> tuple[U8, U16]:
    """A zeroed uint8 table of `shape` and its flat uint16 view at byte steps: element o
    is table.flat[o] + 256 table.flat[o + 1] (one spare byte after the table)."""
    if sys.byteorder != "little":
        raise RuntimeError("drivers.sim._render_kernels: texel pairs need a little-endian CPU")
    size = int(np.prod(shape))
    flat = np.zeros(size + 1, np.uint8)
    pairs: U16 = np.ndarray(shape=(size,), dtype=np.uint16, buffer=flat, strides=(1,))
    return flat[:size].reshape(shape), pairs


def road_pairs(levels: Sequence[U8]) -> U16:
    """The road levels (each th x tw) as `render_road`'s table: (n, th + 1, tw + 1), the
    first column and row again after the last (texel (x0 + 1, y0 + 1) of any wrapped
    (x0, y0) is in the table), viewed as texel pairs."""
    th, tw = levels[0].shape
    table, pairs = _pair_table((len(levels), th + 1, tw + 1))
    for k, level in enumerate(levels):
        table[k, :th, :tw] = level
    table[:, th, :tw] = table[:, 0, :tw]
    table[:, :, tw] = table[:, :, 0]
    return pairs


def tyre_pairs(image: U8) -> U16:
    """The wheel texture (h x w) as `render_tyre`'s table: (h + 2, w + 2), its border
    replicated on every side, viewed as texel pairs."""
    table, pairs = _pair_table((image.shape[0] + 2, image.shape[1] + 2))
    table[...] = np.pad(image, 1, mode="edge")
    return pairs


# -- kernels ------------------------------------------------------------------------------
def _fma32_typer(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """a b + c rounded once, in float32: LLVM's fma, the CPU's instruction (vectorised)
    where it has one, else libm's fmaf (the same value, slower)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        f32 = ir.FloatType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f32], ir.FunctionType(f32, [f32] * 3))
        return builder.call(fn, args)

    return sig, codegen


# (typed as what the compiled code calls: numba's stub types the typer's signature)
_fma32 = cast(Callable[[np.float32, np.float32, np.float32], np.float32],
              intrinsic(_fma32_typer))


@numba.njit(cache=True, nogil=True, inline="always")
def _lerp(p0: np.float32, p1: np.float32, f: np.float32) -> np.float32:
    """p0 + f (p1 - p0): the difference rounded to float32, then a fused multiply-add (as
    OpenCV's remap, measured)."""
    return _fma32(_F32(f), _F32(p1 - p0), _F32(p0))


@numba.njit(cache=True, nogil=True, inline="always")
def _wrap(i: np.int32, n: np.int32, inv_n: np.float32) -> np.int32:
    """i mod n for a texel index i (|i| < 2^24; the scene caps the road's reach at 40 m,
    ~10^5 texels): the quotient estimated in float32 (off by at most one) and corrected;
    selects, no integer division, so the loop vectorises."""
    i = np.int32(i - np.int32(np.floor(_F32(i) * inv_n)) * n)
    i = i + n if i < 0 else i
    return i - n if i >= n else i


@numba.njit(cache=True, nogil=True)
def render_road(a: F32, b: F32, w: F32, gain: F32, idx: I32, groups: npt.NDArray[np.int64],
                pairs: U16, th: int, tw: int, hc: float, x_off: float, y_off: float,
                img: F32) -> None:
    """The road pixels into `img` (flat): pixel i looks up the tile at
    (a_i hc + x_off, b_i hc + y_off) (texels, wrapped into the th x tw tile) in levels k
    and k+1, lo and hi rounded to integers as remap's uint8 output, then
    img[idx_i] = (lo + w_i (hi - lo)) gain_i. `pairs`: `road_pairs(levels)`;
    `groups` rows are (k, first, end) ranges of the pixel arrays."""
    th32, tw32 = np.int32(th), np.int32(tw)
    row = tw32 + np.int32(1)  # padded row
    plane = (th + 1) * (tw + 1)
    inv_tw, inv_th = _F32(1.0 / tw), _F32(1.0 / th)
    hc32, xo32, yo32 = _F32(hc), _F32(x_off), _F32(y_off)
    off = np.empty(_CHUNK, np.int32)  # texel (x0, y0) in the padded plane
    fx = np.empty(_CHUNK, np.float32)
    fy = np.empty(_CHUNK, np.float32)
    # texel pairs: level k rows y0, y0 + 1, then level k+1's (1-D each: a 2-D index keeps
    # the arithmetic loop from vectorising)
    q = np.empty((4, _CHUNK), np.uint16)
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    val = np.empty(_CHUNK, np.float32)
    for g in range(groups.shape[0]):
        base = _U(groups[g, 0] * plane)  # level k's plane; k+1's is the next
        for c0 in range(groups[g, 1], groups[g, 2], _CHUNK):
            n = min(_CHUNK, groups[g, 2] - c0)
            for j in range(n):
                uj, ui = _U(j), _U(c0 + j)
                x = _F32(_F32(a[ui] * hc32) + xo32)
                y = _F32(_F32(b[ui] * hc32) + yo32)
                x0 = np.floor(x)
                y0 = np.floor(y)
                fx[uj] = _F32(x - x0)
                fy[uj] = _F32(y - y0)
                off[uj] = (_wrap(np.int32(y0), th32, inv_th) * row
                           + _wrap(np.int32(x0), tw32, inv_tw))
            for j in range(n):
                uj = _U(j)
                o = base + _U(off[uj])
                q0[uj] = pairs[o]
                q1[uj] = pairs[o + _U(row)]
                q2[uj] = pairs[o + _U(plane)]
                q3[uj] = pairs[o + _U(plane + row)]
            for j in range(n):
                uj, ui = _U(j), _U(c0 + j)
                f, e = fx[uj], fy[uj]
                r0, r1, r2, r3 = q0[uj], q1[uj], q2[uj], q3[uj]
                # each level's sample rounded as remap's uint8 result (a convex
                # combination of 0..255 values: nothing to clip)
                lo = np.rint(_lerp(_lerp(_F32(r0 & 255), _F32(r0 >> 8), f),
                                   _lerp(_F32(r1 & 255), _F32(r1 >> 8), f), e))
                hi = np.rint(_lerp(_lerp(_F32(r2 & 255), _F32(r2 >> 8), f),
                                   _lerp(_F32(r3 & 255), _F32(r3 >> 8), f), e))
                val[uj] = _F32(_F32(lo + _F32(w[ui] * _F32(hi - lo))) * gain[ui])
            for j in range(n):
                img[_U(idx[_U(c0 + j)])] = val[_U(j)]


@numba.njit(cache=True, nogil=True)
def render_tyre(tx: F32, tz: F32, gain: F32, idx: I32, n: int, cos_t: float, sin_t: float,
                centre_px: float, pairs: U16, ih: int, iw: int, img: F32) -> None:
    """The first `n` tyre pixels into `img` (flat): wheel-texture coordinates rotated by
    theta, x = tx cos - tz sin + c, y = c - (tx sin + tz cos), sampled bilinearly in the
    ih x iw texture with its border replicated, rounded to an integer (remap's uint8),
    times the gain. `pairs`: `tyre_pairs(texture)`."""
    row = np.int32(iw + 2)  # padded row
    ih32, iw32 = np.int32(ih), np.int32(iw)
    c32, s32, cc32 = _F32(cos_t), _F32(sin_t), _F32(centre_px)
    off = np.empty(_CHUNK, np.int32)
    fx = np.empty(_CHUNK, np.float32)
    fy = np.empty(_CHUNK, np.float32)
    q = np.empty((2, _CHUNK), np.uint16)
    q0, q1 = q[0], q[1]
    val = np.empty(_CHUNK, np.float32)
    one = np.int32(1)
    for c0 in range(0, n, _CHUNK):
        m = min(_CHUNK, n - c0)
        for j in range(m):
            uj, ui = _U(j), _U(c0 + j)
            x = _F32(_F32(_F32(tx[ui] * c32) - _F32(tz[ui] * s32)) + cc32)
            y = _F32(cc32 - _F32(_F32(tx[ui] * s32) + _F32(tz[ui] * c32)))
            x0 = np.floor(x)
            y0 = np.floor(y)
            fx[uj] = _F32(x - x0)
            fy[uj] = _F32(y - y0)
            # texel (x0, y0) is padded (x0 + 1, y0 + 1); beyond the border both texels
            # of a pair are the border's, as remap's BORDER_REPLICATE
            xp = min(max(np.int32(x0), -one), iw32 - one) + one
            yp = min(max(np.int32(y0), -one), ih32 - one) + one
            off[uj] = yp * row + xp
        for j in range(m):
            uj = _U(j)
            o = _U(off[uj])
            q0[uj] = pairs[o]
            q1[uj] = pairs[o + _U(row)]
        for j in range(m):
            uj, ui = _U(j), _U(c0 + j)
            f, e = fx[uj], fy[uj]
            r0, r1 = q0[uj], q1[uj]
            v = np.rint(_lerp(_lerp(_F32(r0 & 255), _F32(r0 >> 8), f),
                              _lerp(_F32(r1 & 255), _F32(r1 >> 8), f), e))
            val[uj] = _F32(v * gain[ui])
        for j in range(m):
            img[_U(idx[_U(c0 + j)])] = val[_U(j)]


@numba.njit(cache=True, nogil=True, inline="always")
def _finish_span(img: F32, s32: np.float32, field: F32, out: U8, c0: int, c1: int,
                 f0: int, noisy: bool) -> None:
    """out[c] for c in c0..c1 - 1 of one row, the noise from field[f0 + c - c0]."""
    for c in range(c0, c1):
        v = _F32(img[_U(c)] * s32)  # (times 1: exact)
        if noisy:
            v = _F32(v + field[_U(f0 + c - c0)])
        v = _F32(v + _F32(0.5))
        v = min(max(v, _F32(0.0)), _F32(255.0))
        out[_U(c)] = np.uint8(v)  # truncation, as numpy's unsafe cast


@numba.njit(cache=True, nogil=True)
def finish(img: F32, scale: float, field: F32, shift: int, out: U8) -> None:
    """out = uint8(clip(img scale + roll(field, shift, axis=1) + 0.5, 0, 255)) in float32
    steps (scale 1: a single frame; 1/n: the blur's mean of n sub-frames); an empty
    `field`: no noise. Per row two contiguous spans (the roll's two halves)."""
    h, wd = out.shape
    s32 = _F32(scale)
    noisy = field.size > 0
    for r in range(h):
        ur = _U(r)
        img_r, out_r = img[ur], out[ur]
        field_r = field[ur] if noisy else field.reshape(-1)
        _finish_span(img_r, s32, field_r, out_r, shift, wd, 0, noisy)
        _finish_span(img_r, s32, field_r, out_r, 0, shift, wd - shift, noisy)


def warm_up() -> None:
    """Compile (or load from the cache) the scene's signatures before the first frame."""
    f32 = np.zeros(4, np.float32)
    i32 = np.zeros(4, np.int32)
    img = np.zeros(5, np.float32)
    road = road_pairs([np.zeros((3, 4), np.uint8)] * 2)
    render_road(f32, f32, f32, f32, i32, np.array([[0, 0, 4]], np.int64), road, 3, 4,
                1.0, 0.5, 0.5, img)
    tyre = tyre_pairs(np.zeros((3, 3), np.uint8))
    render_tyre(f32, f32, f32, i32, 4, 1.0, 0.0, 1.0, tyre, 3, 3, img)
    img2 = np.zeros((2, 3), np.float32)
    finish(img2, 1.0, img2, 1, np.zeros((2, 3), np.uint8))
    finish(img2, 1.0, np.zeros((0, 0), np.float32), 0, np.zeros((2, 3), np.uint8))
