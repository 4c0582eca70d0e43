"""Procedural, seeded textures: asphalt road, tyre sidewall with lettering, tread, rim.

Textures are built once per seed (and cached): a periodic road tile in world metres and
a Cartesian tyre disc in wheel-fixed metres. Contrast and scales are chosen to resemble
real footage (dark rubber with low-contrast raised lettering and dust, asphalt with
aggregate stones of 1-15 mm in a darker binder), not to be easy to track.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RoadTexture:
    """A periodic road tile; `levels[k]` is the tile low-passed for footprints of about
    2**k texels (same texel grid, so the same coordinates index every level)."""

    texel_m: float
    levels: tuple[U8, ...]

    @property
    def size_px(self) -> tuple[int, int]:  # (width = along X, height = along Y)
        h, w = self.levels[0].shape
        return w, h


@dataclass(frozen=True, slots=True)
class TyreTexture:
    """The wheel (sidewall, shoulder/tread band, rim) in wheel-fixed coordinates.
    Texel (i, j) is at x = (j - centre) * texel_m, z = (centre - i) * texel_m."""

    texel_m: float
    image: U8

    @property
    def centre_px(self) -> float:
        return (self.image.shape[0] - 1) / 2.0


def _periodic_noise(rng: np.random.Generator, shape: tuple[int, int], beta: float,
                    low_cut: float) -> F64:
    """Zero-mean, unit-std noise with a 1/f**beta spectrum, periodic on `shape`."""
    h, w = shape
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    filt = 1.0 / np.maximum(f, low_cut) ** beta
    filt[0, 0] = 0.0
    out: F64 = np.fft.irfft2(np.fft.rfft2(white) * filt, s=shape)
    out /= out.std() + 1e-12
    return out


@functools.lru_cache(maxsize=4)
def road_texture(seed: int, texel_m: float = 0.0005, size_m: tuple[float, float] = (1.6, 0.8),
                 n_levels: int = 6, stones_per_m2: float = 22000.0,
                 stone_grey_std: float = 38.0, binder_grey: float = 95.0,
                 max_stone_mm: float = 14.0) -> RoadTexture:
    rng = np.random.default_rng([seed, 1])
    w = round(size_m[0] / texel_m)
    h = round(size_m[1] / texel_m)
    # Binder: dark, with centimetre-scale mottling and fine grain.
    base = binder_grey + 14.0 * _periodic_noise(rng, (h, w), 1.0, 1.0 / 400.0)
    canvas = base.astype(np.float32)
    # Aggregate: densely packed stones of 1..14 mm (log-uniform sizes, about half the
    # surface), grey levels from dark to bright, as in a worn dense asphalt.
    area_m2 = size_m[0] * size_m[1]
    n_stones = int(stones_per_m2 * area_m2)
    sizes_mm = np.exp(rng.uniform(0.0, math.log(max(1.0, max_stone_mm)), n_stones))
    xs = rng.uniform(0, w, n_stones)
    ys = rng.uniform(0, h, n_stones)
    greys = np.clip(rng.normal(binder_grey + 23.0, stone_grey_std, n_stones), 30, 230)
    angles = rng.uniform(0, 180, n_stones)
    aspect = rng.uniform(0.45, 1.0, n_stones)
    for x, y, s, g, a, asp in zip(xs, ys, sizes_mm, greys, angles, aspect, strict=True):
        ax = max(1, round(0.5 * s * 1e-3 / texel_m))
        ay = max(1, round(ax * asp))
        for dx in (-w, 0, w):  # draw the wrapped copies so the tile stays periodic
            for dy in (-h, 0, h):
                cx, cy = round(x + dx), round(y + dy)
                if -ax - 2 <= cx <= w + ax + 2 and -ax - 2 <= cy <= h + ax + 2:
                    cv2.ellipse(canvas, (cx, cy), (ax, ay), float(a), 0, 360, float(g), -1,
                                lineType=cv2.LINE_AA)
    # Stones are not flat: shading/grain inside them and pores in the binder.
    canvas += 9.0 * _periodic_noise(rng, (h, w), 0.3, 1.0 / 8.0).astype(np.float32)
    pores = rng.random((h, w)) < 0.004
    canvas[pores] -= 45.0
    tile = np.clip(canvas, 0, 255)
    levels = []
    for k in range(n_levels):
        lv = _wrap_blur(tile, 0.6 * 2.0**k)  # ~ the pixel footprint of level k
        levels.append(np.clip(lv + 0.5, 0, 255).astype(np.uint8))
    return RoadTexture(texel_m=texel_m, levels=tuple(levels))


def _wrap_blur(img: F32, sigma: float) -> F32:
    # GaussianBlur has no BORDER_WRAP: pad periodically, blur, crop.
    pad = int(3 * sigma) + 2
    big = np.pad(img, pad, mode="wrap")
    out: F32 = cv2.GaussianBlur(big, (0, 0), sigma)[pad:-pad, pad:-pad]
    return out


@functools.lru_cache(maxsize=4)
def tyre_texture(seed: int, outer_radius_m: float, rim_radius_m: float,
                 shoulder_m: float, texel_m: float = 0.0008, lettering_contrast: float = 1.0,
                 dust_amount: float = 1.0) -> TyreTexture:
    rng = np.random.default_rng([seed, 2])
    n = 2 * math.ceil(outer_radius_m * 1.02 / texel_m) + 1
    c = (n - 1) / 2.0
    jj, ii = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    x = (jj - c) * texel_m
    z = (c - ii) * texel_m
    r = np.hypot(x, z)
    phi = np.arctan2(z, x)  # [-pi, pi]

    # Polar strip for the sidewall lettering: rows = radius, cols = arc length at the
    # middle radius, so text is written along the circumference as on a real tyre.
    r_in, r_out = rim_radius_m + 0.012, outer_radius_m - shoulder_m - 0.004
    r_mid = 0.5 * (r_in + r_out)
    strip_w = round(2 * math.pi * r_mid / texel_m)
    strip_h = max(8, round((r_out - r_in) / texel_m))
    strip8 = np.zeros((strip_h, strip_w), np.uint8)  # putText draws on 8-bit only
    words = ["RADIAL", "TUBELESS", "205/55 R16", "91V", "M+S", "DOT 4X2Y", "MAX LOAD 615 KG",
             "OUTSIDE", "E4 0212", "RIGD TEST"]
    pos = 0
    while pos < strip_w - 40:
        word = words[int(rng.integers(len(words)))]
        scale = float(rng.uniform(0.7, 1.4)) * strip_h / 60.0
        (tw, th), _ = cv2.getTextSize(word, cv2.FONT_HERSHEY_DUPLEX, scale, 2)
        y0 = int(rng.uniform(th + 2, max(th + 3, strip_h - 4)))
        cv2.putText(strip8, word, (pos, y0), cv2.FONT_HERSHEY_DUPLEX, scale,
                    float(rng.uniform(150, 255)), max(1, round(scale * 2)), cv2.LINE_AA)
        pos += tw + int(rng.uniform(20, 160))
    strip = strip8.astype(np.float32) / 255.0
    # Raised letters: a light edge on one side, dark on the other (emboss), as lit rubber.
    emboss = cv2.filter2D(strip, -1, np.array([[1, 0.0, -1]], np.float32)) * 0.5
    letters = 0.55 * strip + emboss
    # Sample the strip at (r, arc) for every Cartesian texel.
    map_x = ((phi + math.pi) / (2 * math.pi) * strip_w).astype(np.float32)
    map_y = ((r_out - r) / (r_out - r_in) * strip_h).astype(np.float32)
    lettering = cv2.remap(letters, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0.0)

    rubber = 48.0 + 7.0 * _periodic_noise(rng, (n, n), 1.2, 1.0 / 200.0)
    grain = 5.0 * _periodic_noise(rng, (n, n), 0.2, 1.0 / 6.0)
    # Dust and mud specks: thresholded blobby noise, lighter than the rubber.
    blob = _periodic_noise(rng, (n, n), 1.6, 1.0 / 60.0)
    dust = np.clip((blob - 1.3) * 60.0, 0.0, 70.0)
    specks = cv2.GaussianBlur((rng.random((n, n)) < 0.0015).astype(np.float32), (0, 0), 1.2)
    sidewall = (rubber + grain + dust_amount * (dust + 500.0 * specks)
                + 55.0 * lettering_contrast * lettering)

    # Shoulder/tread band: tread blocks and grooves across the circumference.
    arc = phi * outer_radius_m
    pitch_m = 0.028
    blockphase = np.mod(arc / pitch_m + 0.25 * np.sin(r * 300.0), 1.0)
    groove = (blockphase < 0.22) | (np.mod((outer_radius_m - r) / 0.009, 1.0) < 0.18)
    tread = np.where(groove, 22.0, 62.0) + 6.0 * grain + 0.5 * dust
    tread_zone = r > outer_radius_m - shoulder_m

    # Rim: brushed metal, bright, with spokes and bolt holes.
    spokes = np.cos(5 * phi) > 0.35
    rim = 150.0 + 25.0 * np.cos(phi * 1.0 + 0.7) + 8.0 * grain
    rim = np.where(spokes & (r > 0.35 * rim_radius_m), rim, 35.0 + 0.5 * rubber)
    bolts = np.zeros_like(r, dtype=bool)
    for k in range(5):
        a = 2 * math.pi * k / 5 + math.pi / 5
        bolts |= np.hypot(x - 0.05 * math.cos(a), z - 0.05 * math.sin(a)) < 0.009
    rim = np.where(bolts, 20.0, rim)
    rim = np.where(r < 0.03, 90.0 + 10.0 * grain, rim)
    rim_edge = (r > rim_radius_m - 0.006) & (r <= rim_radius_m)
    rim = np.where(rim_edge, 200.0, rim)

    img = np.where(r <= rim_radius_m, rim, np.where(tread_zone, tread, sidewall))
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    return TyreTexture(texel_m=texel_m, image=np.clip(img + 0.5, 0, 255).astype(np.uint8))


def checker_value(u_m: F64, v_m: F64, square_m: float, cols: int, rows: int) -> F64:
    """Intensity (0..1) of a checkerboard with `cols` x `rows` inner corners, origin at the
    first inner corner, with a white quiet zone of one square around the pattern."""
    i = np.floor(u_m / square_m)
    j = np.floor(v_m / square_m)
    inside = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1)
    black = (np.mod(i + j, 2) == 0) & inside
    margin = (i >= -2) & (i <= cols) & (j >= -2) & (j <= rows)
    out = np.where(black, 0.08, np.where(margin, 0.92, -1.0))
    return out
