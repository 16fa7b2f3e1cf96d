"""The orchard as one triangle mesh in an Open3D (Embree) ray-casting scene, with ground truth.

Parts and their classes: ground heightfield (ground); per tree a tapered trunk up to the first
scaffold branch (trunk), the central leader, scaffold branches and twigs (canopy), leaves and
flowers (canopy), fruit on the tree and fallen under it (fruit); trellis posts and wires (trellis);
a hedge, a distant tree line and a barn around the orchard (255, outside the orchard). Nothing
stands in the sky: a ray that misses the mesh is sky.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field, fields
from enum import IntEnum
from pathlib import Path

import numpy as np
import open3d as o3d

from ..classes import CANOPY, FRUIT, GROUND, IGNORE, TRELLIS, TRUNK
from ..data.formats import atomic_write_bytes
from ..data.inventory_files import TRUNK_DIAMETER_HEIGHT_M, Table, make_table, write_inventory
from ..geometry import hull_volume
from . import meshes as M
from .layout import Layout
from .noise import fbm2, fbm3, hash_unit, value_noise2, value_noise3
from .presets import Preset, Species, Stage
from .terrain import Terrain


class Material(IntEnum):
    GROUND = 0
    TRUNK = 1
    LEADER_LOW = 2   # lowest 0.5 m of the central leader (canopy class; the segmenter extends trunk into it)
    BRANCH = 3
    TWIG = 4
    LEAF = 5
    FLOWER = 6
    FRUIT = 7
    POST = 8
    WIRE = 9
    HEDGE = 10
    TREELINE = 11
    WALL = 12
    ROOF = 13


# LiDAR reflectivity (0-1) and per-triangle brightness jitter amplitude per material
REFLECTIVITY = np.array([0.25, 0.30, 0.30, 0.30, 0.30, 0.45, 0.70, 0.40, 0.55, 0.80, 0.40, 0.40, 0.50, 0.35],
                        np.float32)
_JITTER = {Material.GROUND: 0.14, Material.TRUNK: 0.06, Material.LEADER_LOW: 0.06, Material.BRANCH: 0.06,
           Material.TWIG: 0.06, Material.LEAF: 0.18, Material.FLOWER: 0.06, Material.FRUIT: 0.03,
           Material.POST: 0.015, Material.WIRE: 0.02, Material.HEDGE: 0.18, Material.TREELINE: 0.15,
           Material.WALL: 0.03, Material.ROOF: 0.04}

SOIL_RGB = (0.26, 0.20, 0.14)
LEADER_LOW_M = 0.5
MAX_POST_SPAN_M = 12.0


def _jitter(rng: np.random.Generator, material: Material, n: int) -> np.ndarray:
    a = _JITTER[material]
    return (1.0 + a * rng.uniform(-1.0, 1.0, n)).astype(np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_dirs(rng: np.random.Generator, n: int) -> np.ndarray:
    return _unit(rng.normal(size=(n, 3)))


# --------------------------------------------------------------------------------------------
# Ground truth of the scene layout (written to scene.npz)
# --------------------------------------------------------------------------------------------
@dataclass
class SceneTruth:
    tree_base: list            # (x, y, z) per tree
    tree_row: list
    tree_trunk_height: list    # first scaffold branch above the base
    tree_height: list
    tree_instance: list
    post_base: list
    post_row: list
    post_height: list
    post_instance: list
    wire_start: list
    wire_end: list
    wire_row: list
    tree_trunk_diameter: list = field(default_factory=list)  # at TRUNK_DIAMETER_HEIGHT_M above the base
    fruit_center: list = field(default_factory=list)         # (x, y, z) per fruit, hanging and fallen
    fruit_diameter: list = field(default_factory=list)       # widest across the fruit's axis
    fruit_tree: list = field(default_factory=list)           # index into tree_base of the tree it grew on
    fruit_fallen: list = field(default_factory=list)

    @staticmethod
    def empty() -> "SceneTruth":
        return SceneTruth(*([] for _ in fields(SceneTruth)))


@dataclass
class Hits:
    t: np.ndarray       # (N,) float32 ray parameter (hit = o + t * d), inf on a miss
    hit: np.ndarray     # (N,) bool
    prim: np.ndarray    # (N,) int64 triangle id (0 where there is no hit: use `hit`)
    uv: np.ndarray      # (N, 2) float32 barycentric coordinates of vertices 1 and 2
    normal: np.ndarray  # (N, 3) float32 unit geometric normal (winding order, not facing the ray)


def cast_rays(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray, threads: int = 0) -> Hits:
    """One ray-casting call for (N, 6) float32 rays (origin, direction); threads 0: all cores."""
    r = scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32)), nthreads=threads)
    t = r["t_hit"].numpy()
    hit = np.isfinite(t)
    prim = np.where(hit, r["primitive_ids"].numpy(), 0).astype(np.int64)
    return Hits(t=t, hit=hit, prim=prim, uv=r["primitive_uvs"].numpy(), normal=r["primitive_normals"].numpy())


def raycasting_scene(mesh: M.Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


@dataclass
class Orchard:
    preset: Preset
    layout: Layout
    terrain: Terrain
    mesh: M.Mesh
    truth: SceneTruth
    scene: o3d.t.geometry.RaycastingScene
    threads: int = 0   # ray-casting threads, 0 = all cores

    def cast(self, rays: np.ndarray) -> "Hits":
        """One ray-casting call for (N, 6) float32 rays (origin, direction)."""
        return cast_rays(self.scene, rays, self.threads)

    def save_truth(self, path: Path) -> None:
        """scene.npz: tree, post and wire positions, row geometry and a ground-height grid."""
        tr, lay = self.truth, self.layout
        gx = np.arange(lay.hedge[0], lay.hedge[1] + 1e-6, 0.25)
        gy = np.arange(lay.hedge[2], lay.hedge[3] + 1e-6, 0.25)
        GX, GY = np.meshgrid(gx, gy)
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            tree_base=np.asarray(tr.tree_base, np.float64).reshape(-1, 3),
            tree_row=np.asarray(tr.tree_row, np.int32),
            tree_trunk_height=np.asarray(tr.tree_trunk_height, np.float64),
            tree_height=np.asarray(tr.tree_height, np.float64),
            tree_instance=np.asarray(tr.tree_instance, np.int32),
            post_base=np.asarray(tr.post_base, np.float64).reshape(-1, 3),
            post_row=np.asarray(tr.post_row, np.int32),
            post_height=np.asarray(tr.post_height, np.float64),
            post_instance=np.asarray(tr.post_instance, np.int32),
            wire_start=np.asarray(tr.wire_start, np.float64).reshape(-1, 3),
            wire_end=np.asarray(tr.wire_end, np.float64).reshape(-1, 3),
            wire_row=np.asarray(tr.wire_row, np.int32),
            rows_y=np.asarray(lay.rows_y, np.float64),
            row_direction=np.array([1.0, 0.0, 0.0]),
            row_x_range=np.array([lay.x_start, lay.x_end]),
            ground_x=gx, ground_y=gy, ground_z=self.terrain.low(GX, GY),
        )
        atomic_write_bytes(path, buf.getvalue())

    def inventory_truth(self) -> dict[str, Table]:
        """The orchard's inventory tables (data.inventory_files): every tree, fruit and post."""
        tr = self.truth
        base = np.asarray(tr.tree_base, np.float64).reshape(-1, 3)
        fruit = np.asarray(tr.fruit_center, np.float64).reshape(-1, 3)
        fruit_tree, fallen = np.asarray(tr.fruit_tree, np.int64), np.asarray(tr.fruit_fallen, np.int64)
        posts = np.asarray(tr.post_base, np.float64).reshape(-1, 3)
        trees = make_table(
            "trees", tree_id=np.arange(len(base)), row=tr.tree_row, trunk_x=base[:, 0], trunk_y=base[:, 1],
            trunk_z=base[:, 2], trunk_diameter_m=tr.tree_trunk_diameter, trunk_height_m=tr.tree_trunk_height,
            tree_height_m=tr.tree_height, canopy_volume_m3=self._canopy_volumes(),
            fruit_count=np.bincount(fruit_tree[fallen == 0], minlength=len(base)))
        return {"trees": trees,
                "fruit": make_table("fruit", x=fruit[:, 0], y=fruit[:, 1], z=fruit[:, 2],
                                    diameter_m=tr.fruit_diameter, tree_id=fruit_tree, fallen=fallen),
                "posts": make_table("posts", post_id=np.arange(len(posts)), row=tr.post_row, x=posts[:, 0],
                                    y=posts[:, 1], z=posts[:, 2], height_m=tr.post_height)}

    def _canopy_volumes(self) -> np.ndarray:
        """(trees,) convex-hull volume [m^3] of each tree's canopy-class triangles' vertices."""
        m = self.mesh
        canopy = m.tri_class == CANOPY
        out = np.zeros(len(self.truth.tree_instance))
        for k, inst in enumerate(self.truth.tree_instance):
            out[k] = hull_volume(m.vertices[np.unique(m.faces[canopy & (m.tri_instance == inst)])].astype(np.float64))
        return out

    def save_ground_truth(self, folder: Path) -> None:
        """ground_truth/trees.csv, fruit.csv, posts.csv (docs/dataset.md)."""
        write_inventory(folder, self.inventory_truth())


# --------------------------------------------------------------------------------------------
# Ground
# --------------------------------------------------------------------------------------------
def _axis_nodes(lo: float, hi: float, core: tuple[float, float], mid_margin: float) -> tuple[np.ndarray, np.ndarray]:
    """1-D node positions: 5 cm spacing in `core`, 15 cm within `mid_margin` of it, 50 cm beyond."""
    c0, c1 = core
    parts = [np.arange(lo, c0 - mid_margin, 0.5), np.arange(max(lo, c0 - mid_margin), c0, 0.15),
             np.arange(c0, c1, 0.05), np.arange(c1, min(hi, c1 + mid_margin), 0.15),
             np.arange(c1 + mid_margin, hi, 0.5), [hi]]
    x = np.unique(np.round(np.concatenate(parts), 6))
    spacing = np.gradient(x)
    return x, spacing


def _add_ground(b: M.MeshBuilder, lay: Layout, terrain: Terrain, preset: Preset, seed: int) -> None:
    tl = lay.treeline
    ext = 2.0
    west, east = lay.route_x_range
    xcore = (min(lay.x_start, west) - 3.0, east + 3.0)
    ycore = (lay.rows_y[0] - 2.0, lay.rows_y[-1] + 2.0)
    mid = (lay.hedge[1] - xcore[1]) + 0.5
    x, sx = _axis_nodes(tl[0] - ext, tl[1] + ext, xcore, mid)
    y, sy = _axis_nodes(tl[2] - ext, tl[3] + ext, ycore, mid)
    X, Y = np.meshgrid(x, y)
    spacing = np.maximum(sx[None, :], sy[:, None])
    Z = terrain.height(X, Y, spacing)
    verts, faces = M.grid(x, y, Z)
    st = preset.stage
    g0, g1 = np.array(st.grass_rgb[0]), np.array(st.grass_rgb[1])
    mixw = fbm2(X / 3.0, Y / 3.0, seed + 101, octaves=3)[..., None]
    col = g0 * (1 - mixw) + g1 * mixw
    fine = 0.70 + 0.6 * value_noise2(X / 0.12, Y / 0.12, seed + 102)
    col = col * fine[..., None]
    # wheel tracks: bare soil bands 0.65 m either side of each alley centre line
    soil = np.array(SOIL_RGB)
    alleys = (lay.rows_y[:-1] + lay.rows_y[1:]) / 2
    d = np.min(np.abs(np.abs(Y[..., None] - alleys) - 0.65), axis=-1)
    inside = (X > lay.x_start - 2.0) & (X < lay.turn_x)
    track = np.where(inside, np.exp(-(d / 0.13) ** 2), 0.0) * (0.35 + 0.4 * value_noise2(X / 0.5, Y / 0.5, seed + 103))
    col = col * (1 - track[..., None]) + soil * track[..., None] * fine[..., None]
    # darker under the rows (shade of the canopy; weaker without leaves)
    shade = {"dormancy": 0.12, "flowering": 0.22, "harvesting": 0.38}[st.name]
    col = col * (1.0 - shade * terrain.row_strip(X, Y))[..., None]
    rng = np.random.default_rng([seed, 21])
    b.add(verts, faces, col.reshape(-1, 3), GROUND, Material.GROUND, 0,
          jitter=_jitter(rng, Material.GROUND, len(faces)))


# --------------------------------------------------------------------------------------------
# Trees
# --------------------------------------------------------------------------------------------
def _bark_colors(p: np.ndarray, rgb, seed: int) -> np.ndarray:
    n = fbm3(p[:, 0] * 40.0, p[:, 1] * 40.0, p[:, 2] * 7.0, seed, octaves=2)
    return np.asarray(rgb)[None, :] * (0.62 + 0.76 * n)[:, None]


@dataclass
class _Tree:
    """Where one tree stands and how it grows (metres, world frame), drawn before its parts."""
    base: np.ndarray       # (3,) foot of the trunk on the ground
    trunk_height: float    # first scaffold branch above the base
    height: float          # top of the leader above the base
    trunk_radius: float    # at the ground
    lean: np.ndarray       # (2,) x, y offset of the axis per metre of height
    phase: np.ndarray      # (2,) phases of the axis' wiggle in x and y
    zmin: float            # lowest world z of the canopy band: no crown part reaches below it
    inst: int

    @staticmethod
    def draw(rng: np.random.Generator, sp: Species, base: np.ndarray, inst: int) -> "_Tree":
        h_t = rng.uniform(*sp.trunk_height_m)
        height = sp.tree_height_m * rng.uniform(0.92, 1.05)
        r0 = sp.trunk_radius_m * rng.uniform(0.85, 1.15)
        lean = rng.normal(0.0, 0.025, 2)
        phase = rng.uniform(0, 2 * np.pi, 2)
        return _Tree(base, h_t, height, r0, lean, phase, base[2] + sp.canopy_min_m, inst)

    def axis(self, z_rel: np.ndarray) -> np.ndarray:
        """Heights above the base (N,) -> centre of the trunk/leader there (N, 3)."""
        wig = 0.012 * np.sin(z_rel[:, None] * np.array([3.1, 2.3]) + self.phase)
        xy = self.base[None, :2] + self.lean[None, :] * z_rel[:, None] + wig
        return np.concatenate([xy, (self.base[2] + z_rel)[:, None]], 1)

    def trunk_radius_at(self, z_rel: np.ndarray) -> np.ndarray:
        """Trunk radius [m] at heights above the base (N,): tapering by 22 % up to the first
        branch, with a 4 % ripple."""
        z_rel = np.asarray(z_rel, np.float64)
        return (self.trunk_radius * (1.0 - 0.22 * np.clip(z_rel, 0, None) / self.trunk_height)
                * (1.0 + 0.04 * np.sin(z_rel * 17.0 + self.phase[0])))

    def leader_radius(self, z_rel: np.ndarray, r_top: float) -> np.ndarray:
        """Radius of the central leader at heights above the base (N,): from 0.85 x the trunk's
        top radius `r_top` tapering to 6 mm at the top."""
        u = np.clip((z_rel - self.trunk_height) / (self.height - self.trunk_height), 0, 1)
        return np.maximum(r_top * 0.85 * (1 - u) ** 1.2, 0.006)


@dataclass
class _Scaffolds:
    """The scaffold branches of a tree, as polylines."""
    points: np.ndarray   # (branches, K, 3) from the leader outwards
    length: np.ndarray   # (branches,) metres

    def hosts(self, rng: np.random.Generator, tree: _Tree, n: int, umin: float = 0.15
              ) -> tuple[np.ndarray, np.ndarray]:
        """n points (n, 3) where twigs, leaves, flowers and fruit grow: on the branches beyond
        `umin` of their length (longer branches hold more) or, 18 % of them, on the upper leader;
        and their reach (n,) [m], which scales how far leaves spread: 0.25 on the leader, else
        40-100 % of the branch's length, growing towards its tip."""
        nb, K = self.points.shape[:2]
        bl = self.length / self.length.sum()
        on_leader = rng.random(n) < 0.18
        k = rng.choice(nb, n, p=bl)
        uu = rng.uniform(umin, 1.0, n)
        seg = np.minimum((uu * (K - 1)).astype(int), K - 2)
        w = uu * (K - 1) - seg
        p = self.points[k, seg] * (1 - w)[:, None] + self.points[k, seg + 1] * w[:, None]
        zl = rng.uniform(tree.trunk_height + 0.1, tree.height, n)
        p[on_leader] = tree.axis(zl[on_leader])
        reach = np.where(on_leader, 0.25, self.length[k] * (0.4 + 0.6 * uu))
        return p, reach


def _add_tree(b: M.MeshBuilder, rng: np.random.Generator, preset: Preset, base: np.ndarray,
              terrain: Terrain, truth: SceneTruth, row: int, seed: int) -> None:
    """One tree at `base` (3,), its parts drawn from `rng` in this order: the trunk, then either
    one ellipsoid crown or the leader, scaffold branches, what grows on them (twigs, leaves,
    flowers, fruit) and the fruit fallen under the tree. `seed` keys its colour noise."""
    sp, st = preset.species, preset.stage
    tree = _Tree.draw(rng, sp, base, b.new_instance())
    truth.tree_base.append(base.tolist())
    truth.tree_row.append(row)
    truth.tree_trunk_height.append(float(tree.trunk_height))
    truth.tree_height.append(float(tree.height))
    truth.tree_instance.append(tree.inst)
    truth.tree_trunk_diameter.append(float(2.0 * tree.trunk_radius_at(np.array([TRUNK_DIAMETER_HEIGHT_M]))[0]))
    tree_index = len(truth.tree_base) - 1
    r_top = _add_trunk(b, rng, sp, tree, seed + 1)
    if sp.crown == "ellipsoid":
        _add_ellipsoid_crown(b, rng, preset, tree.axis(np.array([tree.trunk_height]))[0],
                             tree.height - tree.trunk_height, tree.inst, seed + 5)
        return
    _add_leader(b, rng, sp, tree, r_top, seed + 2)
    scaffolds = _add_scaffolds(b, rng, sp, tree, r_top, seed + 3)
    if st.twigs_per_tree:
        _add_twigs(b, rng, sp, st.twigs_per_tree, tree, scaffolds, seed + 4)
    if st.leaves_per_tree:
        _add_leaves(b, rng, sp, st, tree, scaffolds)
    if st.flowers_per_tree:
        _add_flowers(b, rng, sp, st.flowers_per_tree, tree, scaffolds)
    nf = rng.integers(st.fruit_per_tree[0], st.fruit_per_tree[1] + 1) if st.fruit_per_tree[1] else 0
    if nf:
        _add_hanging_fruit(b, rng, sp, nf, tree, scaffolds, seed, truth, tree_index)
    if st.fallen_fruit_per_tree:
        _add_fallen_fruit(b, rng, sp, st.fallen_fruit_per_tree, base, terrain, seed, truth, tree_index)


def _add_trunk(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, tree: _Tree, seed: int) -> float:
    """The trunk from the ground (buried 0.15 m) to the first scaffold branch, tapering by 22 %;
    returns its radius at the top [m], where the leader starts."""
    h_t = tree.trunk_height
    zt = np.linspace(-0.15, h_t, max(8, int((h_t + 0.15) / 0.025)))
    pts = tree.axis(zt)
    rad = tree.trunk_radius_at(zt)
    v, f = M.tubes(pts[None], rad[None], 12, cap=False)
    b.add(v, f, _bark_colors(v, sp.bark_rgb, seed), TRUNK, Material.TRUNK, tree.inst,
          jitter=_jitter(rng, Material.TRUNK, len(f)), smooth=True)
    return rad[-1]


def _add_leader(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, tree: _Tree, r_top: float,
                seed: int) -> None:
    """The central leader from the trunk top to the tree top: LEADER_LOW for its first 0.5 m (the
    part the segmenter may read as trunk), then BRANCH."""
    h_t, height = tree.trunk_height, tree.height
    for z0, z1, mat in ((h_t, h_t + LEADER_LOW_M, Material.LEADER_LOW), (h_t + LEADER_LOW_M, height, Material.BRANCH)):
        zl = np.linspace(z0, z1, max(4, int((z1 - z0) / 0.05)))
        v, f = M.tubes(tree.axis(zl)[None], tree.leader_radius(zl, r_top)[None], 8, cap=mat == Material.BRANCH)
        b.add(v, f, _bark_colors(v, sp.bark_rgb, seed) * 1.08, CANOPY, mat, tree.inst,
              jitter=_jitter(rng, mat, len(f)), smooth=True)


def _add_scaffolds(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, tree: _Tree, r_top: float,
                   seed: int) -> _Scaffolds:
    """Scaffold branches up the leader, spread by the golden angle (flattened across the row by
    `along_row_bias`), shorter towards the top, drooping, kept above the canopy band's floor."""
    h_t, height = tree.trunk_height, tree.height
    nb = max(4, int(round(sp.branches_per_tree * rng.uniform(0.85, 1.15))))
    za = np.sort(rng.uniform(h_t + 0.02, height - 0.35, nb))
    za[0] = h_t + 0.02
    golden = np.deg2rad(137.5)
    az = rng.uniform(0, 2 * np.pi) + golden * np.arange(nb) + rng.normal(0, 0.3, nb)
    dxy = np.stack([np.cos(az), np.sin(az) * (1.0 - sp.along_row_bias)], 1)
    dxy = _unit(dxy)
    rel = (za - h_t) / (height - h_t)
    if sp.canopy_shape == "spindle":
        length = sp.canopy_radius_m * (1.0 - 0.8 * rel) * rng.uniform(0.8, 1.2, nb)
    else:
        length = sp.canopy_radius_m * (0.9 - 0.3 * rel) * rng.uniform(0.8, 1.2, nb)
    elev = np.deg2rad(rng.uniform(*sp.branch_elevation_deg, nb))
    K = 4
    u = np.linspace(0, 1, K)
    start = tree.axis(za)
    dirs3 = np.concatenate([dxy * np.cos(elev)[:, None], np.sin(elev)[:, None]], 1)
    bp = (start[:, None, :] + (length[:, None, None] * u[None, :, None]) * dirs3[:, None, :]
          - (sp.branch_droop * length)[:, None, None] * (u ** 2)[None, :, None] * np.array([0, 0, 1.0]))
    bp[..., 2] = np.maximum(bp[..., 2], tree.zmin + 0.01)
    br0 = np.clip(0.45 * tree.leader_radius(za, r_top), 0.007, 0.028)
    brad = br0[:, None] * (1.0 - 0.7 * u[None, :])
    v, f = M.tubes(bp, brad, 6, cap=True)
    b.add(v, f, _bark_colors(v, sp.bark_rgb, seed) * 1.1, CANOPY, Material.BRANCH, tree.inst,
          jitter=_jitter(rng, Material.BRANCH, len(f)), smooth=True)
    return _Scaffolds(bp, length)


def _add_twigs(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, n: int, tree: _Tree,
               scaffolds: _Scaffolds, seed: int) -> None:
    """n twigs, 6-22 cm long, pointing mostly upwards from the branches."""
    p, _ = scaffolds.hosts(rng, tree, n, 0.1)
    d = _unit(_random_dirs(rng, n) + np.array([0, 0, 0.8]))
    tl = rng.uniform(0.06, 0.22, n)
    tp = np.stack([p, p + d * tl[:, None]], 1)
    tp[..., 2] = np.maximum(tp[..., 2], tree.zmin + 0.01)
    v, f = M.tubes(tp, np.tile([0.0045, 0.0025], (n, 1)), 4, cap=True)
    b.add(v, f, _bark_colors(v, sp.bark_rgb, seed) * 1.15, CANOPY, Material.TWIG, tree.inst,
          jitter=_jitter(rng, Material.TWIG, len(f)))


def _add_leaves(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, st: Stage, tree: _Tree,
                scaffolds: _Scaffolds) -> None:
    """About `leaves_per_tree` leaves (rhombi) around the branches, facing outwards, shaded darker
    inside the crown and brighter at its top, 8 % of them yellowing."""
    # 25 % more candidates than leaves: the first n / 1.25 clear of the canopy band's floor are kept
    n = int(st.leaves_per_tree * rng.uniform(0.85, 1.15) * 1.25)
    p, reach = scaffolds.hosts(rng, tree, n)
    off = _random_dirs(rng, n) * (rng.uniform(0.02, 0.16, n) * np.clip(reach / 0.5, 0.6, 1.2))[:, None]
    c = p + off
    L = st.leaf_size_m[0] * rng.uniform(0.75, 1.25, n)
    keep = c[:, 2] > tree.zmin + 0.5 * L + 0.005
    keep &= np.cumsum(keep) <= int(n / 1.25)
    c, L = c[keep], L[keep]
    n = len(c)
    axis_xy = tree.base[:2]
    outward = np.concatenate([c[:, :2] - axis_xy[None], np.zeros((n, 1))], 1)
    ax = _unit(_random_dirs(rng, n) + 0.8 * _unit(outward + 1e-6) - np.array([0, 0, 0.5]))
    side = _unit(np.cross(ax, _random_dirs(rng, n)))
    v, f = M.rhombi(c, ax, side, L, L * st.leaf_size_m[1] / st.leaf_size_m[0])
    rho = np.linalg.norm(c[:, :2] - axis_xy[None], axis=1)
    top = np.clip((c[:, 2] - tree.base[2] - tree.trunk_height) / (tree.height - tree.trunk_height), 0, 1)
    shade = 0.55 + 0.35 * np.clip(rho / (sp.canopy_radius_m * 0.8), 0, 1) + 0.15 * top
    tone = rng.uniform(0.8, 1.2, n) * shade
    leaf = np.asarray(st.leaf_rgb)[None, :] * tone[:, None]
    yellow = rng.random(n) < 0.08
    leaf[yellow] *= np.array([1.5, 1.25, 0.9])
    b.add(v, f, np.repeat(leaf, 4, axis=0), CANOPY, Material.LEAF, tree.inst,
          jitter=_jitter(rng, Material.LEAF, len(f)))


def _add_flowers(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, n: int, tree: _Tree,
                 scaffolds: _Scaffolds) -> None:
    """About n flowers in clusters of five, five-petalled fans with a yellow centre, facing up."""
    p, _ = scaffolds.hosts(rng, tree, max(1, n // 5), 0.2)
    p = p[p[:, 2] > tree.zmin + 0.04]
    nc = len(p)
    c = np.repeat(p, 5, axis=0) + rng.normal(0, 0.025, (5 * nc, 3))
    nrm = _unit(_random_dirs(rng, 5 * nc) + np.array([0, 0, 0.7]))
    v, f = M.fans(c, nrm, rng.uniform(0.014, 0.02, 5 * nc), 5, rng.uniform(0, 2 * np.pi, 5 * nc))
    col = np.asarray(sp.flower_rgb)[None, :] * rng.uniform(0.9, 1.05, (5 * nc, 1))
    col = np.repeat(col, 11, axis=0)
    col[::11] = np.array([0.85, 0.75, 0.25])  # yellow centre (anthers)
    b.add(v, f, col, CANOPY, Material.FLOWER, tree.inst, jitter=_jitter(rng, Material.FLOWER, len(f)))


def _record_fruit(truth: SceneTruth, centers: np.ndarray, radii: np.ndarray, tree_index: int, fallen: bool) -> None:
    truth.fruit_center.extend(centers.tolist())
    truth.fruit_diameter.extend((2.0 * radii).tolist())
    truth.fruit_tree.extend([tree_index] * len(centers))
    truth.fruit_fallen.extend([int(fallen)] * len(centers))


def _add_hanging_fruit(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, n: int, tree: _Tree,
                       scaffolds: _Scaffolds, seed: int, truth: SceneTruth, tree_index: int) -> None:
    """Up to n fruit hanging 1-5 cm below the branches, none reaching below the canopy band."""
    # 30 % more candidates than fruit, so that dropping those too low still leaves about n
    p, _ = scaffolds.hosts(rng, tree, int(n * 1.3), 0.2)
    r = sp.fruit_radius_m * rng.uniform(0.85, 1.15, len(p))
    c = p - np.stack([np.zeros(len(p)), np.zeros(len(p)), r + rng.uniform(0.01, 0.05, len(p))], 1)
    c[:, :2] += rng.normal(0, 0.04, (len(p), 2))
    keep = c[:, 2] - r * sp.fruit_elongation > tree.zmin
    c, r = c[keep][:n], r[keep][:n]
    _record_fruit(truth, c, r, tree_index, fallen=False)
    _add_fruit(b, rng, sp, c, r, seed)


def _add_fallen_fruit(b: M.MeshBuilder, rng: np.random.Generator, sp: Species, mean: float, base: np.ndarray,
                      terrain: Terrain, seed: int, truth: SceneTruth, tree_index: int) -> None:
    """Poisson(`mean`) fruit lying on the ground within 0.1-1 m of the trunk foot `base` (3,)."""
    nff = rng.poisson(mean)
    if nff:
        ang = rng.uniform(0, 2 * np.pi, nff)
        dist = rng.uniform(0.1, 1.0, nff)
        xy = base[None, :2] + np.stack([np.cos(ang), np.sin(ang)], 1) * dist[:, None]
        r = sp.fruit_radius_m * rng.uniform(0.85, 1.1, nff)
        z = terrain.height(xy[:, 0], xy[:, 1]) + 0.6 * r
        centers = np.concatenate([xy, z[:, None]], 1)
        _record_fruit(truth, centers, r, tree_index, fallen=True)
        _add_fruit(b, rng, sp, centers, r, seed, fallen=True)


def _add_ellipsoid_crown(b: M.MeshBuilder, rng: np.random.Generator, preset: Preset, bottom: np.ndarray,
                         crown_height: float, inst: int, seed: int) -> None:
    """The crown as one closed blob (as simpler orchard simulators draw it): an ellipsoid from the
    trunk top `bottom` (3,) up `crown_height` [m], 1.2 x canopy radius along the row, its surface
    moved in or out by up to `crown_roughness_m` with 3-D value noise of ~0.3 m cells."""
    sp, st = preset.species, preset.stage
    unit, faces = M.icosphere(3)
    radii = np.array([1.2 * sp.canopy_radius_m, sp.canopy_radius_m, 0.5 * crown_height])
    centre = bottom + np.array([0.0, 0.0, radii[2]])
    v = unit * radii[None] + centre[None]
    relief = sp.crown_roughness_m * (2.0 * fbm3(v[:, 0] / 0.3, v[:, 1] / 0.3, v[:, 2] / 0.3, seed, octaves=2) - 1.0)
    v = v + unit * relief[:, None]
    rgb = st.leaf_rgb if st.leaves_per_tree else sp.bark_rgb
    col = np.asarray(rgb)[None] * (0.7 + 0.6 * value_noise3(v[:, 0] / 0.1, v[:, 1] / 0.1, v[:, 2] / 0.1, seed + 1))[:, None]
    b.add(v, faces, col, CANOPY, Material.LEAF, inst, jitter=_jitter(rng, Material.LEAF, len(faces)))


def _add_fruit(b: M.MeshBuilder, rng: np.random.Generator, sp, centers: np.ndarray, radii: np.ndarray,
               seed: int, fallen: bool = False) -> None:
    n = len(centers)
    if n == 0:
        return
    sv, sf = M.icosphere(1)
    local = np.repeat(sv[None], n, axis=0).copy()
    e = sp.fruit_elongation
    if e > 1.0:  # pear: elongated, narrow towards the stalk
        top = np.clip(local[..., 2], 0, 1)
        local[..., :2] *= (1.0 - 0.32 * top)[..., None]
        local[..., 2] *= e
    tilt = rng.normal(0, 0.35 if not fallen else 1.4, (n, 2))
    cx, sx_ = np.cos(tilt[:, 0]), np.sin(tilt[:, 0])
    cy, sy_ = np.cos(tilt[:, 1]), np.sin(tilt[:, 1])
    Rx = np.zeros((n, 3, 3)); Rx[:, 0, 0] = 1; Rx[:, 1, 1] = cx; Rx[:, 1, 2] = -sx_; Rx[:, 2, 1] = sx_; Rx[:, 2, 2] = cx
    Ry = np.zeros((n, 3, 3)); Ry[:, 1, 1] = 1; Ry[:, 0, 0] = cy; Ry[:, 0, 2] = sy_; Ry[:, 2, 0] = -sy_; Ry[:, 2, 2] = cy
    R = Rx @ Ry
    v = np.einsum("nij,nkj->nki", R, local) * radii[:, None, None] + centers[:, None, :]
    normals = np.einsum("nij,nkj->nki", R, np.repeat(sv[None], n, axis=0))
    f = (sf[None] + (len(sv) * np.arange(n))[:, None, None]).reshape(-1, 3)
    w = rng.uniform(0, 1, n) ** 2  # mostly the first colour (apple red, pear green-yellow)
    base = np.asarray(sp.fruit_rgb[0])[None] * (1 - w[:, None]) + np.asarray(sp.fruit_rgb[1])[None] * w[:, None]
    # a blush/russet gradient over each fruit, from the local up axis
    blush = 0.8 + 0.35 * np.clip(np.einsum("nij,nkj->nki", R, local)[..., 2] / e, -1, 1)
    col = base[:, None, :] * blush[..., None]
    if fallen:
        col *= 0.75
    inst = b.new_instances(n)
    b.add(v.reshape(-1, 3), f, col.reshape(-1, 3), FRUIT, Material.FRUIT, np.repeat(inst, len(sf)),
          jitter=_jitter(rng, Material.FRUIT, len(f)), smooth=True, normals=normals.reshape(-1, 3))


# --------------------------------------------------------------------------------------------
# Trellis
# --------------------------------------------------------------------------------------------
def _post_positions(lay: Layout, tree_x: np.ndarray) -> np.ndarray:
    sp = lay.species
    a, e = lay.x_start - 0.5 * sp.tree_spacing_m, lay.x_end + 0.5 * sp.tree_spacing_m
    n = max(1, int(round((e - a) / sp.post_spacing_m)))
    while (e - a) / n > MAX_POST_SPAN_M:
        n += 1
    xs = np.linspace(a, e, n + 1)
    mids = (tree_x[:-1] + tree_x[1:]) / 2 if len(tree_x) > 1 else np.array([])
    for k in range(1, n):  # intermediate posts stand between two trees
        if len(mids):
            xs[k] = mids[np.argmin(np.abs(mids - xs[k]))]
    return xs


def _add_trellis(b: M.MeshBuilder, rng: np.random.Generator, lay: Layout, terrain: Terrain, truth: SceneTruth,
                 row: int, y: float, tree_x: np.ndarray, seed: int) -> None:
    sp = lay.species
    xs = _post_positions(lay, tree_x)
    tops = []
    for k, x in enumerate(xs):
        end = k in (0, len(xs) - 1)
        size = sp.post_size_m * (1.25 if end else 1.0)
        px, py = x + rng.normal(0, 0.01), y + rng.normal(0, 0.015)
        z0 = float(terrain.height(px, py))
        height = sp.post_height_m * rng.uniform(0.97, 1.03)
        lean = rng.normal(0, 0.012, 2)
        zz = np.linspace(-0.3, height, max(6, int(height / 0.05)))
        pts = np.stack([px + lean[0] * zz, py + lean[1] * zz, z0 + zz], 1)
        if sp.post_shape == "square":
            v, f = M.tubes(pts[None], np.full((1, len(zz)), size / np.sqrt(2)), 4, cap=True,
                           first_normal=np.array([[np.sqrt(0.5), np.sqrt(0.5), 0.0]]))
        else:
            v, f = M.tubes(pts[None], np.full((1, len(zz)), size / 2), 10, cap=True)
        n = value_noise3(v[:, 0] * 6, v[:, 1] * 6, v[:, 2] * 2.0, seed + 31)
        col = np.asarray(sp.post_rgb)[None] * (0.94 + 0.12 * n)[:, None]
        inst = b.new_instance()
        # square posts are shaded flat (four sides), round ones smooth
        b.add(v, f, col, TRELLIS, Material.POST, inst, jitter=_jitter(rng, Material.POST, len(f)),
              smooth=sp.post_shape != "square")
        tops.append((px, py, z0))
        truth.post_base.append([px, py, z0])
        truth.post_row.append(row)
        truth.post_height.append(float(height))
        truth.post_instance.append(inst)
    # wires between consecutive posts, with a small sag
    segs = []
    for (x0, y0, z0), (x1, y1, z1) in zip(tops[:-1], tops[1:]):
        span = np.hypot(x1 - x0, y1 - y0)
        u = np.linspace(0, 1, max(4, int(span / 1.0) + 1))
        for h in sp.wire_heights_m:
            sag = 0.002 * span * 4 * u * (1 - u)
            p = np.stack([x0 + (x1 - x0) * u, y0 + (y1 - y0) * u, z0 + (z1 - z0) * u + h - sag], 1)
            segs.append(p)
            truth.wire_start.append(p[0].tolist())
            truth.wire_end.append(p[-1].tolist())
            truth.wire_row.append(row)
    if segs:
        K = max(len(s) for s in segs)
        tk = np.linspace(0, 1, K)
        # resample each wire to K points so that they batch into one tube call
        P = np.stack([np.stack([np.interp(tk, np.linspace(0, 1, len(p)), p[:, i]) for i in range(3)], 1)
                      for p in segs])
        v, f = M.tubes(P, np.full(P.shape[:2], 0.003), 4, cap=False)
        inst = np.repeat(b.new_instances(len(P)), len(f) // len(P))
        col = np.full((len(v), 3), 0.55, np.float32)
        b.add(v, f, col, TRELLIS, Material.WIRE, inst, jitter=_jitter(rng, Material.WIRE, len(f)), smooth=True)


# --------------------------------------------------------------------------------------------
# Outside the orchard: hedge, tree line, barn (class 255)
# --------------------------------------------------------------------------------------------
def _perimeter(rect: tuple[float, float, float, float], step: float) -> np.ndarray:
    x0, x1, y0, y1 = rect
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    pts = []
    for a, c in zip(corners[:-1], corners[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(c - a) / step)))
        pts.append(a[None] + (c - a)[None] * np.linspace(0, 1, n, endpoint=False)[:, None])
    return np.concatenate(pts)


def _add_wall(b: M.MeshBuilder, rng: np.random.Generator, rect, terrain: Terrain, h_range, step: float,
              rows: int, rgb, material: Material, seed: int, bump: float) -> None:
    """A closed, displaced vertical sheet along a rectangle: hedge or tree line."""
    p = _perimeter(rect, step)
    p = np.concatenate([p, p[:1]])
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    top = h_range[0] + (h_range[1] - h_range[0]) * fbm2(s / 6.0, np.zeros_like(s) + 3.3, seed, octaves=3)
    top[-1] = top[0]
    z0 = terrain.low(p[:, 0], p[:, 1]) - 0.3
    v = np.linspace(0, 1, rows)
    Z = z0[None, :] + (top[None, :] + 0.3) * v[:, None]
    c = np.array([(rect[0] + rect[1]) / 2, (rect[2] + rect[3]) / 2])
    outward = _unit(np.concatenate([p - c[None], np.zeros((len(p), 1))], 1))
    X, Y = p[None, :, 0].repeat(rows, 0), p[None, :, 1].repeat(rows, 0)
    disp = bump * (2 * fbm3(X / 1.5, Y / 1.5, Z / 1.5, seed + 1, octaves=3) - 1)
    disp[:, -1] = disp[:, 0]
    X = X + disp * outward[None, :, 0]
    Y = Y + disp * outward[None, :, 1]
    verts, faces = M.grid(np.arange(len(p), dtype=np.float64), np.arange(rows, dtype=np.float64), Z)
    verts[:, 0], verts[:, 1] = X.ravel(), Y.ravel()
    n = fbm3(X / 0.4, Y / 0.4, Z / 0.4, seed + 2, octaves=2).ravel()
    col = np.asarray(rgb)[None] * (0.55 + 0.9 * n)[:, None]
    b.add(verts, faces, col, IGNORE, material, 0, jitter=_jitter(rng, material, len(faces)))


def _add_barn(b: M.MeshBuilder, rng: np.random.Generator, lay: Layout, terrain: Terrain) -> None:
    x0 = lay.hedge[1] + 2.5
    y0 = lay.rows_y[1]
    L, W, H, roof = 12.0, 6.0, 6.5, 2.5
    z = float(terrain.low(x0 + W / 2, y0 + L / 2)) - 0.3
    v, f = M.box(np.array([x0, y0, z]), np.array([x0 + W, y0 + L, z + H]))
    col = np.tile(np.array([0.55, 0.50, 0.44]), (len(v), 1)) * (0.9 + 0.2 * hash_unit(5, np.arange(len(v))))[:, None]
    b.add(v, f, col, IGNORE, Material.WALL, 0, jitter=_jitter(rng, Material.WALL, len(f)))
    ridge = z + H + roof
    rv = np.array([[x0 - 0.3, y0 - 0.3, z + H], [x0 + W / 2, y0 - 0.3, ridge], [x0 + W + 0.3, y0 - 0.3, z + H],
                   [x0 - 0.3, y0 + L + 0.3, z + H], [x0 + W / 2, y0 + L + 0.3, ridge], [x0 + W + 0.3, y0 + L + 0.3, z + H]])
    quads = [(0, 1, 4, 3), (1, 2, 5, 4)]
    verts = np.concatenate([rv[list(q)] for q in quads] + [rv[[0, 1, 2]], rv[[3, 5, 4]]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10], [11, 12, 13]])
    cols = np.concatenate([np.tile([0.45, 0.16, 0.10], (8, 1)), np.tile([0.55, 0.50, 0.44], (6, 1))])
    b.add(verts, faces, cols, IGNORE, np.array([Material.ROOF] * 4 + [Material.WALL] * 2), 0,
          jitter=_jitter(rng, Material.ROOF, len(faces)))


# --------------------------------------------------------------------------------------------
def build_orchard(preset: Preset, layout: Layout, seed: int) -> Orchard:
    """Build every part deterministically from `seed` and put the mesh in a ray-casting scene."""
    terrain = Terrain(layout, seed)
    b = M.MeshBuilder()
    truth = SceneTruth.empty()
    _add_ground(b, layout, terrain, preset, seed)
    sp = preset.species
    for row, y in enumerate(layout.rows_y):
        n = int(np.floor((layout.x_end - layout.x_start) / sp.tree_spacing_m + 1e-9)) + 1
        tree_x = layout.x_start + sp.tree_spacing_m * np.arange(n)
        rng = np.random.default_rng([seed, 31, row])
        tree_x = tree_x + rng.uniform(-0.04, 0.04, n)
        for k, x in enumerate(tree_x):
            trng = np.random.default_rng([seed, 32, row, k])
            ty = y + trng.normal(0, 0.02)
            base = np.array([x, ty, float(terrain.height(x, ty))])
            _add_tree(b, trng, preset, base, terrain, truth, row, seed + 1000 * row + k)
        _add_trellis(b, np.random.default_rng([seed, 33, row]), layout, terrain, truth, row, float(y), tree_x, seed + row)
    rng = np.random.default_rng([seed, 41])
    _add_wall(b, rng, layout.hedge, terrain, (2.4, 3.6), 0.2, 12, preset.stage.hedge_rgb, Material.HEDGE, seed + 51, 0.35)
    _add_wall(b, rng, layout.treeline, terrain, (6.0, 11.0), 0.5, 14, np.asarray(preset.stage.hedge_rgb) * 0.8,
              Material.TREELINE, seed + 52, 1.2)
    _add_barn(b, rng, layout, terrain)
    mesh = b.build()
    return Orchard(preset=preset, layout=layout, terrain=terrain, mesh=mesh, truth=truth, scene=raycasting_scene(mesh))
