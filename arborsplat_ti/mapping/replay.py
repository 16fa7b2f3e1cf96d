"""Keyframe replay (issue 15): past keyframes that see the new keyframe's surroundings are optimised
again while it is mapped, so a Gaussian's labels are the evidence of every view that sees it, not
the last one's.

`KeyframeMemory` keeps, per mapped keyframe, what a later step needs to render and supervise it
again, compactly on the host: pose and intrinsics, the photometric target and the label
confidence as uint8, the labels, the surface depth (float16; for activation) and the set of its
points' covisibility voxels (`replay_voxel_m`, int64 keys). A keyframe is turned back into a
`KeyframeView` (tensors on the device) only while it is replayed, so device memory holds at
most `replay_views` of them. Host memory grows per keyframe by 4 B per label pixel (labels,
confidence, surface: 0.14 MB at 240x150) and the covisibility keys (8 B each, a few thousand),
plus 3 B per render pixel for the image only when colour is replayed (`replay_geometry` or the
final pass; 0.11 MB at 240x150, 1.7 MB at 960x600).

Selection (`KeyframeMemory.select`): the past keyframes sharing at least `replay_min_overlap` of
the new keyframe's covisibility voxels, least replayed first (ties in random order from the
mapper's generator), at most `replay_views` of them: the use budget that keeps every covisible
keyframe coming back instead of the most similar one.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from kernels.voxel_hash import voxel_keys

from .views import KeyframeView, VisibleSpace


@dataclass
class StoredKeyframe:
    stamp_ns: int
    T_world_cam: np.ndarray          # (4, 4) float64
    K_render: np.ndarray             # (3, 3) float32
    K_label: np.ndarray              # (3, 3) float32
    image: np.ndarray | None         # (H, W, 3) uint8 photometric target (sky black); None when
                                     # nothing replays colour (semantics-only replay, no final pass)
    labels: np.ndarray | None        # (h, w) uint8 supervision labels, 255 ignore
    confidence: np.ndarray | None    # (h, w) uint8 label confidence x 255
    surface_m: np.ndarray | None     # (h, w) float16 VisibleSpace surface [m] (inf sky, 0 unknown)
    keys: np.ndarray                 # (k,) int64 sorted unique covisibility voxel keys
    uses: int = 0                    # replay steps it has had

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.image, self.labels, self.confidence, self.surface_m, self.keys)
                   if a is not None)


def covisibility_keys(points_world: torch.Tensor, voxel_m: float) -> np.ndarray:
    """(M, 3) world points -> sorted unique int64 keys of their `voxel_m` voxels."""
    if points_world.shape[0] == 0:
        return np.zeros(0, np.int64)
    return torch.unique(voxel_keys(points_world, voxel_m)).cpu().numpy()


def store_keyframe(view: KeyframeView, confidence: torch.Tensor | None, voxel_m: float,
                   keep_image: bool) -> StoredKeyframe:
    """What replay keeps of a mapped keyframe. confidence: (h, w) float in [0, 1] or None."""
    image = (view.image.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy() if keep_image else None
    conf = None if confidence is None else (confidence.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
    surface = None if view.visible is None else view.visible.surface_m.cpu().numpy().astype(np.float16)
    return StoredKeyframe(view.stamp_ns, view.T_world_cam.copy(), view.K_render.cpu().numpy(),
                          view.K_label.cpu().numpy(), image, None if view.labels_np is None else view.labels_np.copy(),
                          conf, surface, covisibility_keys(view.points_world, voxel_m))


@dataclass
class ReplayView:
    """A past keyframe materialised for the device: its view and its label confidence."""

    index: int                       # in the memory
    view: KeyframeView
    confidence: torch.Tensor | None  # (h, w) float32 in [0, 1]


class KeyframeMemory:
    def __init__(self, voxel_m: float, min_overlap: float, views: int, keep_images: bool):
        self.voxel_m, self.min_overlap, self.views, self.keep_images = voxel_m, min_overlap, views, keep_images
        self.keyframes: list[StoredKeyframe] = []

    def __len__(self) -> int:
        return len(self.keyframes)

    def nbytes(self) -> int:
        return sum(k.nbytes() for k in self.keyframes)

    def add(self, view: KeyframeView, confidence: torch.Tensor | None) -> None:
        self.keyframes.append(store_keyframe(view, confidence, self.voxel_m, self.keep_images))

    def covisible(self, points_world: torch.Tensor) -> list[int]:
        """Past keyframes sharing at least `min_overlap` of these points' covisibility voxels."""
        keys = covisibility_keys(points_world, self.voxel_m)
        if keys.size == 0:
            return []
        return [i for i, k in enumerate(self.keyframes)
                if np.intersect1d(keys, k.keys, assume_unique=True).size >= self.min_overlap * keys.size]

    def select(self, points_world: torch.Tensor, generator: torch.Generator) -> list[int]:
        """The keyframes to replay with a new keyframe: covisible ones, least replayed first."""
        cand = self.covisible(points_world)
        if not cand:
            return []
        tie = torch.rand(len(cand), generator=generator).numpy()
        order = np.lexsort((tie, [self.keyframes[i].uses for i in cand]))
        return [cand[j] for j in order[:self.views]]

    def materialise(self, index: int, device: torch.device, width: int, height: int,
                    near_m: float, far_m: float) -> ReplayView:
        """StoredKeyframe -> ReplayView on the device (render size width x height)."""
        k = self.keyframes[index]
        f32 = dict(dtype=torch.float32, device=device)
        viewmat = torch.as_tensor(np.linalg.inv(k.T_world_cam), **f32)
        K_label = torch.as_tensor(k.K_label, **f32)
        labels_np = k.labels
        visible = None
        if k.surface_m is not None:
            visible = VisibleSpace(viewmat, K_label, torch.from_numpy(k.surface_m.astype(np.float32)), near_m, far_m)
        h, w = (labels_np.shape if labels_np is not None else (height, width))
        view = KeyframeView(
            stamp_ns=k.stamp_ns, T_world_cam=k.T_world_cam, viewmat=viewmat,
            K_render=torch.as_tensor(k.K_render, **f32), K_label=K_label, width=width, height=height,
            label_width=w, label_height=h,
            image=torch.from_numpy(k.image).to(**f32) / 255.0 if k.image is not None else torch.zeros((0, 0, 3), **f32),
            labels=None if labels_np is None else torch.from_numpy(labels_np.astype(np.int64)).to(device),
            labels_np=labels_np, posterior=None, points_world=torch.zeros((0, 3), **f32),
            point_rgb=torch.zeros((0, 3), **f32), point_pixel=np.zeros((0, 2), np.int64),
            point_depth=np.zeros(0, np.float32), full_size=(width, height), gt_labels=None, visible=visible)
        conf = None if k.confidence is None else torch.from_numpy(k.confidence).to(**f32) / 255.0
        return ReplayView(index, view, conf)

    # ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Tensors and plain types only (the checkpoint is read with weights_only=True)."""
        return {"keyframes": [{n: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for n, v in vars(k).items()}
                              for k in self.keyframes]}

    def load_state_dict(self, state: dict) -> None:
        self.keyframes = [StoredKeyframe(**{n: v.numpy() if isinstance(v, torch.Tensor) else v for n, v in k.items()})
                          for k in state["keyframes"]]


@dataclass
class VisibleUnion:
    """What several keyframes see together (the new one and the replayed ones), for activation:
    the interface of `VisibleSpace` that `GaussianStore.activate` uses."""

    spaces: list[VisibleSpace]

    @staticmethod
    def of(spaces: list[VisibleSpace | None]) -> "VisibleSpace | VisibleUnion | None":
        """What the given views see together: None if none has a visible space, the one space
        itself if only one has."""
        known = [s for s in spaces if s is not None]
        return None if not known else known[0] if len(known) == 1 else VisibleUnion(known)

    def contains(self, means: torch.Tensor, reach_m: torch.Tensor) -> torch.Tensor:
        seen = self.spaces[0].contains(means, reach_m)
        for s in self.spaces[1:]:
            seen |= s.contains(means, reach_m)
        return seen

    def box_test(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        tests = [s.box_test() for s in self.spaces]
        return lambda lo_m, hi_m: np.any([seen(lo_m, hi_m) for seen in tests], axis=0)
