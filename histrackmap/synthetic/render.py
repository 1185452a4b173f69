"""Camera images rendered from a vector map by ground-plane ray casting.

Every pixel's ray (pinhole intrinsics, camera -> ego extrinsics) is intersected with the ego's
ground plane z = 0 once per camera; a frame then only maps those fixed ego-frame ground points
through the ego pose into a painted BEV texture and samples it with `cv2.remap`. Two texture
levels are kept around the ego (fine 5 cm near the car, coarse 25 cm further out, blended by the
pixel's lateral footprint) and repainted only when the ego has moved far enough. Above the horizon
is a sky gradient; distance haze, vignetting, exposure, texture and sensor noise vary per scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from histrackmap.geometry import exact
from histrackmap.synthetic.elements import FloatArray
from histrackmap.synthetic.paint import PaintMap, TilePainter


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera: image size, intrinsics (px) and camera -> ego pose."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    ego_SE3_cam: tuple[float, ...]  # 16 values, row-major 4x4

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera {self.name}: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"camera {self.name}: focal lengths must be positive, got {self.fx}, {self.fy}")
        if len(self.ego_SE3_cam) != 16:
            raise ValueError(f"camera {self.name}: ego_SE3_cam needs 16 values, got {len(self.ego_SE3_cam)}")

    @property
    def K(self) -> FloatArray:  # noqa: N802
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def ego_SE3_cam_matrix(self) -> FloatArray:
        return np.asarray(self.ego_SE3_cam, dtype=np.float64).reshape(4, 4)

    @classmethod
    def from_matrices(cls, name: str, width: int, height: int, K: FloatArray, ego_SE3_cam: FloatArray) -> "PinholeCamera":  # noqa: N803
        K = np.asarray(K, dtype=np.float64)
        return cls(name, int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                   tuple(float(v) for v in np.asarray(ego_SE3_cam, dtype=np.float64).ravel()))


@dataclass(frozen=True)
class RenderStyle:
    """Per-scene look: surface colours (RGB), sky, exposure, texture and noise strength."""

    asphalt: tuple[int, int, int] = (88, 88, 90)
    sidewalk: tuple[int, int, int] = (168, 165, 158)
    grass: tuple[int, int, int] = (84, 112, 64)
    curb: tuple[int, int, int] = (196, 194, 188)
    white: tuple[int, int, int] = (232, 232, 226)
    yellow: tuple[int, int, int] = (236, 190, 48)
    crosswalk: tuple[int, int, int] = (228, 228, 222)
    sky_top: tuple[int, int, int] = (110, 150, 205)
    sky_horizon: tuple[int, int, int] = (200, 212, 226)
    exposure: float = 1.0
    texture_strength: float = 0.08
    noise_sigma: float = 2.5
    haze_m: float = 220.0
    seed: int = 0

    @classmethod
    def from_seed(cls, seed: int) -> "RenderStyle":
        rng = np.random.default_rng([seed, 0x57E1])

        def jitter(rgb: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
            shift = rng.uniform(-amount, amount) + rng.uniform(-amount / 4, amount / 4, 3)
            return tuple(int(np.clip(c + s, 0, 255)) for c, s in zip(rgb, shift))

        overcast = rng.random() < 0.35
        sky_top = (150, 158, 168) if overcast else (100 + int(rng.integers(0, 30)), 145 + int(rng.integers(0, 20)), 205)
        return cls(
            asphalt=jitter((88, 88, 90), 14), sidewalk=jitter((168, 165, 158), 12), grass=jitter((84, 112, 64), 14),
            curb=jitter((196, 194, 188), 8), white=jitter((232, 232, 226), 6), yellow=jitter((236, 190, 48), 8),
            crosswalk=jitter((228, 228, 222), 6), sky_top=sky_top,
            sky_horizon=(196, 200, 206) if overcast else (198, 212, 228),
            exposure=float(rng.uniform(0.85, 1.12)), texture_strength=float(rng.uniform(0.04, 0.11)),
            noise_sigma=float(rng.uniform(0.8, 2.0)), haze_m=float(rng.uniform(180.0, 320.0)), seed=int(seed))

    def colors(self) -> dict[str, tuple[int, int, int]]:
        return {"sidewalk": self.sidewalk, "asphalt": self.asphalt, "curb": self.curb, "crosswalk": self.crosswalk,
                "white": self.white, "yellow": self.yellow}


@dataclass(frozen=True)
class RenderConfig:
    """Texture levels: square tiles of `tile_px` texels, a window of `*_tiles` tiles per side."""

    fine_res_m: float = 0.05
    fine_tiles: int = 12  # 12 x 12.8 m = 153.6 m window
    coarse_res_m: float = 0.25
    coarse_tiles: int = 6  # 6 x 64 m = 384 m window
    tile_px: int = 256
    coarse_supersample: int = 3  # coarse tiles drawn 3x finer and area-averaged (thin paint stays continuous)
    fine_radius_m: float = 35.0  # fine texture within this ground distance ...
    fine_footprint_m: float = 0.05  # ... fading out as the lateral pixel footprint grows past this
    max_ground_m: float = 100.0  # beyond: plain far ground in haze (under a degree below the horizon)
    noise_bank: int = 12  # sensor-noise frames kept per image size

    def __post_init__(self) -> None:
        if not (0 < self.fine_res_m < self.coarse_res_m):
            raise ValueError(f"RenderConfig: need 0 < fine_res_m < coarse_res_m, got {self.fine_res_m}, {self.coarse_res_m}")
        for name, tiles, res, radius in (("fine", self.fine_tiles, self.fine_res_m, self.fine_radius_m),
                                         ("coarse", self.coarse_tiles, self.coarse_res_m, self.max_ground_m)):
            if self.drift_m(tiles, res, radius) <= 0:
                raise ValueError(f"RenderConfig: the {name} window ({tiles} tiles of {self.tile_px * res:g} m) "
                                 f"is too small for a {radius:g} m radius")

    def drift_m(self, tiles: int, res_m: float, radius_m: float) -> float:
        """How far the ego may move from a window's centre before it is rebuilt."""
        return tiles * self.tile_px * res_m / 2.0 - radius_m - self.tile_px * res_m - 1.0


def _periodic_noise(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """Tileable smooth noise, zero mean, unit std (white noise low-passed in Fourier space)."""
    white = rng.standard_normal((size, size))
    freq = np.fft.fftfreq(size)
    gain = np.exp(-2.0 * (np.pi * sigma_px) ** 2 * (freq[:, None] ** 2 + freq[None, :] ** 2))
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * gain))
    return ((smooth - smooth.mean()) / (smooth.std() + 1e-12)).astype(np.float32)


class _Level:
    """A texture window assembled from world-aligned tiles, each painted once per scene."""

    def __init__(self, painter: TilePainter, res_m: float, tiles: int, tile_px: int, drift_m: float, factor: np.ndarray):
        self.painter, self.res_m, self.tiles, self.tile_px, self.drift_m = painter, res_m, tiles, tile_px, drift_m
        self.tile_m = tile_px * res_m
        self.factor = factor
        self.cache: dict[tuple[int, int], np.ndarray] = {}
        self.origin_xy: FloatArray | None = None
        self.center_xy: FloatArray | None = None
        self.image: np.ndarray | None = None
        self.first_tile: tuple[int, int] | None = None  # (i, j) of the window's south-west tile

    def tile(self, i: int, j: int) -> np.ndarray:
        key = (i, j)
        if key not in self.cache:
            origin = np.array([i * self.tile_m, (j + 1) * self.tile_m])
            image = self.painter.paint(origin, self.tile_px)
            self.cache[key] = cv2.multiply(image, self.factor, scale=1.0 / 128.0, dtype=cv2.CV_8U)
        return self.cache[key]

    def ensure(self, ego_xy: FloatArray) -> None:
        if self.image is not None and np.max(np.abs(self.center_xy - ego_xy)) <= self.drift_m:
            return
        i0 = int(np.floor(ego_xy[0] / self.tile_m)) - self.tiles // 2
        j0 = int(np.floor(ego_xy[1] / self.tile_m)) - self.tiles // 2
        if self.image is not None and (i0, j0) == self.first_tile:
            return  # same tiles, same window (the drift is measured from a tile corner, not the ego)
        n, px = self.tiles, self.tile_px
        window = np.empty((n * px, n * px, 3), dtype=np.uint8)
        for a in range(n):
            for b in range(n):
                window[(n - 1 - b) * px:(n - b) * px, a * px:(a + 1) * px] = self.tile(i0 + a, j0 + b)
        self.image = window
        self.first_tile = (i0, j0)
        self.origin_xy = np.array([i0 * self.tile_m, (j0 + n) * self.tile_m])
        self.center_xy = self.origin_xy + np.array([n * self.tile_m / 2.0, -n * self.tile_m / 2.0])
        keep = {(i0 + a, j0 + b) for a in range(-2, n + 2) for b in range(-2, n + 2)}
        self.cache = {k: v for k, v in self.cache.items() if k in keep}


@dataclass(eq=False)
class _CameraRays:
    ground_x: np.ndarray  # (G, W) float32 ego-frame ground points of the rows [row0, H)
    ground_y: np.ndarray
    row0: int  # first image row with textured ground
    fine_weight: np.ndarray  # (G, W) float32
    coarse_weight: np.ndarray
    uses_fine: bool
    scale: np.ndarray  # (G, W, 3) float32: (1 - haze) * vignette (0 where no textured ground)
    offset: np.ndarray  # (H, W, 3) float32: haze / sky / far ground colour times vignette


class SceneRenderer:
    """Renders the cameras of one scene (one map, one rig, one style)."""

    def __init__(self, paint: PaintMap, cameras: Sequence[PinholeCamera], style: RenderStyle = RenderStyle(),
                 config: RenderConfig = RenderConfig(), ground_z_m: float = 0.0):
        """`ground_z_m`: height of the (flat) ground in the ego frame (AV2's ego origin sits on the
        rear axle, about 0.33 m above the road: -0.33)."""
        self.style, self.config, self.ground_z_m = style, config, float(ground_z_m)
        self.cameras = {camera.name: camera for camera in cameras}
        rng = np.random.default_rng([style.seed, 0x7E47])
        grain = _periodic_noise(rng, config.tile_px, 0.7)
        blotch = _periodic_noise(rng, config.tile_px, 12.0)
        levels = []
        for res, tiles, radius, grain_scale, supersample in (
                (config.fine_res_m, config.fine_tiles, config.fine_radius_m, 1.0, 1),
                (config.coarse_res_m, config.coarse_tiles, config.max_ground_m, 0.25, config.coarse_supersample)):
            painter = TilePainter(paint, style.colors(), style.grass, res, supersample)
            factor = 128.0 * (1.0 + style.texture_strength * (0.6 * blotch + 0.5 * grain_scale * grain))
            factor = np.repeat(np.clip(factor, 0, 255)[..., None], 3, axis=2).astype(np.float32)
            levels.append(_Level(painter, res, tiles, config.tile_px, config.drift_m(tiles, res, radius), factor))
        self.levels = tuple(levels)
        self.rays = {name: self._rays(camera) for name, camera in self.cameras.items()}
        self.noise: dict[tuple[int, int], np.ndarray] = {}
        for camera in cameras:
            key = (camera.height, camera.width)
            if key not in self.noise:
                bank = rng.standard_normal((config.noise_bank, camera.height, camera.width, 1), dtype=np.float32)
                self.noise[key] = np.repeat(bank * style.noise_sigma, 3, axis=3)

    # per camera, once ----------------------------------------------------------------------
    def _rays(self, camera: PinholeCamera) -> _CameraRays:
        cfg, style = self.config, self.style
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
        ego_SE3_cam = camera.ego_SE3_cam_matrix
        rays = exact.rotate(rays_cam, ego_SE3_cam[:3, :3])
        origin = ego_SE3_cam[:3, 3]
        height = origin[2] - self.ground_z_m
        if height <= 0:
            raise ValueError(f"camera {camera.name} is not above the ground ({height:.2f} m)")
        down = rays[..., 2] < -1e-6
        lam = np.where(down, -height / np.where(down, rays[..., 2], -1.0), 0.0)
        ground = origin[:2] + lam[..., None] * rays[..., :2]
        distance = np.where(down, np.linalg.norm(ground - origin[:2], axis=-1), np.inf)
        far = ~down | (distance > cfg.max_ground_m)
        ground = np.where(far[..., None], 0.0, ground)
        # lateral footprint: ground distance between horizontally adjacent pixels
        step = np.linalg.norm(np.diff(ground, axis=1), axis=-1)
        step = np.concatenate([step, step[:, -1:]], axis=1)
        fine = np.clip(1.0 - (step - cfg.fine_footprint_m) / cfg.fine_footprint_m, 0.0, 1.0)
        fine = np.where(far | (distance > cfg.fine_radius_m), 0.0, fine)
        haze = 1.0 - np.exp(-np.where(far, cfg.max_ground_m, distance) / style.haze_m)
        elevation = np.arcsin(np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), -1.0, 1.0))
        t = np.clip(elevation / 0.45, 0.0, 1.0)[..., None] ** 0.7
        sky = (1 - t) * np.array(style.sky_horizon) + t * np.array(style.sky_top)
        far_ground = 0.75 * np.array(style.grass) + 0.25 * np.array(style.asphalt)
        far_haze = 1.0 - np.exp(-cfg.max_ground_m / style.haze_m)
        far_color = (1 - far_haze) * far_ground + far_haze * np.array(style.sky_horizon)
        radius = np.hypot((u - camera.width / 2) / camera.width, (v - camera.height / 2) / camera.height)
        vignette = (1.0 - 0.35 * radius ** 2)[..., None]
        backdrop = np.where(down[..., None], far_color, sky)
        scale = np.where(far[..., None], 0.0, (1.0 - haze[..., None]) * vignette) * np.ones(3)
        offset = np.where(far[..., None], backdrop, haze[..., None] * np.array(style.sky_horizon)) * vignette
        rows = np.flatnonzero(~far.all(axis=1))
        row0 = int(rows[0]) if len(rows) else camera.height
        band = slice(row0, camera.height)
        return _CameraRays(ground[band, :, 0].astype(np.float32), ground[band, :, 1].astype(np.float32), row0,
                           fine[band].astype(np.float32), (1.0 - fine[band]).astype(np.float32), bool(fine.max() > 0),
                           scale[band].astype(np.float32), offset.astype(np.float32))

    # per frame --------------------------------------------------------------------------------
    def _sample(self, level: _Level, pose: FloatArray, rays: _CameraRays) -> np.ndarray:
        # global = R[:2,:2] @ g + t ; texture col = (X - x0) / res, row = (y0 - Y) / res
        a = pose[:2, :2] / level.res_m
        cx = (pose[0, 3] - level.origin_xy[0]) / level.res_m
        cy = (level.origin_xy[1] - pose[1, 3]) / level.res_m
        map_x = cv2.addWeighted(rays.ground_x, a[0, 0], rays.ground_y, a[0, 1], cx)
        map_y = cv2.addWeighted(rays.ground_x, -a[1, 0], rays.ground_y, -a[1, 1], cy)
        return cv2.remap(level.image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def render(self, camera_name: str, global_SE3_ego: FloatArray, noise_seed: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of `camera_name` with the ego at `global_SE3_ego`."""
        if camera_name not in self.cameras:
            raise KeyError(f"unknown camera {camera_name!r} (known: {', '.join(self.cameras)})")
        pose = np.asarray(global_SE3_ego, dtype=np.float64)
        rays = self.rays[camera_name]
        camera = self.cameras[camera_name]
        rng = np.random.default_rng([self.style.seed, noise_seed])
        gain = self.style.exposure * float(rng.uniform(0.97, 1.03))
        image = rays.offset.copy()
        if rays.row0 < camera.height:
            for level in self.levels:
                level.ensure(pose[:2, 3])
            coarse = self._sample(self.levels[1], pose, rays)
            if rays.uses_fine:
                fine = self._sample(self.levels[0], pose, rays)
                ground = cv2.blendLinear(fine, coarse, rays.fine_weight, rays.coarse_weight)
            else:
                ground = coarse
            band = image[rays.row0:]
            cv2.add(band, cv2.multiply(ground, rays.scale, dtype=cv2.CV_32F), dst=band)
        noise = self.noise[(camera.height, camera.width)][int(rng.integers(self.config.noise_bank))]
        return cv2.scaleAdd(image, gain, noise).clip(0, 255).astype(np.uint8)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """Baseline JPEG of an RGB image with fixed parameters (the same pixels give the same bytes)."""
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                              [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_OPTIMIZE, 0,
                               cv2.IMWRITE_JPEG_PROGRESSIVE, 0])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buffer.tobytes()
