"""Triangle-mesh primitives and the builder that merges them into one ray-castable mesh.

Every triangle carries a class id (arborsplat_ti.classes, 255 outside the orchard), a material id,
an instance id (one per object: a tree, a post, a wire span, a fruit) and a linear albedo (its
vertices' procedural colours times a brightness jitter); smooth parts (tubes, fruit) also keep
vertex normals, smoothed within their part only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray      # (V, 3) float32, world
    faces: np.ndarray         # (F, 3) int32
    normals: np.ndarray       # (V, 3) float32 unit vertex normals (used where `smooth`)
    face_colors: np.ndarray   # (F, 3) float32 linear albedo (mean of the vertex colours x jitter)
    smooth: np.ndarray        # (F,) bool: shade with interpolated vertex normals, else flat
    tri_class: np.ndarray     # (F,) uint8
    tri_material: np.ndarray  # (F,) uint8
    tri_instance: np.ndarray  # (F,) int32

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; +z where a vertex has no face)."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


class MeshBuilder:
    """Accumulates parts; `build()` concatenates them into one `Mesh`."""

    def __init__(self) -> None:
        self._parts: list[tuple] = []
        self._nv = 0
        self._next_instance = 1  # 0 = no instance

    def new_instance(self) -> int:
        self._next_instance += 1
        return self._next_instance - 1

    def new_instances(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_instance, self._next_instance + n, dtype=np.int32)
        self._next_instance += n
        return ids

    def add(self, vertices, faces, colors, cls, material, instance, jitter=None, smooth: bool = False,
            normals=None) -> None:
        """Add a part. `colors` per vertex (or one colour); `cls`, `material`, `instance`,
        `jitter` (brightness factor): scalars or per-face arrays. `smooth` parts are shaded with
        interpolated vertex normals (computed within the part unless given)."""
        vertices = np.asarray(vertices, np.float32).reshape(-1, 3)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        if faces.size == 0:
            return
        colors = np.broadcast_to(np.asarray(colors, np.float32), vertices.shape)
        nf = faces.shape[0]
        if normals is not None:
            normals = np.asarray(normals, np.float32).reshape(-1, 3)
        elif smooth:
            normals = vertex_normals(vertices, faces)
        else:
            normals = np.zeros_like(vertices)
        cls, material, instance, jitter = (
            np.broadcast_to(np.asarray(a, dt), (nf,)) for a, dt in
            ((cls, np.uint8), (material, np.uint8), (instance, np.int32), (1.0 if jitter is None else jitter, np.float32)))
        face_colors = colors[faces].mean(axis=1) * jitter[:, None]
        self._parts.append((vertices, (faces + self._nv).astype(np.int32), normals, face_colors.astype(np.float32),
                            np.full(nf, bool(smooth)), cls, material, instance))
        self._nv += vertices.shape[0]

    def build(self) -> Mesh:
        cols = list(zip(*self._parts))
        return Mesh(*(np.ascontiguousarray(np.concatenate(c)) for c in cols))


# --------------------------------------------------------------------------------------------
# Primitives (vertices, faces); everything batched over B copies with equal topology
# --------------------------------------------------------------------------------------------
def _perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit row of t."""
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    p = np.cross(t, ref)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def tubes(points: np.ndarray, radii: np.ndarray, sides: int, cap: bool = True,
          first_normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """B polylines of K points each, (B, K, 3) with radii (B, K) -> a generalised cylinder each.

    Rings use parallel-transported frames; `cap` closes the last ring with a fan to its centre.
    `first_normal` (B, 3) fixes the orientation of the first ring (e.g. square posts axis-aligned).
    Returns vertices (B*(K*sides + cap), 3) and faces, vertex blocks contiguous per tube.
    """
    points = np.asarray(points, np.float64)
    B, K, _ = points.shape
    seg = np.diff(points, axis=1)
    tang = np.empty_like(points)
    tang[:, 0] = seg[:, 0]
    tang[:, -1] = seg[:, -1]
    if K > 2:
        tang[:, 1:-1] = seg[:, :-1] + seg[:, 1:]
    tang /= np.linalg.norm(tang, axis=2, keepdims=True)
    normals = np.empty_like(points)
    n = _perpendicular(tang[:, 0]) if first_normal is None else np.asarray(first_normal, np.float64)
    for k in range(K):
        t = tang[:, k]
        n = n - np.sum(n * t, axis=1, keepdims=True) * t
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        normals[:, k] = n
    binormals = np.cross(tang, normals)
    ang = 2.0 * np.pi * np.arange(sides) / sides
    ring = (np.cos(ang)[None, None, :, None] * normals[:, :, None, :]
            + np.sin(ang)[None, None, :, None] * binormals[:, :, None, :])
    verts = points[:, :, None, :] + radii[:, :, None, None] * ring          # (B, K, S, 3)
    verts = verts.reshape(B, K * sides, 3)
    k = np.arange(K - 1)[:, None]
    s = np.arange(sides)[None, :]
    a = k * sides + s
    b = k * sides + (s + 1) % sides
    c = a + sides
    d = b + sides
    quad = np.stack([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], axis=2).reshape(-1, 3)
    per = K * sides
    if cap:
        tip = points[:, -1:, :]
        verts = np.concatenate([verts, tip], axis=1)
        last = (K - 1) * sides + np.arange(sides)
        fan = np.stack([last, np.roll(last, -1), np.full(sides, per)], -1)
        quad = np.concatenate([quad, fan])
        per += 1
    faces = (quad[None, :, :] + (np.arange(B) * per)[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


_ICO_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def icosphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere (vertices on the sphere, outward-wound faces)."""
    if subdivisions in _ICO_CACHE:
        return _ICO_CACHE[subdivisions]
    p = (1.0 + 5 ** 0.5) / 2.0
    v = [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p), (0, -1, -p), (0, 1, -p),
         (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(x, np.float64) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(i: int, j: int) -> int:
            key = (min(i, j), max(i, j))
            if key not in cache:
                m = verts[i] + verts[j]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    out = (np.array(verts), np.array(faces, np.int64))
    _ICO_CACHE[subdivisions] = out
    return out


def rhombi(centers: np.ndarray, axis: np.ndarray, side: np.ndarray, length: np.ndarray,
           width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leaf-like rhombi: centre (N,3), unit long axis (N,3), unit side axis (N,3) -> 4 verts, 2 tris each."""
    c = centers[:, None, :]
    a = axis[:, None, :] * (0.5 * length)[:, None, None]
    b = side[:, None, :] * (0.5 * width)[:, None, None]
    verts = np.concatenate([c - a, c - b, c + a, c + b], axis=1)  # tip, side, tip, side
    base = np.array([[0, 1, 2], [0, 2, 3]])
    faces = (base[None] + 4 * np.arange(len(centers))[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def fans(centers: np.ndarray, normal: np.ndarray, radius: np.ndarray, petals: int = 5,
         phase: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flat star-shaped discs (flowers): a centre vertex and 2*petals rim vertices, alternating radius."""
    n = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    u = _perpendicular(n)
    w = np.cross(n, u)
    m = 2 * petals
    ang = 2.0 * np.pi * np.arange(m) / m
    if phase is not None:
        ang = ang[None, :] + phase[:, None]
    else:
        ang = np.broadcast_to(ang, (len(centers), m))
    r = radius[:, None] * np.where(np.arange(m) % 2 == 0, 1.0, 0.45)[None, :]
    rim = centers[:, None, :] + r[..., None] * (np.cos(ang)[..., None] * u[:, None, :] + np.sin(ang)[..., None] * w[:, None, :])
    verts = np.concatenate([centers[:, None, :], rim], axis=1)
    k = np.arange(m)
    base = np.stack([np.zeros(m, np.int64), 1 + k, 1 + (k + 1) % m], -1)
    faces = (base[None] + (m + 1) * np.arange(len(centers))[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def grid(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heightfield: 1-D x (nx), y (ny), z (ny, nx) -> vertices and upward-wound faces."""
    ny, nx = z.shape
    X, Y = np.meshgrid(x, y)
    verts = np.stack([X, Y, z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    b, c, d = a + 1, a + nx, a + nx + 1
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    return verts, faces


def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box from corner lo to corner hi: 6 faces of 4 own vertices (flat normals), 12 triangles."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    c = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    verts = np.concatenate([c[list(q)] for q in quads])
    faces = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * k for k in range(6)])
    return verts, faces
