"""The semantic point cloud (paper Sec. III-D): naive first-view transfer and the fused cloud.

`SemanticCloud.update(record)` takes one keyframe (`FusionInput`) and updates both clouds:

1. observations: every stereo point in front of the camera and inside the image is taken to its
   pixel (floor of its projection with K) and to the label-grid cell covering that pixel (the
   label grid tiles the image in blocks starting at floor(j·W/w), as the height prior's depth
   pooling does); its posterior p_i is the keyframe's height-constrained posterior there
   (renormalised to sum 1); ignore cells (all-zero posterior) give no observation;
2. naive transfer: each observation's voxel takes argmax p_i if no earlier observation reached
   it (`FirstLabelGrid`), ungated;
3. fused: the overshoot gate drops trunk observations behind the monocular surface (`overshoot`),
   the rest are accumulated with weights w_i into the vote grid (`voting`, Taichi kernel).

`fused_cloud()` votes (eq. 5) and applies the height gate (eq. 6) at publication time;
`naive_cloud()` returns the first-view labels. Both are voxel clouds at the same 10 cm grid
(x y z = voxel centre), so they are scored alike.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..classes import NUM_CLASSES, TRUNK
from .config import FusionConfig
from .height_gate import HeightGateStats, height_gate
from .overshoot import fit_mono_affine, overshoot_discard
from .records import FusionInput, SemanticCloudPoints
from .voting import FirstLabelGrid, VoteGrid, evidence_share, observation_weights, vote


@dataclass
class KeyframeFusionStats:
    traversal: str
    index: int
    stamp_ns: int
    points: int             # stereo points received
    observations: int       # in the image, on a labelled (non-ignore) cell
    trunk_observations: int
    overshoot_discarded: int
    mono_fit: bool          # the overshoot gate had an affine fit for this keyframe
    fused: int              # observations accumulated into the vote grid
    new_voxels: int         # fused grid
    new_naive_voxels: int
    seconds: float          # time spent in update()

    def to_dict(self) -> dict:
        return asdict(self)


def label_grid_lookup(n_image: int, n_label: int) -> np.ndarray:
    """(n_image,) label-grid index of each image row/column (blocks start at floor(j·n_image/n_label))."""
    starts = np.floor(np.arange(n_label) * (n_image / n_label)).astype(np.int64)
    return np.searchsorted(starts, np.arange(n_image), side="right") - 1


@dataclass
class KeyframeObservations:
    """Observations of one keyframe (rows = stereo points that project onto a labelled cell)."""

    points_cam: np.ndarray   # (M, 3) float64
    u: np.ndarray            # (M,) int64 image column
    v: np.ndarray            # (M,) int64 image row
    probs: np.ndarray        # (M, C) float32, rows sum to 1


def keyframe_observations(rec: FusionInput) -> KeyframeObservations:
    pts = np.asarray(rec.stereo_points, np.float64)
    K = np.asarray(rec.K, np.float64)
    z = pts[:, 2]
    front = np.isfinite(pts).all(axis=1) & (z > 1e-6)
    pts = pts[front]
    z = pts[:, 2]
    u = np.floor(K[0, 0] * pts[:, 0] / z + K[0, 2])
    v = np.floor(K[1, 1] * pts[:, 1] / z + K[1, 2])
    inside = (u >= 0) & (u < rec.width) & (v >= 0) & (v < rec.height)
    pts, u, v = pts[inside], u[inside].astype(np.int64), v[inside].astype(np.int64)
    post = np.asarray(rec.posterior)
    _, h, w = post.shape
    li = label_grid_lookup(rec.height, h)[v]
    lj = label_grid_lookup(rec.width, w)[u]
    probs = post[:, li, lj].T.astype(np.float32)
    total = probs.sum(axis=1)
    labelled = total > 0
    probs = probs[labelled] / total[labelled, None]
    return KeyframeObservations(pts[labelled], u[labelled], v[labelled], probs)


class SemanticCloud:
    """Naive and fused semantic clouds, updated keyframe by keyframe (in-process; the helper
    process of `helper.py` runs one of these)."""

    def __init__(self, cfg: FusionConfig | None = None, device: torch.device | str = "cpu"):
        self.cfg = cfg or FusionConfig()
        self.device = torch.device(device)
        self.fused = VoteGrid(self.cfg.voxel_size_m, NUM_CLASSES, self.device)
        self.naive = FirstLabelGrid(self.cfg.voxel_size_m, self.device)
        self.history: list[KeyframeFusionStats] = []

    @property
    def keyframes(self) -> int:
        return len(self.history)

    @property
    def nbytes(self) -> int:
        return self.fused.nbytes + self.naive.nbytes

    def update(self, rec: FusionInput) -> KeyframeFusionStats:
        t0 = time.perf_counter()
        cfg = self.cfg
        obs = keyframe_observations(rec)
        T = np.asarray(rec.T_world_cam, np.float64)
        pts_world = torch.from_numpy(obs.points_cam @ T[:3, :3].T + T[:3, 3])
        probs = torch.from_numpy(obs.probs)

        new_naive = self.naive.add(pts_world, probs)

        trunk = obs.probs.argmax(axis=1) == TRUNK
        affine = None
        if cfg.overshoot_gate and rec.mono_inv_depth is not None and rec.stereo_depth is not None:
            affine = fit_mono_affine(rec.mono_inv_depth, rec.stereo_depth, cfg.mono_trim_fraction,
                                     cfg.mono_trim_iterations, cfg.mono_min_pixels, cfg.mono_max_samples)
        if affine is not None:
            mono_at = np.asarray(rec.mono_inv_depth)[obs.v, obs.u]
            discard = overshoot_discard(obs.points_cam[:, 2], mono_at, trunk, affine, cfg.overshoot_t_m)
        else:
            discard = np.zeros(len(trunk), bool)
        keep = torch.from_numpy(~discard)
        ranges = torch.from_numpy(np.linalg.norm(obs.points_cam, axis=1))
        weights = observation_weights(probs, ranges, cfg.range_ref_m, cfg.range_power)
        keep &= weights > 0
        new_fused = self.fused.add(pts_world[keep], probs[keep], weights[keep])

        stats = KeyframeFusionStats(
            traversal=rec.traversal, index=int(rec.index), stamp_ns=int(rec.stamp_ns),
            points=int(len(rec.stereo_points)), observations=int(len(obs.probs)),
            trunk_observations=int(trunk.sum()), overshoot_discarded=int(discard.sum()),
            mono_fit=affine is not None, fused=int(keep.sum()), new_voxels=new_fused,
            new_naive_voxels=new_naive, seconds=time.perf_counter() - t0,
        )
        self.history.append(stats)
        return stats

    def fused_cloud(self) -> tuple[SemanticCloudPoints, HeightGateStats]:
        """Vote (eq. 5) then height gate (eq. 6): the published fused cloud and the gate's stats."""
        cfg = self.cfg
        ev = self.fused.evidence
        labels, _, _ = vote(ev, cfg.beta)
        labels_np = labels.cpu().numpy().astype(np.uint8)
        if cfg.height_gate:
            labels_np, gate = height_gate(self.fused.mean_positions.cpu().numpy(), labels_np,
                                          cfg.height_tau_m, cfg.height_cell_m, cfg.height_min_ground)
        else:
            gate = HeightGateStats(0, 0, 0)
        confidence = evidence_share(ev, torch.from_numpy(labels_np.astype(np.int64))).cpu().numpy()
        cloud = SemanticCloudPoints(self.fused.centres.cpu().numpy(), labels_np, confidence,
                                    self.fused.counts.cpu().numpy().copy())
        return cloud, gate

    def naive_cloud(self) -> SemanticCloudPoints:
        return SemanticCloudPoints(self.naive.centres.cpu().numpy(), self.naive.labels.cpu().numpy().copy(),
                                   self.naive.confidence.cpu().numpy().copy(),
                                   self.naive.counts.cpu().numpy().copy())
