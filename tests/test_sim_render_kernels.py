"""The compiled renderer (drivers/sim/_render_kernels.py) against the cv2.remap renderer.

`_RemapScene` is the renderer before the kernels (commit 67cb1f5's `Scene._render_locked`
and `_render_clean`: per level group two `cv2.remap` calls with BORDER_WRAP, the tyre's
with BORDER_REPLICATE, numpy passes around them), on the same precomputed maps; it is
checked against that renderer's pinned checksums, then the kernels are compared with it:
per sample (bilinear lookups against `cv2.remap` itself, far outside the tile too), per
finishing step (against the numpy steps) and per frame on every scenario (blur, JPEG,
lens distortion included). Required: at most 1 grey level apart, few pixels differing,
no bias; in this environment (numpy 2.4, OpenCV 5.1) they are identical, bit for bit.
"""

from __future__ import annotations

import hashlib
import math

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from drivers.sim import _render_kernels as rk
from drivers.sim.scenarios import SCENARIOS, get_scenario
from drivers.sim.scene import Scene

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

_COLS = 1024  # the reference remaps sparse lookups as (n / 1024, 1024) images


def _as_block(values: npt.NDArray[np.float32]) -> F32:
    n = values.size
    rows = max(1, -(-n // _COLS))
    out = np.zeros(rows * _COLS, np.float32)
    out[:n] = values
    return out.reshape(rows, _COLS)


class _RemapScene(Scene):
    """The cv2.remap renderer (reference only), on the scene's packed pixel arrays: the
    same layout as it had (each group padded to whole rows of 1024 lookups, padding lanes
    writing one spare pixel), Y wrapped from the first row (it skipped the near groups,
    which is only faster, never different)."""

    def _build(self) -> None:
        if self._built:
            return
        super()._build()
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        a, b, wt, gain, idx, slices = [], [], [], [], [], []
        r0 = 0
        for level, first, end in self._road_groups_k.tolist():
            blocks = [_as_block(v[first:end]) for v in (self._road_a, self._road_b,
                                                        self._road_w, self._road_gain)]
            a.append(blocks[0])
            b.append(blocks[1])
            wt.append(blocks[2])
            gain.append(blocks[3])
            pad = np.full(blocks[0].size, h * w, np.int64)
            pad[: end - first] = self._road_idx[first:end]
            idx.append(pad)
            slices.append((level, slice(r0, r0 + blocks[0].shape[0])))
            r0 += blocks[0].shape[0]
        self._ra, self._rb = np.concatenate(a), np.concatenate(b)
        self._rw, self._rgain = np.concatenate(wt), np.concatenate(gain)
        self._ridx = np.concatenate(idx)
        self._rslices = tuple(slices)
        shape = self._ra.shape
        self._mx, self._my = np.empty(shape, np.float32), np.empty(shape, np.float32)
        self._tmp = (np.empty(shape, np.float32), np.empty(shape, np.float32))
        self._exact = np.empty(shape, np.bool_)
        self._lo, self._hi = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
        self._road_val = np.empty(shape, np.float32)
        self._tx, self._tz = _as_block(self._tyre_x), _as_block(self._tyre_z)
        self._tyre_buf = tuple(np.empty_like(self._tx) for _ in range(3))
        self._tyre_val = np.empty(self._tyre_x.size, np.float32)
        self._rimg = np.empty(h * w + 1, np.float32)

    def _render_locked(self, t_s: float, noise_key: int | None, out: U8 | None) -> U8:
        im = self.config.imaging
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        n_sub = self._n_subframes(t_s)
        if n_sub <= 1:
            img = self._render_clean(t_s)
        else:
            img = self._acc
            img.fill(0.0)
            for j in range(n_sub):
                tj = t_s + im.exposure_s * ((j + 0.5) / n_sub - 0.5)
                img += self._render_clean(tj)
            np.multiply(img, 1.0 / n_sub, out=img)
        key = noise_key if noise_key is not None else round(t_s * 1e6)
        if self._noise:
            rng = np.random.default_rng([self.config.seed, 5, key])
            field = self._noise[int(rng.integers(len(self._noise)))]
            shift = int(rng.integers(field.shape[1]))
            np.add(img[:, shift:], field[:, : w - shift], out=img[:, shift:])
            np.add(img[:, :shift], field[:, w - shift:], out=img[:, :shift])
        np.add(img, 0.5, out=img)
        np.clip(img, 0, 255, out=img)
        if out is None:
            out = np.empty((h, w), np.uint8)
        np.copyto(out, img, casting="unsafe")
        if im.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, im.jpeg_quality])
            if ok:
                out[...] = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return out

    def _wrap_exactly(self, coord: F32, period: int) -> None:
        n = coord.shape[0]
        k, moved = self._tmp[0][:n], self._tmp[1][:n]
        exact = self._exact[:n]
        np.multiply(coord, np.float32(1.0 / period), out=k)
        np.floor(k, out=k)
        np.multiply(k, np.float32(period), out=k)
        np.subtract(coord, k, out=moved)
        np.add(moved, k, out=k)
        np.equal(k, coord, out=exact)
        np.copyto(coord, moved, where=exact)

    def _render_clean(self, t_s: float) -> F32:
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        kin = self.kinematics
        height = float(kin.height_m(t_s))
        theta = float(kin.theta_rad(t_s))
        dist = float(kin.road_distance_m(t_s))
        img = self._rimg
        np.copyto(img[: h * w], self._background.ravel())
        hc = self.config.camera.height_m + (height - self.config.kinematics.height_nominal_m)
        road = self._road
        tw, th = road.size_px
        texel = road.texel_m
        x_off = math.fmod((dist + self._road_x0_m) / texel, tw)
        y_off = math.fmod((self._road_y0_m) / texel - self._road_y0_texels, th)
        mx, my = self._mx, self._my
        np.multiply(self._ra, hc, out=mx)
        np.add(mx, x_off, out=mx)
        np.multiply(self._rb, hc, out=my)
        np.add(my, y_off, out=my)
        self._wrap_exactly(mx, tw)
        self._wrap_exactly(my, th)
        lo, hi = self._lo, self._hi
        for level, rows in self._rslices:
            cv2.remap(road.levels[level], mx[rows], my[rows], cv2.INTER_LINEAR, dst=lo[rows],
                      borderMode=cv2.BORDER_WRAP)
            cv2.remap(road.levels[level + 1], mx[rows], my[rows], cv2.INTER_LINEAR,
                      dst=hi[rows], borderMode=cv2.BORDER_WRAP)
        val = self._road_val
        np.subtract(hi, lo, out=val, dtype=np.float32)
        np.multiply(self._rw, val, out=val)
        np.add(lo, val, out=val, dtype=np.float32)
        np.multiply(val, self._rgain, out=val)
        img[self._ridx] = val.ravel()
        n_vis = int(np.searchsorted(self._tyre_depth_m, height, side="right"))
        if n_vis:
            rows_t = slice(0, -(-n_vis // _COLS))
            c, s = math.cos(theta), math.sin(theta)
            cc = self._tyre.centre_px
            tx, tz = self._tx[rows_t], self._tz[rows_t]
            bx, bz, b2 = (b[rows_t] for b in self._tyre_buf)
            np.multiply(tx, c, out=bx)
            np.multiply(tz, s, out=b2)
            np.subtract(bx, b2, out=bx)
            np.add(bx, cc, out=bx)
            np.multiply(tx, s, out=bz)
            np.multiply(tz, c, out=b2)
            np.add(bz, b2, out=bz)
            np.subtract(cc, bz, out=bz)
            vals = cv2.remap(self._tyre_image, bx, bz, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE).ravel()[:n_vis]
            tv = self._tyre_val[:n_vis]
            np.multiply(vals, self._gain_tyre[:n_vis], out=tv, dtype=np.float32)
            img[self._tyre_idx[:n_vis]] = tv
        out: F32 = img[: h * w].reshape(h, w)
        return out


# The cv2.remap renderer's checksums (tests/test_sim_render_exact.py as of 67cb1f5):
# frames 0, 1, 57, 150, 299 of a 3 s scene, render_at(1.2345), render_at(0.77, key 12345).
_REMAP_RENDERER = {
    "braking-ramp": ("63e6ac3a6fad718e", "a6804a1ae3a50eb4", "7102b8ae1c0e2868",
                     "0cb5be07d97ddf79", "1e6fac1ad7f594a1", "ba4dd022680eb2ce",
                     "685661d9652087ec"),
    "fast-blur": ("8ed0740226b27d0f", "dfcf39895c71a108", "5efae3d542a71a7e",
                  "3d334cffb01e4bba", "ed6ab1ac4df9e160", "75f8a3e3cdd68920",
                  "34bd227d0d21983d"),
}


def _frames(scene: Scene, frames: tuple[int, ...]) -> list[U8]:
    got = [scene.render(i) for i in frames]
    got.append(scene.render_at(1.2345))
    got.append(scene.render_at(0.77, noise_key=12345))
    return got


@pytest.mark.parametrize("name", sorted(_REMAP_RENDERER))
def test_reference_is_the_cv2_remap_renderer(name: str) -> None:
    scene = _RemapScene(get_scenario(name, duration_s=3.0))
    got = [hashlib.sha256(im.tobytes()).hexdigest()[:16]
           for im in _frames(scene, (0, 1, 57, 150, 299))]
    assert tuple(got) == _REMAP_RENDERER[name]


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_frames_equal_the_cv2_remap_renderer_to_rounding(name: str) -> None:
    config = get_scenario(name, duration_s=3.0)
    new = _frames(Scene(config), (0, 57, 150, 299))
    ref = _frames(_RemapScene(config), (0, 57, 150, 299))
    d = np.stack(new).astype(np.int16) - np.stack(ref).astype(np.int16)
    frac = float(np.mean(d != 0))
    print(f"{name}: max |diff| {int(np.abs(d).max())}, differing {frac:.2e}, "
          f"mean {float(d.mean()):+.1e}")
    assert int(np.abs(d).max()) <= 1
    assert frac < 1e-3
    assert abs(float(d.mean())) < 1e-4


def _compare(got: npt.NDArray[np.float32], want: U8) -> tuple[int, float]:
    d = got.astype(np.int16) - want.astype(np.int16)
    return int(np.abs(d).max()), float(np.mean(d != 0))


def test_road_samples_are_cv2_remap_border_wrap() -> None:
    # Level k's sample (w = 0) and k+1's (w = 1, lo + (hi - lo) exactly hi) at hc = 1,
    # offsets 0: the lookup point is (a, b) itself; inside, on the edges and far outside
    # the tile in both directions (the far road's coordinates are ~80000 texels).
    rng = np.random.default_rng(4)
    th, tw = 160, 320
    levels = [rng.integers(0, 256, (th, tw), dtype=np.uint8) for _ in range(2)]
    n = 200_000
    x = np.concatenate([rng.uniform(-3 * tw, 300 * tw, n // 2), rng.uniform(-2, tw + 1, n // 2)])
    y = np.concatenate([rng.uniform(-3 * th, 30 * th, n // 2), rng.uniform(-2, th + 1, n // 2)])
    x[:8] = [0, tw - 1, tw - 0.5, tw, -0.5, -1, 3 * tw + 0.25, -1e-3]
    y[:8] = [0, th - 1, th - 0.5, th, -0.5, -1, -th - 0.75, 1e-3]
    a, b = x.astype(np.float32), y.astype(np.float32)
    idx = np.arange(n, dtype=np.int32)
    gain = np.ones(n, np.float32)
    pairs = rk.road_pairs(levels)
    groups = np.array([[0, 0, n]], np.int64)
    for k, w in enumerate((0.0, 1.0)):
        img = np.full(n, -1.0, np.float32)
        rk.render_road(a, b, np.full(n, w, np.float32), gain, idx, groups, pairs, th, tw,
                       1.0, 0.0, 0.0, img)
        want = cv2.remap(levels[k], a.reshape(-1, 1000), b.reshape(-1, 1000), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_WRAP).ravel()
        worst, frac = _compare(img, want)
        print(f"road level {k}: max |diff| {worst}, differing {frac:.1e}")
        assert worst <= 1 and frac < 1e-3


def test_tyre_samples_are_cv2_remap_border_replicate() -> None:
    # theta = 0 (cos 1, sin 0): the lookup point is (tx + c, c - tz) in float32.
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (61, 47), dtype=np.uint8)
    n = 100_000
    cc = 23.0
    tx = rng.uniform(-40, 40, n).astype(np.float32)
    tz = rng.uniform(-45, 45, n).astype(np.float32)
    mx = (tx * np.float32(1.0) - tz * np.float32(0.0)) + np.float32(cc)
    my = np.float32(cc) - (tx * np.float32(0.0) + tz * np.float32(1.0))
    gain = np.full(n, 1.0, np.float32)
    img = np.full(n + 3, -1.0, np.float32)
    m = n - 10  # only the first m are drawn
    rk.render_tyre(tx, tz, gain, np.arange(n, dtype=np.int32), m, 1.0, 0.0, cc,
                   rk.tyre_pairs(image), 61, 47, img)
    want = cv2.remap(image, mx.reshape(-1, 1000), my.reshape(-1, 1000), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).ravel()
    worst, frac = _compare(img[:m], want[:m])
    print(f"tyre: max |diff| {worst}, differing {frac:.1e}")
    assert worst <= 1 and frac < 1e-3
    assert np.all(img[m:] == -1.0)  # the pixels past the first m untouched
    # the gain multiplies the uint8-rounded sample
    img2 = np.zeros(m, np.float32)
    rk.render_tyre(tx, tz, np.full(n, 0.75, np.float32), np.arange(n, dtype=np.int32), m,
                   1.0, 0.0, cc, rk.tyre_pairs(image), 61, 47, img2)
    np.testing.assert_array_equal(img2, img[:m] * np.float32(0.75))


def test_road_group_levels_and_scatter() -> None:
    # two groups on levels 0 and 1 of three constant levels; pixels scattered by idx
    levels = [np.full((8, 16), v, np.uint8) for v in (10, 50, 90)]
    n = 6
    a = np.linspace(-20, 40, n).astype(np.float32)
    w = np.full(n, 0.25, np.float32)
    gain = np.full(n, 2.0, np.float32)
    idx = np.array([5, 3, 9, 0, 7, 1], np.int32)
    img = np.full(10, -1.0, np.float32)
    rk.render_road(a, a, w, gain, idx, np.array([[0, 0, 2], [1, 2, 6]], np.int64),
                   rk.road_pairs(levels), 8, 16, 1.3, 2.0, 3.0, img)
    want = np.full(10, -1.0, np.float32)
    want[idx[:2]] = (10 + 0.25 * 40) * 2.0
    want[idx[2:]] = (50 + 0.25 * 40) * 2.0
    np.testing.assert_array_equal(img, want)


@pytest.mark.parametrize("shift", [0, 1, 317, 639])
@pytest.mark.parametrize("n_sub", [1, 3])
def test_finish_is_the_numpy_steps(shift: int, n_sub: int) -> None:
    rng = np.random.default_rng(shift + 10 * n_sub)
    h, w = 48, 640
    img = rng.uniform(-20, 280 * n_sub, (h, w)).astype(np.float32)
    img[0, :4] = [254.5 * n_sub, 255.5 * n_sub, -0.5 * n_sub, 0.0]
    field = (2.0 * rng.standard_normal((h, w))).astype(np.float32)
    want = img.copy()
    if n_sub > 1:
        np.multiply(want, 1.0 / n_sub, out=want)
    np.add(want[:, shift:], field[:, : w - shift], out=want[:, shift:])
    np.add(want[:, :shift], field[:, w - shift:], out=want[:, :shift])
    np.add(want, 0.5, out=want)
    np.clip(want, 0, 255, out=want)
    out = np.full((h, w), 7, np.uint8)
    rk.finish(img, 1.0 / n_sub, field, shift, out)
    np.testing.assert_array_equal(out, want.astype(np.uint8))
    # no noise field
    want = np.clip(img * np.float32(1.0 / n_sub) + np.float32(0.5), 0, 255).astype(np.uint8)
    rk.finish(img, 1.0 / n_sub, np.zeros((0, 0), np.float32), 0, out)
    np.testing.assert_array_equal(out, want)
