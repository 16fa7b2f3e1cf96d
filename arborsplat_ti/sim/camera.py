"""Camera rendering by ray casting: RGB, ground-truth depth (camera z), labels, instances.

Pixel (i, j) is sampled at its centre (j + 0.5, i + 0.5) through the pinhole K (the gsplat
convention of shared/ARCHITECTURE.md), one ray per pixel, left and right images of the stereo pair
in one ray-casting call. Shading is computed in numpy: albedo (per-vertex colour interpolated with
the hit's barycentric coordinates, times a per-triangle jitter, so texture is a function of the
world position and identical from every viewpoint) × (sun Lambert + sky-hemisphere ambient), then
a slight lens blur (σ = 0.6 px), an sRGB-like tone curve and per-image sensor noise (σ = 1.5 DN).
Sky is a smooth gradient with a sun glow.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..classes import SKY
from .scene import Hits, Orchard

SUN_RGB = np.array([1.75, 1.66, 1.48], np.float32)
AMBIENT_RGB = np.array([0.36, 0.41, 0.52], np.float32)
SKY_HORIZON = np.array([0.80, 0.86, 0.93], np.float32)
SKY_ZENITH = np.array([0.36, 0.55, 0.84], np.float32)
NOISE_DN = 1.5
LENS_BLUR_PX = 0.6
EXPOSURE = 0.85


@dataclass(frozen=True)
class Pinhole:
    width: int
    height: int
    K: np.ndarray

    def pixel_rays(self) -> np.ndarray:
        """(H*W, 3) float64 camera-frame directions with z = 1 (so the ray parameter is camera z)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u = (np.arange(self.width) + 0.5 - cx) / fx
        v = (np.arange(self.height) + 0.5 - cy) / fy
        U, V = np.meshgrid(u, v)
        return np.stack([U, V, np.ones_like(U)], -1).reshape(-1, 3)


def default_intrinsics(width: int, height: int, hfov_deg: float = 95.0) -> np.ndarray:
    fx = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def sun_direction(seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 61])
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(35, 60))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)


@dataclass
class CameraFrame:
    rgb: np.ndarray        # (H, W, 3) uint8 left image
    right_gray: np.ndarray  # (H, W) uint8 right image (only what stereo matching needs)
    left_gray: np.ndarray   # (H, W) uint8
    depth: np.ndarray      # (H, W) float32 camera z in metres, 0 = sky (no hit)
    labels: np.ndarray     # (H, W) uint8 class ids, 255 outside the orchard
    instance: np.ndarray   # (H, W) int32 instance ids (0 = ground/background)
    material: np.ndarray   # (H, W) uint8 material ids (255 = sky)


def _dot(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise v . w for (N, 3) v and a fixed 3-vector w, without BLAS (whose threads stall on a
    busy machine)."""
    return v[:, 0] * w[0] + v[:, 1] * w[1] + v[:, 2] * w[2]


def _rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3) float32 rows rotated by R (3, 3): v @ R.T, column by column."""
    R = R.astype(np.float32)
    out = np.empty_like(v)
    for k in range(3):
        out[:, k] = v[:, 0] * R[k, 0] + v[:, 1] * R[k, 1] + v[:, 2] * R[k, 2]
    return out


def _sky(d: np.ndarray, sun: np.ndarray) -> np.ndarray:
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    el = np.clip(d[:, 2], 0.0, 1.0)
    w = np.sqrt(el)[:, None]
    col = SKY_HORIZON * (1 - w) + SKY_ZENITH * w
    glow = np.clip(_dot(d, sun), 0.0, 1.0) ** 24
    return col + 0.5 * glow[:, None]


def shade(orchard: Orchard, directions: np.ndarray, hits: Hits, sun: np.ndarray) -> np.ndarray:
    """Linear RGB (N, 3) float32 for rays (directions (N, 3) world) and their hits.

    Albedo is the hit triangle's colour; the normal is the triangle's own (flat), or for smooth
    parts (tubes, fruit, round posts) the barycentric blend of its vertex normals; two-sided.
    """
    mesh = orchard.mesh
    f = hits.prim
    albedo = mesh.face_colors[f]
    n = hits.normal.copy()
    sm = np.flatnonzero(hits.hit & mesh.smooth[f])
    if len(sm):
        tri = mesh.faces[f[sm]]
        w1, w2 = hits.uv[sm, 0:1], hits.uv[sm, 1:2]
        ns = ((1.0 - w1 - w2) * mesh.normals[tri[:, 0]] + w1 * mesh.normals[tri[:, 1]] + w2 * mesh.normals[tri[:, 2]])
        n[sm] = ns / np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-6)
    facing = np.einsum("ij,ij->i", n, directions)
    n *= np.where(facing > 0, -1.0, 1.0).astype(np.float32)[:, None]
    lam = np.clip(_dot(n, sun), 0.0, 1.0)[:, None]
    out = albedo * (SUN_RGB * lam + AMBIENT_RGB * (0.6 + 0.4 * n[:, 2:3]))
    miss = np.flatnonzero(~hits.hit)
    out[miss] = _sky(directions[miss], sun)
    return out


def _gray(rgb: np.ndarray) -> np.ndarray:
    g = rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114
    return np.clip(np.round(g), 0, 255).astype(np.uint8)


class StereoRenderer:
    """Renders the left camera (everything) and the right camera (grey only) of a stereo pair.

    Sensor noise (Gaussian, NOISE_DN) comes from a fixed bank, twice the image size, drawn once
    from the seed; every image takes its own random crop of it, so the noise is independent
    between the two images and between frames at the cost of a copy.
    """

    def __init__(self, orchard: Orchard, camera: Pinhole, baseline_m: float, sun: np.ndarray, seed: int):
        self.orchard = orchard
        self.camera = camera
        self.baseline = float(baseline_m)
        self.sun = sun.astype(np.float32)
        n = camera.width * camera.height
        self._rays = np.zeros((2 * n, 6), np.float32)
        self._dirs_cam = camera.pixel_rays().astype(np.float32)
        bank_rng = np.random.default_rng([seed, 62])
        self._noise = bank_rng.standard_normal((2 * camera.height, 2 * camera.width, 3), dtype=np.float32) * NOISE_DN

    def _tone(self, lin: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        H, W = self.camera.height, self.camera.width
        srgb = np.power(np.clip(lin * EXPOSURE, 0.0, 1.0), 1.0 / 2.2) * 255.0
        i, j = rng.integers(0, H), rng.integers(0, W)
        srgb += self._noise[i:i + H, j:j + W]
        return np.clip(srgb + 0.5, 0, 255).astype(np.uint8)

    def render(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> CameraFrame:
        H, W = self.camera.height, self.camera.width
        n = H * W
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = _rotate(self._dirs_cam, R)
        rays = self._rays
        rays[:n, :3] = o
        rays[n:, :3] = o + R[:, 0] * self.baseline
        rays[:n, 3:] = d
        rays[n:, 3:] = d
        hits = self.orchard.cast(rays)
        lin = shade(self.orchard, rays[:, 3:], hits, self.sun).reshape(2, H, W, 3)
        left = self._tone(cv2.GaussianBlur(lin[0], (0, 0), LENS_BLUR_PX), rng)
        right = self._tone(cv2.GaussianBlur(lin[1], (0, 0), LENS_BLUR_PX), rng)
        mesh = self.orchard.mesh
        hit, prim = hits.hit[:n], hits.prim[:n]
        depth = np.where(hit, hits.t[:n], 0.0).astype(np.float32).reshape(H, W)
        labels = np.where(hit, mesh.tri_class[prim], SKY).astype(np.uint8).reshape(H, W)
        inst = np.where(hit, mesh.tri_instance[prim], 0).astype(np.int32).reshape(H, W)
        mat = np.where(hit, mesh.tri_material[prim], 255).astype(np.uint8).reshape(H, W)
        return CameraFrame(rgb=left, right_gray=_gray(right), left_gray=_gray(left), depth=depth,
                           labels=labels, instance=inst, material=mat)
