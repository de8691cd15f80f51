"""Procedural synthetic scenes with exact depth: the default data of ``mvg demo`` and of training
on a machine without downloads.

A scene is a small room-like set: a textured ground, one or two walls, and a handful of textured
primitives (boxes, spheres, cylinders, some lying or floating, so there are occlusions and depth
discontinuities), seen by ``V`` cameras on a ring arc or a sideways walk looking at the middle of
the set. Every surface has its own periodic procedural texture (1/f multi-scale noise, two-colour
blends and stripes/checks/dots), mapped from the surface point (triplanar in the primitive's frame),
so it is identical in every view and rich enough for matching. Lighting (Lambertian sun direction,
exposure and tint) and sensor noise change per view; depth does not.

Depth is exact: each pixel's ray ``world_from_cam (K^-1 [u, v, 1])`` is intersected analytically
with every primitive (vectorised numpy); because the camera-frame ray has ``z = 1``, the ray
parameter of the nearest hit *is* the depth. Rays that miss everything (the sky) have depth 0.

**Units and frames.** World units are metres, the world z axis points up and the ground is
``z = 0``; objects lie within about 2 m of the origin and cameras are 3-4 m away, so depths are
about 1.5-12 m. Cameras follow mvg's convention (x right, y down, z forward, pixel centres at
integer coordinates).

Everything is deterministic for a given seed: scene ``k`` of :func:`write_synth_dataset` uses
``numpy.random.default_rng([seed, k])``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mvg.data.io import ViewPair, write_cam_file, write_image, write_pair_file, write_pfm, write_scene_list
from mvg.data.splits import split_scenes

log = logging.getLogger(__name__)

PRIMITIVE_KINDS = ("plane", "box", "sphere", "cylinder")
CAMERA_PATHS = ("ring", "walk")

_EPS = 1e-4  # minimum ray parameter (metres of depth)
_TEXTURE_SIZE = 256  # texels per texture tile side


@dataclass(frozen=True)
class Primitive:
    """One textured primitive.

    Attributes:
        kind: "plane" (rectangle ``|x| <= sx, |y| <= sy`` in its local ``z = 0`` plane), "box"
            (half extents ``size``), "sphere" (radius ``size[0]``) or "cylinder" (radius
            ``size[0]``, local z axis, half height ``size[2]``, capped).
        center: ``[3]`` world position of the local origin.
        rotation: ``[3,3]`` ``world_from_local`` rotation.
        size: ``[3]`` see ``kind``.
        texture: index into :attr:`SynthWorld.textures`.
        texel_size: metres per texel.
        texture_offset: ``[2]`` texel offset (so faces of equal primitives differ).
    """

    kind: str
    center: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    texture: int
    texel_size: float
    texture_offset: np.ndarray

    @property
    def bounding_radius(self) -> float:
        if self.kind == "sphere":
            return float(self.size[0])
        if self.kind == "cylinder":
            return float(math.hypot(self.size[0], self.size[2]))
        return float(np.linalg.norm(self.size))


@dataclass(frozen=True)
class Lighting:
    """Per-view lighting: unit ``direction`` towards the light, ``ambient``, ``diffuse``, ``gain`` [3] (tint x exposure)."""

    direction: np.ndarray
    ambient: float
    diffuse: float
    gain: np.ndarray


@dataclass
class SynthWorld:
    """The geometry and appearance of a scene: primitives, textures ``[T,T,3]`` float32 in [0,1], sky colours."""

    primitives: list[Primitive]
    textures: list[np.ndarray]
    sky_horizon: np.ndarray = field(default_factory=lambda: np.array([0.75, 0.8, 0.85], np.float32))
    sky_zenith: np.ndarray = field(default_factory=lambda: np.array([0.35, 0.5, 0.8], np.float32))


@dataclass
class SynthScene:
    """A rendered scene.

    Attributes:
        images: ``[V,H,W,3]`` uint8 RGB.
        depths: ``[V,H,W]`` float32 exact depth (0 = sky).
        intrinsics: ``[V,3,3]`` float64.
        cam_from_world: ``[V,4,4]`` float64.
        depth_min, depth_max: range of the valid depths of all views (with a 5 % margin).
        pairs: the view selection (MVSNet's score, every other view, best first).
        world: geometry and appearance, to render more views.
    """

    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    cam_from_world: np.ndarray
    depth_min: float
    depth_max: float
    pairs: list[ViewPair]
    world: SynthWorld


# ----------------------------------------------------------------------------- textures


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(60, 230), rng.uniform(120, 250)]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _band_noise(rng: np.random.Generator, size: int, channels: int, beta: float, max_freq: float) -> np.ndarray:
    """Periodic ``[size,size,channels]`` noise with a ``1/f^beta`` amplitude spectrum up to ``max_freq`` cycles/texel; unit std."""
    white = rng.standard_normal((size, size, channels)).astype(np.float32)
    spectrum = np.fft.rfft2(white, axes=(0, 1))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    freq = np.sqrt(fx * fx + fy * fy)
    with np.errstate(divide="ignore"):
        amplitude = np.where((freq > 0) & (freq <= max_freq), freq ** (-beta), 0.0)
    noise = np.fft.irfft2(spectrum * amplitude[:, :, None], s=(size, size), axes=(0, 1)).astype(np.float32)
    noise -= noise.mean(axis=(0, 1), keepdims=True)
    noise /= noise.std(axis=(0, 1), keepdims=True) + 1e-8
    return noise


def _pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    """A periodic ``[size,size]`` pattern in [0,1]: stripes, checks, dots or bricks (whole periods per tile)."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float32) * (2 * np.pi / size)
    kind = rng.integers(4)
    k = int(rng.integers(3, 12))
    if kind == 0:  # stripes at an angle
        m, n = int(rng.integers(-6, 7)), int(rng.integers(1, 9))
        return 0.5 + 0.5 * np.sin(m * u + n * v)
    if kind == 1:  # soft checks
        return 0.5 + 0.5 * np.tanh(3 * np.sin(k * u) * np.sin(k * v))
    if kind == 2:  # dots
        return np.clip(1.5 * (np.cos(k * u) * np.cos(k * v)), 0, 1)
    rows = np.floor(v * k / (2 * np.pi))  # bricks: rows offset by half a brick
    shift = (rows % 2) * np.pi / k
    mortar_u = np.abs(np.sin(k * (u + shift) / 2)) > 0.08
    mortar_v = np.abs(np.sin(k * v / 2)) > 0.12
    return (mortar_u & mortar_v).astype(np.float32)


def make_texture(rng: np.random.Generator, size: int = _TEXTURE_SIZE) -> np.ndarray:
    """A periodic RGB texture ``[size,size,3]`` float32 in [0,1] with structure at all scales."""
    noise = _band_noise(rng, size, 3, beta=float(rng.uniform(0.8, 1.3)), max_freq=0.3)
    colour_a, colour_b = _random_colour(rng), _random_colour(rng)
    blend = 1.0 / (1.0 + np.exp(-2.5 * noise[:, :, 0]))
    albedo = colour_a * blend[:, :, None] + colour_b * (1.0 - blend[:, :, None])
    albedo *= (1.0 + 0.25 * noise[:, :, 1:2]) * (1.0 + 0.1 * noise[:, :, 2:3])
    strength = rng.uniform(0.15, 0.45)
    albedo *= (1.0 - strength) + strength * _pattern(rng, size)[:, :, None]
    return np.clip(albedo, 0.03, 0.97).astype(np.float32)


# ----------------------------------------------------------------------------- geometry


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _frame_from_normal(normal: np.ndarray) -> np.ndarray:
    """``world_from_local`` with local z = ``normal`` and local x horizontal (for walls)."""
    z = normal / np.linalg.norm(normal)
    x = np.cross([0.0, 0.0, 1.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def _hit_distance(prim: Primitive, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray parameter of the nearest hit ``t > eps`` of rays ``origin + t dirs`` (``dirs [3,N]``), inf on a miss."""
    if prim.kind == "sphere":  # rotation-invariant: intersect in world coordinates
        o = (origin - prim.center).astype(np.float32)
        d = dirs
    else:  # local origin [3] and directions [3,N]
        o = (prim.rotation.T @ (origin - prim.center)).astype(np.float32)
        d = prim.rotation.T.astype(np.float32) @ dirs
    inf = np.float32(np.inf)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if prim.kind == "sphere":
            a = np.einsum("kn,kn->n", d, d)
            b = o @ d
            c = np.float32(o @ o - prim.size[0] ** 2)
            disc = b * b - a * c
            sq = np.sqrt(np.maximum(disc, 0))
            t0, t1 = (-b - sq) / a, (-b + sq) / a
            t = np.where(t0 > _EPS, t0, t1)
            return np.where((disc >= 0) & (t > _EPS), t, inf)
        if prim.kind == "plane":
            t = -o[2] / d[2]
            x, y = o[0] + t * d[0], o[1] + t * d[1]
            ok = (t > _EPS) & (np.abs(x) <= prim.size[0]) & (np.abs(y) <= prim.size[1])
            return np.where(ok, t, inf)
        if prim.kind == "box":
            half = prim.size.astype(np.float32)[:, None]
            inv = 1.0 / d
            t1 = (-half - o[:, None]) * inv
            t2 = (half - o[:, None]) * inv
            t_near: np.ndarray = np.fmax.reduce(np.fmin(t1, t2), axis=0)
            t_far: np.ndarray = np.fmin.reduce(np.fmax(t1, t2), axis=0)
            t = np.where(t_near > _EPS, t_near, t_far)
            return np.where((t_near <= t_far) & (t > _EPS), t, inf)
        # cylinder: side, then the two caps
        radius, half_h = np.float32(prim.size[0]), np.float32(prim.size[2])
        a = d[0] * d[0] + d[1] * d[1]
        b = o[0] * d[0] + o[1] * d[1]
        c = np.float32(o[0] ** 2 + o[1] ** 2 - radius**2)
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        best = np.full(d.shape[1], inf, dtype=np.float32)
        for root in ((-b - sq) / a, (-b + sq) / a):
            ok = (disc >= 0) & (root > _EPS) & (np.abs(o[2] + root * d[2]) <= half_h)
            best = np.where(ok & (root < best), root, best)
        for cap in (-half_h, half_h):
            t = (cap - o[2]) / d[2]
            x, y = o[0] + t * d[0], o[1] + t * d[1]
            ok = (t > _EPS) & (x * x + y * y <= radius * radius)
            best = np.where(ok & (t < best), t, best)
        return best


def _local_normals(prim: Primitive, points: np.ndarray) -> np.ndarray:
    """Outward unit normals ``[3,M]`` in the primitive's frame at local surface ``points [3,M]``."""
    if prim.kind == "plane":
        normals = np.zeros_like(points)
        normals[2] = 1.0
        return normals
    if prim.kind == "sphere":
        return points / np.float32(prim.size[0])
    if prim.kind == "box":
        ratio = np.abs(points) / prim.size.astype(np.float32)[:, None]
        axis = ratio.argmax(axis=0)
        normals = np.zeros_like(points)
        cols = np.arange(points.shape[1])
        normals[axis, cols] = np.sign(points[axis, cols])
        return normals
    radius, half_h = prim.size[0], prim.size[2]
    rho = np.sqrt(points[0] ** 2 + points[1] ** 2)
    on_cap = (half_h - np.abs(points[2])) < (radius - rho)
    normals = np.stack([points[0] / radius, points[1] / radius, np.zeros_like(rho)])
    normals[:, on_cap] = 0.0
    normals[2, on_cap] = np.sign(points[2, on_cap])
    return normals.astype(np.float32)


def _sample_texture(texture: np.ndarray, tex_u: np.ndarray, tex_v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``texture`` at texel coordinates; returns ``[M,3]``."""
    m = tex_u.shape[0]
    width = 1024  # cv2.remap maps must stay below 32767 per side
    rows = -(-m // width)
    map_u = np.zeros(rows * width, np.float32)
    map_v = np.zeros(rows * width, np.float32)
    size = texture.shape[0]
    map_u[:m] = np.mod(tex_u, size)
    map_v[:m] = np.mod(tex_v, size)
    out = cv2.remap(texture, map_u.reshape(rows, width), map_v.reshape(rows, width), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:m]


def _albedo(prim: Primitive, texture: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Triplanar texturing in the primitive's frame: ``[M,3]`` albedo at local ``points``."""
    coords = points / np.float32(prim.texel_size)
    planes = ((1, 2), (0, 2), (0, 1))

    def project(axis: int, use: np.ndarray | slice) -> np.ndarray:
        i, j = planes[axis]
        offset = prim.texture_offset + 37.0 * axis
        return _sample_texture(texture, coords[i, use] + offset[0], coords[j, use] + offset[1])

    if prim.kind == "plane":
        return project(2, slice(None))
    colour = np.zeros((points.shape[1], 3), np.float32)
    if prim.kind == "box":  # flat faces: one projection each
        axis_of = np.abs(normals).argmax(axis=0)
        for axis in range(3):
            use = np.flatnonzero(axis_of == axis)
            if use.size:
                colour[use] = project(axis, use)
        return colour
    weights = normals * normals
    weights *= weights
    weights /= weights.sum(axis=0, keepdims=True)
    for axis in range(3):
        use = np.flatnonzero(weights[axis] > 1e-3)
        if use.size:
            colour[use] += weights[axis, use, None] * project(axis, use)
    return colour


# ----------------------------------------------------------------------------- rendering


def _camera_rays(intrinsics: np.ndarray, cam_from_world: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre ``[3]`` and world ray directions ``[3,H,W]`` float32 with camera-frame z = 1."""
    k_inv = np.linalg.inv(intrinsics)
    world_from_cam_rot = cam_from_world[:3, :3].T
    centre = -world_from_cam_rot @ cam_from_world[:3, 3]
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    # K^-1 [u, v, 1] for an upper-triangular K: x = a u + b v + c, y = e v + f, z = 1
    x = k_inv[0, 0] * u[None, :] + k_inv[0, 1] * v[:, None] + k_inv[0, 2]
    y = np.broadcast_to(k_inv[1, 1] * v[:, None] + k_inv[1, 2], (height, width))
    cam_dirs = np.stack([x, y, np.ones((height, width))]).reshape(3, -1).astype(np.float32)
    dirs = world_from_cam_rot.astype(np.float32) @ cam_dirs
    return centre, dirs.reshape(3, height, width)


def _pixel_box(prim: Primitive, intrinsics: np.ndarray, cam_from_world: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
    """Conservative pixel rectangle ``(r0, r1, c0, c1)`` that contains the primitive's projection."""
    full = (0, height, 0, width)
    if prim.kind == "plane":
        return full
    centre_cam = cam_from_world[:3, :3] @ prim.center + cam_from_world[:3, 3]
    radius = prim.bounding_radius * 1.01 + 1e-3
    z = centre_cam[2]
    if z - radius <= 1e-3:
        return full
    # |x/z - xc/zc| <= r (zc + |xc|) / ((zc - r) zc) for every point of the bounding sphere
    focal = max(intrinsics[0, 0] + abs(intrinsics[0, 1]), intrinsics[1, 1])
    extent = focal * radius * (z + abs(centre_cam[0]) + abs(centre_cam[1])) / ((z - radius) * z)
    u = intrinsics[0, 0] * centre_cam[0] / z + intrinsics[0, 1] * centre_cam[1] / z + intrinsics[0, 2]
    v = intrinsics[1, 1] * centre_cam[1] / z + intrinsics[1, 2]
    r0, r1 = int(max(0, math.floor(v - extent - 1))), int(min(height, math.ceil(v + extent + 2)))
    c0, c1 = int(max(0, math.floor(u - extent - 1))), int(min(width, math.ceil(u + extent + 2)))
    if r0 >= r1 or c0 >= c1:
        return (0, 0, 0, 0)
    return (r0, r1, c0, c1)


def raycast(world: SynthWorld, intrinsics: np.ndarray, cam_from_world: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Intersect every pixel's ray with the world.

    Returns:
        ``(depth [H,W] float32 (0 = miss), primitive index [H,W] int (-1 = miss), centre [3],
        ray directions [3,H,W])``.
    """
    intrinsics = np.asarray(intrinsics, np.float64)
    cam_from_world = np.asarray(cam_from_world, np.float64)
    centre, dirs = _camera_rays(intrinsics, cam_from_world, height, width)
    best = np.full((height, width), np.inf, dtype=np.float32)
    index = np.full((height, width), -1, dtype=np.int32)
    for k, prim in enumerate(world.primitives):
        r0, r1, c0, c1 = _pixel_box(prim, intrinsics, cam_from_world, height, width)
        if r0 >= r1:
            continue
        sub = np.ascontiguousarray(dirs[:, r0:r1, c0:c1]).reshape(3, -1)
        t = _hit_distance(prim, centre, sub).reshape(r1 - r0, c1 - c0)
        region, region_index = best[r0:r1, c0:c1], index[r0:r1, c0:c1]
        nearer = t < region
        region[nearer] = t[nearer]
        region_index[nearer] = k
    depth = np.where(index >= 0, best, 0.0).astype(np.float32)
    return depth, index, centre, dirs


def render_view(
    world: SynthWorld,
    intrinsics: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    lighting: Lighting,
    *,
    noise_rng: np.random.Generator | None = None,
    noise_std: float = 1.5 / 255,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one view: ``(image [H,W,3] uint8 RGB, depth [H,W] float32, 0 = sky)``."""
    depth, index, centre, dirs = raycast(world, intrinsics, cam_from_world, height, width)
    flat_dirs = dirs.reshape(3, -1)
    flat_index = index.reshape(-1)
    flat_depth = depth.reshape(-1)
    colour = np.empty((height * width, 3), np.float32)
    sky = flat_index < 0
    if sky.any():
        d = flat_dirs[:, sky]
        elevation = np.clip(d[2] / np.sqrt(np.einsum("kn,kn->n", d, d)), 0, 1)[:, None]
        colour[sky] = world.sky_horizon * (1 - elevation) + world.sky_zenith * elevation
    light = lighting.direction.astype(np.float32)
    order = np.argsort(flat_index.astype(np.int16), kind="stable")  # radix sort: pixels grouped by primitive
    bounds = np.cumsum(np.bincount(flat_index + 1, minlength=len(world.primitives) + 1))
    for k, prim in enumerate(world.primitives):
        sel = order[bounds[k] : bounds[k + 1]]
        if sel.size == 0:
            continue
        dirs_sel = flat_dirs[:, sel]
        points_world = centre.astype(np.float32)[:, None] + flat_depth[sel] * dirs_sel
        local = prim.rotation.T.astype(np.float32) @ (points_world - prim.center.astype(np.float32)[:, None])
        normals_local = _local_normals(prim, local)
        albedo = _albedo(prim, world.textures[prim.texture], local, normals_local)
        normals = prim.rotation.astype(np.float32) @ normals_local
        facing = np.sign(-np.einsum("kn,kn->n", normals, dirs_sel))  # two-sided surfaces
        lambert = np.maximum(0.0, (light @ normals) * facing)
        shade = lighting.ambient + lighting.diffuse * lambert
        colour[sel] = albedo * shade[:, None]
    colour = colour * lighting.gain.astype(np.float32)
    if noise_rng is not None and noise_std > 0:
        colour += noise_rng.standard_normal(colour.shape, dtype=np.float32) * np.float32(noise_std)
    image = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)
    return image, depth


# ----------------------------------------------------------------------------- scene generation


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """``cam_from_world`` [4,4] of a camera at ``centre`` looking at ``target`` (world z up, image y down)."""
    forward = target - centre
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        raise ValueError("look_at: the viewing direction is vertical; the camera roll is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    world_from_cam = np.stack([right, down, forward], axis=1)
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = world_from_cam.T
    cam_from_world[:3, 3] = -world_from_cam.T @ centre
    return cam_from_world


def _make_world(rng: np.random.Generator, facing_azimuth: float, width: int) -> SynthWorld:
    """Ground, walls behind the set (seen from ``facing_azimuth``) and 5-9 objects near the origin."""
    texel = 0.008 * 640.0 / max(width, 1)  # about one texel per pixel at 3.5 m for the nominal width
    primitives: list[Primitive] = []
    textures: list[np.ndarray] = []

    def add(kind: str, center, rotation, size, texel_size: float) -> None:
        # walls and ground get a full tile (about 3 m); objects (at most about 1 m) a quarter of it
        tile = _TEXTURE_SIZE if kind == "plane" else _TEXTURE_SIZE // 2
        textures.append(make_texture(rng, tile))
        primitives.append(
            Primitive(kind, np.asarray(center, np.float64), np.asarray(rotation, np.float64), np.asarray(size, np.float64),
                      len(textures) - 1, float(texel_size), rng.uniform(0, tile, 2))
        )

    add("plane", [0.0, 0.0, 0.0], np.eye(3), [7.0, 7.0, 0.0], texel * 1.5)
    towards_cameras = np.array([math.cos(facing_azimuth), math.sin(facing_azimuth), 0.0])
    back = rng.uniform(3.0, 4.5)
    wall = rng.uniform(1.0, 2.0)  # half height: the sky shows above lower walls
    add("plane", -back * towards_cameras + [0, 0, wall], _frame_from_normal(towards_cameras), [7.0, wall, 0.0], texel * 1.5)
    if rng.random() < 0.6:
        side_azimuth = facing_azimuth + rng.choice([-1, 1]) * math.pi / 2
        side_normal = -np.array([math.cos(side_azimuth), math.sin(side_azimuth), 0.0])
        add("plane", -rng.uniform(3.5, 5.0) * side_normal + [0, 0, wall], _frame_from_normal(side_normal), [7.0, wall, 0.0], texel * 1.5)

    def spot() -> np.ndarray:
        radius, angle = 1.8 * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
        return np.array([radius * math.cos(angle), radius * math.sin(angle)])

    for _ in range(int(rng.integers(2, 6))):
        half = rng.uniform(0.15, 0.5, 3)
        rotation = _rotation_z(rng.uniform(0, 2 * math.pi))
        height = half[2]
        if rng.random() < 0.3:  # floating and tilted
            height += rng.uniform(0.2, 0.8)
            rotation = rotation @ _rotation_x(rng.uniform(-0.3, 0.3))
        add("box", [*spot(), height], rotation, half, texel)
    for _ in range(int(rng.integers(1, 4))):
        radius = rng.uniform(0.15, 0.45)
        lift = rng.uniform(0.1, 0.9) if rng.random() < 0.4 else 0.0
        add("sphere", [*spot(), radius + lift], np.eye(3), [radius, radius, radius], texel)
    for _ in range(int(rng.integers(1, 4))):
        radius, half_h = rng.uniform(0.1, 0.3), rng.uniform(0.2, 0.7)
        if rng.random() < 0.3:  # lying on the ground
            rotation = _rotation_z(rng.uniform(0, 2 * math.pi)) @ _rotation_x(math.pi / 2)
            add("cylinder", [*spot(), radius], rotation, [radius, radius, half_h], texel)
        else:
            add("cylinder", [*spot(), half_h], _rotation_z(rng.uniform(0, 2 * math.pi)), [radius, radius, half_h], texel)
    return SynthWorld(primitives, textures)


def _camera_path(rng: np.random.Generator, path: str, num_views: int, azimuth: float) -> list[np.ndarray]:
    """``cam_from_world`` of ``num_views`` cameras on a ring arc or a sideways walk around ``azimuth``."""
    target_height = rng.uniform(0.3, 0.6)
    height = rng.uniform(0.8, 2.0)
    cams = []
    if path == "ring":
        radius, step = rng.uniform(3.0, 4.0), math.radians(rng.uniform(4.0, 8.0))
        for k in range(num_views):
            a = azimuth + (k - (num_views - 1) / 2) * step
            centre = np.array([radius * math.cos(a), radius * math.sin(a), height + rng.normal(0, 0.05)])
            target = np.array([0.0, 0.0, target_height]) + rng.normal(0, 0.08, 3)
            cams.append(look_at(centre, target, rng.normal(0, math.radians(1.5))))
    else:
        distance, step = rng.uniform(3.2, 4.2), rng.uniform(0.2, 0.35)
        towards = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        lateral = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
        for k in range(num_views):
            centre = distance * towards + (k - (num_views - 1) / 2) * step * lateral + [0.0, 0.0, height]
            centre = centre + rng.normal(0, 0.05, 3)
            target = np.array([0.0, 0.0, target_height]) + 0.6 * (k - (num_views - 1) / 2) * step * lateral + rng.normal(0, 0.1, 3)
            cams.append(look_at(centre, target, rng.normal(0, math.radians(1.5))))
    return cams


def _lighting(rng: np.random.Generator, base_direction: np.ndarray) -> Lighting:
    direction = base_direction + rng.normal(0, 0.2, 3)
    direction[2] = abs(direction[2]) + 0.2
    tint = 1.0 + rng.normal(0, 0.04, 3)
    return Lighting(direction / np.linalg.norm(direction), float(rng.uniform(0.3, 0.45)), float(rng.uniform(0.6, 0.85)), rng.uniform(0.85, 1.15) * tint)


def view_selection_scores(
    depths: np.ndarray,
    intrinsics: np.ndarray,
    cam_from_world: np.ndarray,
    *,
    num_points: int = 2000,
    theta0_deg: float = 5.0,
    sigma1_deg: float = 1.0,
    sigma2_deg: float = 10.0,
    seed: int = 0,
) -> np.ndarray:
    """MVSNet's view-selection score ``[V,V]``: over points of view i seen by view j, the sum of
    ``exp(-(theta - theta0)^2 / (2 sigma^2))`` of the triangulation angle theta (sigma1 below
    theta0, sigma2 above). The diagonal is 0."""
    num_views, height, width = depths.shape
    rng = np.random.default_rng(seed)
    centres = np.stack([-c[:3, :3].T @ c[:3, 3] for c in cam_from_world])
    scores = np.zeros((num_views, num_views))
    for i in range(num_views):
        valid = np.flatnonzero(depths[i].reshape(-1) > 0)
        if valid.size == 0:
            continue
        pick = rng.choice(valid, size=min(num_points, valid.size), replace=False)
        v, u = np.divmod(pick, width)
        rays = np.linalg.inv(intrinsics[i]) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
        cam_points = rays * depths[i].reshape(-1)[pick]
        world = cam_from_world[i][:3, :3].T @ (cam_points - cam_from_world[i][:3, 3:4])
        for j in range(num_views):
            if j == i:
                continue
            pj = cam_from_world[j][:3, :3] @ world + cam_from_world[j][:3, 3:4]
            in_front = pj[2] > 1e-6
            pix = intrinsics[j] @ pj
            with np.errstate(divide="ignore", invalid="ignore"):
                uj, vj = pix[0] / pix[2], pix[1] / pix[2]
            seen = in_front & (uj >= 0) & (uj <= width - 1) & (vj >= 0) & (vj <= height - 1)
            a = world[:, seen] - centres[i][:, None]
            b = world[:, seen] - centres[j][:, None]
            cos = np.einsum("kn,kn->n", a, b) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0))
            theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            sigma = np.where(theta <= theta0_deg, sigma1_deg, sigma2_deg)
            scores[i, j] = np.exp(-((theta - theta0_deg) ** 2) / (2 * sigma**2)).sum()
    return scores


def _pairs_from_scores(scores: np.ndarray, max_sources: int = 10) -> list[ViewPair]:
    pairs = []
    for i in range(scores.shape[0]):
        order = [j for j in np.argsort(-scores[i], kind="stable") if j != i][:max_sources]
        pairs.append(ViewPair(i, tuple(int(j) for j in order), tuple(float(scores[i, j]) for j in order)))
    return pairs


def generate_scene(
    seed: int | Sequence[int],
    *,
    num_views: int = 5,
    height: int = 512,
    width: int = 640,
    camera_path: str | None = None,
) -> SynthScene:
    """Generate and render one scene.

    Args:
        seed: an int or a sequence of ints (numpy ``SeedSequence`` entropy).
        num_views: V >= 2.
        height, width: image size in pixels (>= 8).
        camera_path: "ring", "walk" or None (chosen by the seed).
    """
    if isinstance(num_views, bool) or not isinstance(num_views, int) or num_views < 2:
        raise ValueError(f"num_views: expected an integer >= 2, got {num_views!r}")
    for name, value in (("height", height), ("width", width)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 8:
            raise ValueError(f"{name}: expected an integer >= 8, got {value!r}")
    if camera_path is not None and camera_path not in CAMERA_PATHS:
        raise ValueError(f"camera_path: expected one of {CAMERA_PATHS} or None, got {camera_path!r}")
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(0, 2 * math.pi)
    path = camera_path or str(rng.choice(CAMERA_PATHS))
    world = _make_world(rng, azimuth, width)
    focal = width * rng.uniform(0.85, 1.05)
    intrinsics = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    cams = _camera_path(rng, path, num_views, azimuth)
    sun = np.array([rng.normal(), rng.normal(), rng.uniform(0.5, 1.5)])
    images, depths = [], []
    for cam in cams:
        image, depth = render_view(world, intrinsics, cam, height, width, _lighting(rng, sun), noise_rng=rng)
        images.append(image)
        depths.append(depth)
    depths_arr = np.stack(depths)
    valid = depths_arr[depths_arr > 0]
    if valid.size == 0:  # cannot happen with the ground in view; kept as a clear failure
        raise RuntimeError("synthetic scene without any visible surface")
    stack_k = np.repeat(intrinsics[None], num_views, axis=0)
    stack_c = np.stack(cams)
    scores = view_selection_scores(depths_arr, stack_k, stack_c, num_points=1000, seed=int(rng.integers(2**31)))
    return SynthScene(
        images=np.stack(images),
        depths=depths_arr,
        intrinsics=stack_k,
        cam_from_world=stack_c,
        depth_min=float(valid.min()) * 0.95,
        depth_max=float(valid.max()) * 1.05,
        pairs=_pairs_from_scores(scores),
        world=world,
    )


def write_scene(scene: SynthScene, path: str | Path) -> Path:
    """Write ``scene`` in the MVSNet layout (``images/``, ``cams/``, ``depths/``, ``pair.txt``)."""
    path = Path(path)
    for view in range(scene.images.shape[0]):
        write_image(path / "images" / f"{view:08d}.png", scene.images[view])
        write_cam_file(path / "cams" / f"{view:08d}_cam.txt", scene.cam_from_world[view], scene.intrinsics[view], scene.depth_min, scene.depth_max)
        write_pfm(path / "depths" / f"{view:08d}.pfm", scene.depths[view])
    write_pair_file(path / "pair.txt", scene.pairs)
    return path


def write_synth_dataset(
    out: str | Path,
    *,
    num_scenes: int = 1,
    num_views: int = 5,
    height: int = 512,
    width: int = 640,
    seed: int = 0,
    camera_path: str | None = None,
    progress: bool = False,
) -> list[Path]:
    """Generate ``num_scenes`` scenes into ``out/scene_{k:03d}`` plus ``train.txt``/``val.txt``/``test.txt``.

    The lists split the scenes in order (:func:`mvg.data.splits.split_scenes`: 10 % val, 10 % test,
    at least one each from 3 scenes on); empty lists are not written. Scene ``k`` depends only on
    ``(seed, k)``. ``progress`` shows a tqdm bar (on a terminal). Returns the scene folders.
    """
    if isinstance(num_scenes, bool) or not isinstance(num_scenes, int) or num_scenes < 1:
        raise ValueError(f"num_scenes: expected an integer >= 1, got {num_scenes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    out = Path(out)
    names = [f"scene_{k:03d}" for k in range(num_scenes)]
    folders = []
    for k, name in enumerate(tqdm(names, desc="mvg synth", unit="scene", disable=None if progress else True)):
        scene = generate_scene([seed, k], num_views=num_views, height=height, width=width, camera_path=camera_path)
        folders.append(write_scene(scene, out / name))
        log.info("wrote %s (%d views, depth %.2f-%.2f m)", out / name, num_views, scene.depth_min, scene.depth_max)
    for split, members in split_scenes(names).items():
        if members:
            write_scene_list(out / f"{split}.txt", members)
    return folders


__all__ = [
    "CAMERA_PATHS",
    "PRIMITIVE_KINDS",
    "Lighting",
    "Primitive",
    "SynthScene",
    "SynthWorld",
    "generate_scene",
    "look_at",
    "make_texture",
    "raycast",
    "render_view",
    "view_selection_scores",
    "write_scene",
    "write_synth_dataset",
]
