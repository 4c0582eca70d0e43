"""The simulated contact-patch scene: precomputed per-pixel surfaces, rendered by lookup.

The camera is fixed to the hub, so every pixel's ray is computed once. Per frame:

* tyre pixels (ray meets the sidewall, a face plane plus a bulge of revolution, inside
  the tyre disc and above the road) look up the wheel texture rotated by -theta(t): a
  rigid rotation, so a material point at radius r moves at omega*r, slower higher up;
* road pixels look up the road tile at the ray's road point, which only scales with the
  camera's height above the road (bounce, load-transfer drift) and shifts by the distance
  travelled; the level of detail follows each pixel's footprint so the grazing view
  does not alias;
* pixels whose ray meets the sidewall below the road level see the road instead (the
  flattened contact patch), i.e. the tyre occludes the road where both are on a ray.

Then shading (vignetting, the tyre's shadow), optional motion blur (sub-frames over the
exposure), sensor noise (a bank of seeded noise fields) and optional JPEG compression.
Rendering is deterministic in (seed, frame index / time). The per-pixel work is compiled
(drivers/sim/_render_kernels.py: lookups, blend, gains, noise and rounding in one pass
per part of the frame); this module precomputes what it looks up and where.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from drivers.sim import _render_kernels
from drivers.sim import geometry as geo
from drivers.sim.config import SceneConfig
from drivers.sim.textures import road_texture, tyre_texture
from drivers.sim.truth import TruthRow
from drivers.sim.world import World

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I32 = npt.NDArray[np.int32]

_N_NOISE_FIELDS = 8
_FAR_ROAD_M = 40.0  # cap on the road distance looked up near the horizon


@dataclass(frozen=True, slots=True)
class _RoadGroup:
    """Road pixels sharing a level-of-detail pair (k, k+1)."""

    level: int
    idx: I64  # flat pixel indices
    a: F32  # road X per metre of camera height (texels), at these pixels
    b: F32  # road Y per metre of camera height (texels)
    w: F32  # blend weight of level k+1
    gain: F32 | None = None  # static shading at these pixels


class Scene:
    """A rendered scene and its truth; `render(i)` is one frame at `time_s(i)`.

    Cheap to construct: the textures, ray maps and noise bank are built on the first
    render, so a `Scene` used only for `time_s`/`truth_at` costs no more than its `World`.
    Rendering reuses preallocated buffers (a lock serialises concurrent renders)."""

    def __init__(self, config: SceneConfig, world: World | None = None) -> None:
        if world is None:
            world = World(config)
        elif world.config != config:
            raise ValueError("Scene: the world was built from another configuration")
        self.world = world
        self.config = world.config
        self.fps = world.fps
        self.n_frames = world.n_frames
        self.kinematics = world.kinematics
        self.intrinsics = world.intrinsics
        self.side = world.side
        #: hub-frame Y of the visible sidewall face (inner face for the inboard camera)
        self.face_y_m = world.face_y_m
        self._centre = world.centre_m
        self.pose = world.pose
        self._built = False
        self._lock = threading.Lock()
        h0 = config.kinematics.height_nominal_m
        p = self.road_point_hub(self.intrinsics.cx_px, self.intrinsics.height_px - 1.0, h0)
        v = geo.image_velocity_px_s(self.intrinsics, self.pose, p, np.array([-1.0, 0.0, 0.0]))
        self._bottom_gain = abs(float(v[0]))  # px/s of road at the bottom row per m/s

    def _build(self) -> None:
        """Textures, ray maps, noise bank and render buffers (the expensive part, once)."""
        if self._built:
            return
        config = self.config
        tyre = config.tyre
        tex = config.texture
        self._road = road_texture(
            config.seed,
            stones_per_m2=tex.road_stones_per_m2,
            stone_grey_std=tex.road_stone_grey_std,
            binder_grey=tex.road_binder_grey,
            max_stone_mm=tex.road_max_stone_mm,
        )
        # the kernel's table of the levels (a padded copy: the textures are cached)
        self._road_pairs = _render_kernels.road_pairs(self._road.levels)
        self._tyre = tyre_texture(
            config.seed, tyre.outer_radius_m, tyre.rim_radius_m, tyre.shoulder_m,
            lettering_contrast=tex.tyre_lettering, dust_amount=tex.tyre_dust,
        )
        _render_kernels.warm_up()  # compiled (or loaded) now, not in the first frame
        self._build_maps()
        self._build_noise()
        self._built = True

    # -- precomputation ----------------------------------------------------------------
    def _build_maps(self) -> None:
        intr, tyre = self.intrinsics, self.config.tyre
        h, w = intr.height_px, intr.width_px
        d = self.pose.dir_to_hub(geo.pixel_rays(intr)).reshape(-1, 3)
        cx, cy, _ = self._centre
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        hits_plane, x_sw, z_sw = self._hit_sidewall(d)
        disc = hits_plane & (np.hypot(x_sw, z_sw) <= tyre.outer_radius_m)
        self._disc_idx: I64 = np.flatnonzero(disc)
        tex = self._tyre
        self._tyre_x: F32 = (x_sw[disc] / tex.texel_m).astype(np.float32)
        self._tyre_z: F32 = (z_sw[disc] / tex.texel_m).astype(np.float32)
        self._tyre_zsw_m: F64 = z_sw[disc]
        # Pre-filter the wheel texture to the pixel footprint on the sidewall (texels per
        # pixel), so the turning texture does not alias and shimmer.
        xs = x_sw.reshape(h, w)
        inside = disc.reshape(h, w)
        step = np.abs(np.diff(xs, axis=1))[inside[:, 1:] & inside[:, :-1]]
        foot = float(np.median(step)) / tex.texel_m if step.size else 1.0
        self._tyre_image: U8 = tex.image
        if foot > 1.2:
            sigma = 0.45 * math.sqrt(foot * foot - 1.0)
            self._tyre_image = cv2.GaussianBlur(tex.image, (0, 0), sigma)
        self._tyre_pairs = _render_kernels.tyre_pairs(self._tyre_image)

        # Road: the point a ray meets the road scales linearly with the camera height.
        down = dz < -1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            a_m = np.where(down, dx / -dz, 0.0)
            b_m = np.where(down, dy / -dz, 0.0)
        reach = np.hypot(a_m, b_m) * self.config.camera.height_m
        scale = np.where(reach > _FAR_ROAD_M, _FAR_ROAD_M / np.maximum(reach, 1e-9), 1.0)
        a_m, b_m = a_m * scale, b_m * scale
        # Pixels the tyre always covers (sidewall above the road level even at the lowest
        # wheel-centre height of the scene, with margin) need no road lookup.
        t_span = np.linspace(0.0, self.config.duration_s + 2.0, 20001)
        h_low = float(np.min(self.kinematics.height_m(t_span))) - 0.01
        always_tyre = disc & (z_sw > -h_low)
        down = down & ~always_tyre
        self._road_mask = down
        # Footprint (texels per pixel, geometric mean of the two image directions) at
        # nominal height picks the level of detail; clamped at the horizon.
        hc = self.config.camera.height_m
        rx = (a_m * hc).reshape(h, w)
        ry = (b_m * hc).reshape(h, w)
        du = np.hypot(np.gradient(rx, axis=1), np.gradient(ry, axis=1))
        dv = np.hypot(np.gradient(rx, axis=0), np.gradient(ry, axis=0))
        foot = np.sqrt(du * dv).ravel() / self._road.texel_m
        n_levels = len(self._road.levels)
        lod = np.clip(np.log2(np.maximum(foot, 1e-6)), 0.0, n_levels - 1 - 1e-6)
        lod = np.where(down, lod, n_levels - 1 - 1e-6)
        k = np.floor(lod).astype(np.int64)
        frac = (lod - k).astype(np.float32)
        texel = self._road.texel_m
        groups = []
        y_origin = self.face_y_m
        self._road_y0_texels = y_origin / texel
        for lv in range(n_levels - 1):
            idx = np.flatnonzero(down & (k == lv))
            if idx.size:
                groups.append(
                    _RoadGroup(
                        level=lv,
                        idx=idx,
                        a=(a_m[idx] / texel).astype(np.float32),
                        b=(b_m[idx] / texel).astype(np.float32),
                        w=frac[idx],
                    )
                )
        self._road_groups = tuple(groups)
        self._road_x0_m = cx
        self._road_y0_m = cy

        # Static shading: vignetting (distorted image radius) and the tyre's shadow on
        # the road just in front of the sidewall.
        uu, vv = np.meshgrid(np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2)
        rr = np.hypot(uu, vv) / math.hypot(w / 2, h / 2)
        gain = self.config.imaging.gain * (1.0 - self.config.imaging.vignetting * rr**2)
        ry_full = (b_m * hc + cy).reshape(h, w)  # road Y of each pixel
        shadow = self.config.imaging.contact_shadow * np.clip(
            1.0 - (ry_full - y_origin) * self.side / 0.06, 0.0, 1.0
        ) * down.reshape(h, w)
        gain_road = (gain * (1.0 - shadow)).astype(np.float32).ravel()
        self._road_groups = tuple(
            dataclasses.replace(g, gain=gain_road[g.idx]) for g in self._road_groups
        )
        self._gain_tyre: F32 = gain.astype(np.float32).ravel()[self._disc_idx]
        # Background (above the horizon, beside the tyre): the rig's underside, static.
        bg = 30.0 + 12.0 * np.sin(uu / 37.0) * np.cos(vv / 23.0)
        self._background: F32 = bg.astype(np.float32)
        self._pack()

    def _pack(self) -> None:
        """The per-frame work's layout: every road group's pixels in one set of arrays
        (the kernel's one pass; `_road_groups_k` the (level, first, end) ranges), ordered
        within a group by where they meet the road tile (cache locality of the far,
        wrapping lookups); tyre pixels by decreasing sidewall height, so the pixels above
        the road are a prefix. Only the order changes: every pixel's arithmetic is the
        same, so the image is too."""
        tw, th = self._road.size_px
        hc0 = self.config.camera.height_m
        groups, gains = [], []
        for g in self._road_groups:
            order = np.lexsort((np.mod(g.a * hc0, tw), np.floor(np.mod(g.b * hc0 / 8, th / 8))))
            assert g.gain is not None
            gains.append(g.gain[order])
            groups.append(dataclasses.replace(
                g, idx=g.idx[order], a=g.a[order], b=g.b[order], w=g.w[order], gain=gains[-1]))
        self._road_groups = tuple(groups)
        self._road_a: F32 = np.concatenate([g.a for g in groups])
        self._road_b: F32 = np.concatenate([g.b for g in groups])
        self._road_w: F32 = np.concatenate([g.w for g in groups])
        self._road_gain: F32 = np.concatenate(gains)
        self._road_idx: I32 = np.concatenate([g.idx for g in groups]).astype(np.int32)
        ends = np.cumsum([g.idx.size for g in groups], dtype=np.int64)
        self._road_groups_k: I64 = np.array(
            [(g.level, e - g.idx.size, e) for g, e in zip(groups, ends, strict=True)],
            np.int64).reshape(-1, 3)

        order = np.argsort(-self._tyre_zsw_m, kind="stable")
        #: -(sidewall height) of tyre pixels, ascending: visible iff <= the wheel height
        self._tyre_depth_m: F64 = -self._tyre_zsw_m[order]
        self._tyre_x = self._tyre_x[order]
        self._tyre_z = self._tyre_z[order]
        self._tyre_idx: I32 = self._disc_idx[order].astype(np.int32)  # flat pixel indices
        self._gain_tyre = self._gain_tyre[order]
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        self._img = np.empty(h * w, np.float32)
        self._acc = np.empty((h, w), np.float32)
        self._no_noise = np.zeros((0, 0), np.float32)

    def _build_noise(self) -> None:
        sigma = self.config.imaging.noise_sigma_dn
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        rng = np.random.default_rng([self.config.seed, 3])
        self._noise: tuple[F32, ...] = tuple(
            (sigma * rng.standard_normal((h, w))).astype(np.float32)
            for _ in range(_N_NOISE_FIELDS if sigma > 0 else 0)
        )

    # -- time --------------------------------------------------------------------------
    def time_s(self, frame_index: int) -> float:
        """Trigger (mid-exposure) time of a frame: k/fps plus the configured jitter."""
        return self.world.time_s(frame_index)

    # -- rendering ---------------------------------------------------------------------
    def render(self, frame_index: int) -> U8:
        return self.render_at(self.time_s(frame_index), noise_key=frame_index)

    def render_at(self, t_s: float, noise_key: int | None = None, out: U8 | None = None) -> U8:
        """One frame at scene time `t_s` (exposure centred on it). `noise_key` seeds the
        sensor noise (default: derived from the time). `out`: an (H, W) uint8 array to
        render into (e.g. a shared-memory slot), returned; default a new array."""
        with self._lock:
            self._build()
            return self._render_locked(t_s, noise_key, out)

    def _render_locked(self, t_s: float, noise_key: int | None, out: U8 | None) -> U8:
        im = self.config.imaging
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        if out is None:
            out = np.empty((h, w), np.uint8)
        elif out.shape != (h, w) or out.dtype != np.uint8:
            raise ValueError(f"Scene.render_at: out must be ({h}, {w}) uint8, "
                             f"got {out.shape} {out.dtype}")
        n_sub = self._n_subframes(t_s)
        if n_sub <= 1:
            img = self._render_clean(t_s)
        else:
            img = self._acc
            img.fill(0.0)
            for j in range(n_sub):
                tj = t_s + im.exposure_s * ((j + 0.5) / n_sub - 0.5)
                img += self._render_clean(tj)
        key = noise_key if noise_key is not None else round(t_s * 1e6)
        field, shift = self._no_noise, 0
        if self._noise:
            rng = np.random.default_rng([self.config.seed, 5, key])
            field = self._noise[int(rng.integers(len(self._noise)))]
            shift = int(rng.integers(field.shape[1]))
        # clip(img / n_sub + np.roll(field, shift, axis=1) + 0.5, 0, 255) as uint8, one pass
        _render_kernels.finish(img, 1.0 / n_sub, field, shift, out)
        if im.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, im.jpeg_quality])
            if ok:
                out[...] = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return out

    def _n_subframes(self, t_s: float) -> int:
        im = self.config.imaging
        if im.exposure_s <= 0:
            return 1
        if im.blur_subframes > 0:
            return im.blur_subframes
        # Enough sub-frames that the fastest road pixel moves <= ~2 px between them.
        st = self.kinematics.state(t_s)
        bottom_px_s = self._road_speed_bottom_px_s(st.speed_m_s)
        tyre_px_s = abs(st.omega_rad_s) * self.config.tyre.outer_radius_m * self.intrinsics.fx_px
        tyre_px_s /= self.config.camera.lateral_m
        blur_px = max(bottom_px_s, tyre_px_s) * im.exposure_s
        return int(min(im.max_blur_subframes, max(1, math.ceil(blur_px / 2.0))))

    def _render_clean(self, t_s: float) -> F32:
        """The noise-free frame at `t_s`, in a buffer reused by the next call."""
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        kin = self.kinematics
        height = float(kin.height_m(t_s))
        theta = float(kin.theta_rad(t_s))
        dist = float(kin.road_distance_m(t_s))
        img = self._img
        np.copyto(img, self._background.ravel())

        # Road: camera height above the road now; per pixel (float32) the tile point
        # (a hc + x_off, b hc + y_off), levels k and k+1 there, (lo + w (hi - lo)) gain.
        hc = self.config.camera.height_m + (height - self.config.kinematics.height_nominal_m)
        tw, th = self._road.size_px
        texel = self._road.texel_m
        x_off = math.fmod((dist + self._road_x0_m) / texel, tw)
        y_off = math.fmod((self._road_y0_m) / texel - self._road_y0_texels, th)
        _render_kernels.render_road(
            self._road_a, self._road_b, self._road_w, self._road_gain, self._road_idx,
            self._road_groups_k, self._road_pairs, th, tw, hc, x_off, y_off, img)

        # Tyre: rotate the wheel-fixed texture by theta; visible above the road only
        # (the first n_vis pixels, sorted by sidewall height).
        n_vis = int(np.searchsorted(self._tyre_depth_m, height, side="right"))
        _render_kernels.render_tyre(
            self._tyre_x, self._tyre_z, self._gain_tyre, self._tyre_idx, n_vis,
            math.cos(theta), math.sin(theta), self._tyre.centre_px, self._tyre_pairs,
            self._tyre_image.shape[0], self._tyre_image.shape[1], img)
        out: F32 = img.reshape(h, w)
        return out

    def face_y_at(self, r_m: F64 | float) -> F64:
        """Hub-frame Y of the sidewall surface at radius r (plane + bulge)."""
        return self.world.face_y_at(r_m)

    def _hit_sidewall(self, d: F64) -> tuple[npt.NDArray[np.bool_], F64, F64]:
        """Rays (N, 3) from the camera -> (hits, x, z) on the sidewall surface of revolution.
        Fixed-point iteration on the plane hit: the bulge's slope is small, so it contracts
        fast; 12 steps reach < 1 micrometre."""
        cx, cy, cz = self._centre
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        hits = dy * self.side < 0
        safe_dy = np.where(hits, dy, -self.side * 1.0)
        y_face = np.full(dx.shape, self.face_y_m)
        for _ in range(12):
            t = (y_face - cy) / safe_dy
            y_face = self.face_y_at(np.hypot(cx + t * dx, cz + t * dz))
        t = (y_face - cy) / safe_dy
        hits = hits & (t > 0)
        x = np.where(hits, cx + t * dx, 1e3)
        z = np.where(hits, cz + t * dz, 1e3)
        return hits, x, z

    def sidewall_point_hub(self, u_px: float, v_px: float) -> F64:
        """Where the ray of distorted pixel (u, v) meets the sidewall surface."""
        xy = geo.undistort_pixels(self.intrinsics, np.array([[u_px, v_px]], dtype=np.float64))
        d = self.pose.dir_to_hub(np.array([[xy[0, 0], xy[0, 1], 1.0]]))
        _, x, z = self._hit_sidewall(d)
        r = float(np.hypot(x[0], z[0]))
        return np.array([float(x[0]), float(self.face_y_at(r)), float(z[0])])

    # -- truth (the world's: the same with or without the pictures) ---------------------
    def contact_point_hub(self, height_m: float) -> F64:
        """The contact point: below the hub, on the sidewall surface, at the road."""
        return self.world.contact_point_hub(height_m)

    def truth(self, frame_index: int) -> TruthRow:
        return self.world.truth(frame_index)

    def truth_at(self, t_s: float, frame: int = -1) -> TruthRow:
        return self.world.truth_at(t_s, frame=frame)

    # -- helpers for tests and reports ---------------------------------------------------
    def road_point_hub(self, u_px: float, v_px: float, height_m: float) -> F64:
        """Where the ray of distorted pixel (u, v) meets the road at wheel height h."""
        xy = geo.undistort_pixels(self.intrinsics, np.array([[u_px, v_px]], dtype=np.float64))
        d = self.pose.dir_to_hub(np.array([xy[0, 0], xy[0, 1], 1.0]))
        hc = self._centre[2] + height_m
        t = hc / -d[2]
        out: F64 = self._centre + t * d
        return out

    def _road_speed_bottom_px_s(self, speed_m_s: float) -> float:
        """Horizontal image speed of the road at the bottom-centre pixel (nominal height)."""
        return self._bottom_gain * abs(speed_m_s)

    def displacement_summary(self) -> dict[str, float]:
        """Road/tyre image displacement per frame (px) over the scene, at the contact point
        and at the bottom row of the image, for reports."""
        rows = [self.truth(i) for i in range(0, self.n_frames, max(1, self.n_frames // 200))]
        road_c = [abs(r.v_road_contact_px_s) / self.fps for r in rows]
        tyre_c = [abs(r.v_tyre_contact_px_s) / self.fps for r in rows]
        bottom = [self._road_speed_bottom_px_s(r.vehicle_speed_m_s) / self.fps for r in rows]
        ys = [r.contact_y_px for r in rows]
        return {
            "road_contact_px_per_frame_min": min(road_c),
            "road_contact_px_per_frame_max": max(road_c),
            "road_bottom_px_per_frame_max": max(bottom),
            "tyre_contact_px_per_frame_min": min(tyre_c),
            "tyre_contact_px_per_frame_max": max(tyre_c),
            "contact_y_px_min": min(ys),
            "contact_y_px_max": max(ys),
        }
