"""The online system of the paper's Fig. 1 on one sequence (`arborsplat map`, tools/map.py).

    metrics = OnlineRun(sequence_dir, run_dir, cfg, RunOptions()).run()

Per traversal (training first, then validation), keyframe by keyframe:
1-2. LiDAR odometry on the scan stream and keyframe selection (`KeyframeSource`; or the selector
     on ground-truth poses) in the odometry process (`TrackingWorker`), a few keyframes ahead of
     the rest;
3-4. segmenter + ground-plane tracker + height prior in the segmentation process (`LabelWorker`);
 -   label transfer: every keyframe of both traversals, with its posterior, at its estimated pose,
     to the fusion helper process (`fusion.FusionHelper`), which publishes the semantic cloud;
5-7. the mapper on training keyframes only (`Mapper.process_keyframe`): either
     `steps_per_keyframe` steps (the deterministic schedule: the work does not depend on the
     machine's speed) or until the next keyframe is due in a replay of the keyframe stamps at
     `speed` x real time ("until next", `ReplayClock`: a keyframe is begun once it is released,
     and its steps leave time for its bookkeeping before the next one's release; the replay's
     clock starts when the first keyframe is begun, with the segmenter loaded and the mapper's
     kernels compiled, as a robot starts its drive with the system up). Validation keyframes are
     never optimised; the evaluation renders them from the final map.
Then the outputs are written and the run folder is scored (`evaluation.run_metrics`).

Stages: `RunOptions.stages` says which of track, label, fuse, map run; the offline studies are
the same run with fewer stages (`arborsplat track`: track; `label`: track + label on
ground-truth poses; `fuse`: track + label + fuse on ground-truth poses).

Processes: main (the mapper, bookkeeping), the odometry process, the segmentation process and
the fusion helper, spawned children that exit with their parent (`arborsplat_ti.process`).

Interruption: after training keyframes the mapper, the training-view scores and the run state go
to RUN_DIR/checkpoint.pt (`Checkpointer`); `resume=True` replays odometry and segmentation over
the keyframes already mapped (both deterministic; the fusion helper is fed them again) and
continues. In the deterministic mode the same command gives the same bytes (Taichi and KISS-ICP on
one thread each, the ground plane's RANSAC seeded), so a resumed run ends with the uninterrupted
run's map. On Ctrl-C or an error the map so far and the tracks are written too.
"""
from __future__ import annotations

import importlib.metadata
import json
import logging
import os
import statistics
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from ..config import RunConfig
from ..configtree import ConfigError, to_dict
from ..data.formats import atomic_write_text
from ..data.reader import Sequence, Traversal, open_sequence
from ..evaluation.perceptual import load_lpips
from ..evaluation.run_metrics import evaluate_run
from ..evaluation.training_views import TrainingViewScore
from ..fusion.helper import FusionHelper, FusionResult
from ..fusion.records import FusionInput
from ..inventory import run_inventory
from ..io.recording import make_recorder
from ..mapping.config import apply_variant
from ..mapping.map_io import save_map
from ..mapping.mapper import Mapper, warm_up
from ..mapping.views import prepare_view
from ..segmentation.mono_depth import DEPTH_ANYTHING_DIR_ENV, find_depth_anything_weights
from ..segmentation.segmenter import SEGMENTER_KINDS, find_sam3_weights
from ..types import Keyframe, SemanticTarget
from .checkpoint import Checkpointer
from .folder import RunFolder, sequence_fingerprint
from .journal import MappedKeyframe, Progress, RunJournal
from .label_worker import LabelWorker
from .replay_clock import ReplayClock
from .tracking_worker import TrackingWorker

log = logging.getLogger(__name__)

CODE_VERSION = importlib.metadata.version("arborsplat-ti")

STAGES = ("track", "label", "fuse", "map")

ONLINE_CHECKPOINT_S = 60.0
"""Least wall time between checkpoints with the "until next" schedule [s] (see run.checkpoint)."""


class RunError(RuntimeError):
    """The run stopped; the message says where (file, traversal, keyframe)."""


@dataclass
class RunOptions:
    stages: tuple[str, ...] = STAGES
    steps_per_keyframe: int | None = None   # fixed schedule; None: "until next" at `speed`
    speed: float = 1.0
    variant: str = "full"
    poses: str = "odometry"                 # or "ground-truth"
    device: str = "cpu"
    resume: bool = False
    max_keyframes: int | None = None        # map only the first N training keyframes
    rerun: Path | None = None
    mcap: Path | None = None
    checkpoint_every_s: float | None = None  # least wall time between checkpoints [s]; 0: after
                                            # every training keyframe; None: 0 with the fixed
                                            # schedule, ONLINE_CHECKPOINT_S with "until next"

    @property
    def checkpoint_interval_s(self) -> float:
        if self.checkpoint_every_s is not None:
            return float(self.checkpoint_every_s)
        return 0.0 if self.steps_per_keyframe is not None else ONLINE_CHECKPOINT_S

    def validate(self) -> "RunOptions":
        unknown = set(self.stages) - set(STAGES)
        if unknown or "track" not in self.stages:
            raise ConfigError(f"stages: choose from {', '.join(STAGES)} (track always runs), got {list(self.stages)}")
        if "fuse" in self.stages and "label" not in self.stages:
            raise ConfigError("stages: fuse needs label (the fusion votes the keyframes' labels)")
        if self.steps_per_keyframe is not None and self.steps_per_keyframe < 1:
            raise ConfigError(f"steps per keyframe must be at least 1, got {self.steps_per_keyframe}")
        if not self.speed > 0:
            raise ConfigError(f"speed must be positive, got {self.speed}")
        return self


class OnlineRun:
    """One run over a sequence (see the module docstring); `run()` returns the metrics."""

    def __init__(self, sequence: Sequence | Path | str, out_dir: Path | str, cfg: RunConfig | None = None,
                 opts: RunOptions | None = None, progress: Callable[[Progress], None] | None = None):
        self.opts = (opts or RunOptions()).validate()
        self.cfg = self._resolved_config(cfg or RunConfig())
        self.seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
        labels = "label" in self.opts.stages and self.cfg.mapper.semantics   # Ours-NS: no segmentation
        self.species = self.cfg.species_of(self.seq) if labels else None
        if labels:
            self._check_segmenter()
        self.live_mono_depth = self._live_mono_depth() if labels else None
        self.out = Path(out_dir)
        self.progress = progress
        self.tracker: TrackingWorker | None = None
        self.labels: LabelWorker | None = None
        self.fusion: FusionHelper | None = None
        self.fusion_result: FusionResult | None = None
        self.mapper: Mapper | None = None
        self.score: TrainingViewScore | None = None
        self.start = 0                 # training keyframes already mapped (resume)
        self.done = 0                  # training keyframes mapped (this run and the ones it resumes)
        self.wall_before = 0.0         # wall time of the runs before this one (resume) [s]
        self.journal: RunJournal | None = None
        self.clock: ReplayClock | None = None   # "until next": the training traversal's replay
        self.final_pass: dict | None = None

    def _live_mono_depth(self) -> str | None:
        """The Depth Anything kind to run live on frames without depth_anything/, or None."""
        mode = self.cfg.mono_depth
        missing = any(not f.has("depth_anything") for t in self.seq.traversals.values() for f in t.inline_frames)
        if mode == "none" or not missing:
            return None
        if mode == "auto" and not os.environ.get(DEPTH_ANYTHING_DIR_ENV):
            log.warning("frames without depth_anything/ and no Depth Anything weights ($%s): no sky and no "
                        "overshoot gate on them", DEPTH_ANYTHING_DIR_ENV)
            return None
        find_depth_anything_weights(None)      # checked here, before anything is written
        return "depth-anything"

    def _check_segmenter(self) -> None:
        """Bad segmenter settings are reported before anything is written."""
        kind = self.cfg.segmenter
        if self.cfg.mono_depth not in ("auto", "depth-anything", "none"):
            raise ConfigError(f"mono_depth: unknown {self.cfg.mono_depth!r}; choose auto, depth-anything or none")
        if kind not in (*SEGMENTER_KINDS, "none"):
            raise ConfigError(f"segmenter: unknown {kind!r}; choose one of {', '.join(SEGMENTER_KINDS)}, none")
        if kind == "sam3":
            find_sam3_weights(None)     # the folder named by $ARBORSPLAT_SAM3_DIR, checked, never fetched

    def _resolved_config(self, cfg: RunConfig) -> RunConfig:
        if cfg.segmenter == "none":
            log.warning("segmenter none: no labels, so the map learns colour and geometry only (Ours-NS) "
                        "and no semantic cloud is made")
            self.opts = replace(self.opts, variant="ns")
        mcfg = apply_variant(cfg.mapper, self.opts.variant)
        if self.opts.steps_per_keyframe is not None:
            mcfg = replace(mcfg, steps_per_keyframe=int(self.opts.steps_per_keyframe)).validate()
        return replace(cfg, mapper=mcfg)

    @property
    def identity(self) -> dict:
        """What a checkpoint must have been written by to be resumed."""
        o = self.opts
        return {"sequence": str(self.seq.root.resolve()), "sequence_files": sequence_fingerprint(self.seq.root),
                "code_version": CODE_VERSION, "config": to_dict(self.cfg),
                "options": {"variant": o.variant, "poses": o.poses, "steps_per_keyframe": o.steps_per_keyframe,
                            "stages": list(o.stages)}}     # max_keyframes may grow: a longer map resumes

    # ------------------------------------------------------------------------------------------
    def run(self) -> dict:
        with RunFolder(self.out):      # one run per folder; leftovers of a killed run removed
            return self._run()

    def _run(self) -> dict:
        self._t0 = t_run = time.perf_counter()
        self.journal = RunJournal(self.out, make_recorder(self.opts.rerun, self.opts.mcap), self.progress)
        self._start_mapper()
        try:
            self._start_workers()
            for trav in self.seq.traversals.values():
                self._run_traversal(trav)                   # track, label, fuse, map
            self.fusion_result = self.fusion.close() if self.fusion is not None else None
            self.fusion = None
        except BaseException:
            self._keep_what_was_done()
            raise
        finally:
            self._stop_workers()
        self._write_outputs(self.wall_before + time.perf_counter() - t_run)
        return self._evaluate()

    def _start_mapper(self) -> None:
        if "map" not in self.opts.stages:
            return
        self.checkpoints = Checkpointer(self.out / "checkpoint.pt", self.identity, self.opts.checkpoint_interval_s)
        state = self.checkpoints.load() if self.opts.resume else None
        mcfg = self.cfg.mapper
        self.mapper = Mapper(mcfg, self.opts.device, spill_dir=self.out / "dormant")
        lpips, status = load_lpips(self.opts.device)
        log.info("LPIPS: %s", status)
        self.score = TrainingViewScore(self.mapper.window, lpips)
        if self.opts.steps_per_keyframe is None:    # "until next": compile before the clock starts
            log.info("mapper kernels warmed up in %.1f s", warm_up(mcfg, self.opts.device))
        torch.manual_seed(mcfg.seed)
        if state is not None:
            self.mapper.load_state_dict(state["mapper"])
            self.score.load_state_dict(state["score"])
            torch.set_rng_state(state["torch_rng"])
            self.start, self.wall_before = int(state["keyframes_done"]), float(state["wall_s"])
            self.done = self.start
            log.info("resuming %s after %d training keyframes", self.out, self.start)

    def _start_workers(self) -> None:
        cfg = self.cfg
        self.tracker = TrackingWorker(self.seq.root, self.opts.poses, cfg.odometry, cfg.keyframe_translation_m,
                                      cfg.keyframe_rotation_deg)
        if self.species is None:
            return
        self.labels = LabelWorker(self.seq.root, self.cfg.height_prior_config(self.species), self.cfg.segmenter,
                                  self.cfg.prompt_table(), self.live_mono_depth)
        if "fuse" in self.opts.stages:
            self.fusion = FusionHelper(self.cfg.fusion, publish_path=self.out / "semantic_cloud.ply",
                                       threads=self.cfg.fusion_threads)

    def _stop_workers(self) -> None:
        if self.tracker is not None:
            self.tracker.close()
        if self.labels is not None:
            self.labels.close()
        if self.fusion is not None:
            self.fusion.terminate()

    # ------------------------------------------------------------------------------------------
    def _wants_lidar(self, trav: Traversal) -> bool:
        """Whether the traversal's keyframes need their LiDAR sweeps: the fusion's range gate, the
        map's LiDAR points."""
        return self.fusion is not None or (trav.name == "train" and self.mapper is not None
                                           and self.cfg.mapper.lidar_points)

    def _run_traversal(self, trav: Traversal) -> None:
        stream = self.tracker.keyframes(trav, self.opts.max_keyframes if trav.name == "train" else None,
                                        lidar=self._wants_lidar(trav))
        upcoming: deque[Keyframe] = deque()    # posed and sent to labelling, not yet processed
        online = self.opts.steps_per_keyframe is None and trav.name == "train" and self.mapper is not None
        self.clock = ReplayClock(self.opts.speed) if online else None
        self.tracker.wait_ready()              # the workers are up (the segmenter loaded)
        if self.labels is not None:
            self.labels.wait_ready()
        self.journal.start_traversal(trav.name)
        self._pose_next(stream, upcoming)
        if not upcoming:
            why = "too short, or no camera frame within the LiDAR track"
            if trav.name == "train":
                raise RunError(f"{trav.root}: no keyframe in the training traversal ({why})")
            log.warning("%s: no keyframe in the %s traversal (%s): its metrics are null", trav.root, trav.name, why)
        while upcoming:
            kf = upcoming.popleft()
            self._pose_next(stream, upcoming)    # odometry runs ahead while kf is labelled
            self._keyframe(kf, trav, self._begin(kf))
            if self.clock is not None:
                self.clock.finished()
        if trav.name == "train" and self.mapper is not None:
            self.final_pass = self.mapper.final_pass()     # --refine-steps N (none by default)
            self._checkpoint(final=True)
            save_map(self.out / "map.ply", self.mapper.store)   # the map as trained: validation never changes it
        self.journal.end_traversal(trav, self.tracker.result(),
                                   None if self.labels is None else self.labels.seconds.get(trav.name),
                                   self.start if trav.name == "train" else 0)

    def _pose_next(self, stream: Iterator[Keyframe], upcoming: deque[Keyframe]) -> None:
        kf = next(stream, None)
        if kf is None:
            return
        if self.labels is not None:
            self.labels.submit(kf)
        if self.clock is not None:
            self.clock.posed(kf.stamp_ns)
        upcoming.append(kf)

    def _begin(self, kf: Keyframe) -> float:
        """When keyframe kf is begun [s, perf_counter]: with the "until next" schedule, once the
        replay has released it (its lateness to the journal); keyframes a resumed run replays at
        once."""
        if self.clock is None or kf.index < self.start:
            return time.perf_counter()
        t_kf = self.clock.wait_for(kf.index)
        self.journal.late(t_kf - self.clock.release(kf.index))
        return t_kf

    def _keyframe(self, kf: Keyframe, trav: Traversal, t_kf: float) -> None:
        """One keyframe through Fig. 1: pose, labels, fusion, map."""
        self.journal.pose(kf)                                               # 1-2. its pose
        target = self.labels.get(kf) if self.labels is not None else None  # 3-4. segmenter + height prior
        if target is not None:
            self.journal.labels(kf, target)
        replayed = kf.traversal == "train" and kf.index < self.start
        maps = kf.traversal == "train" and self.mapper is not None and not replayed
        # the keyframe's LiDAR sweep, deskewed: the fusion's range gate and the map's points
        lidar = self.tracker.lidar_world(kf) if self._wants_lidar(trav) else None
        if self.fusion is not None:                                         # label transfer (helper)
            self.fusion.put(FusionInput.from_keyframe(kf, target, lidar_world=lidar))
            self.fusion.poll()
        mapped = None
        if maps:
            mapped = self._map(kf, target, lidar, t_kf)                     # 5-7. active set, seed, optimise
            self.done = kf.index + 1
            self._checkpoint()
        if not replayed:
            self.journal.keyframe(kf, target, mapped, self.mapper, trav, t_kf,
                                  self.fusion.pending if self.fusion is not None else 0)
        else:
            self.journal.report(kf, None, t_kf, self.fusion.pending if self.fusion is not None else 0)
        kf.frame.release()

    def _map(self, kf: Keyframe, target: SemanticTarget | None, lidar, t_kf: float) -> MappedKeyframe:
        """lidar: (L, 3) the keyframe's deskewed sweep in the world, or None."""
        mcfg = self.cfg.mapper
        view = prepare_view(kf.frame, kf.T_world_cam, target, mcfg, self.mapper.device,
                            lidar if mcfg.lidar_points else None)
        # fixed steps, or until the next keyframe is due in the replay
        result = self.mapper.process_keyframe(view, None if self.clock is None else self.clock.stopper(kf.index))
        ssim = self.score.add(result, view, time.perf_counter() - t_kf)
        return MappedKeyframe(result, view, ssim)

    def _checkpoint(self, final: bool = False) -> None:
        if self.checkpoints.after_keyframe(self.done, self._checkpoint_state, final):
            self.mapper.store.dormant.commit()      # spilled blocks only older checkpoints named

    def _checkpoint_state(self) -> dict:
        return {"mapper": self.mapper.state_dict(), "score": self.score.state_dict(),
                "torch_rng": torch.get_rng_state(), "wall_s": self.wall_before + time.perf_counter() - self._t0}

    # ------------------------------------------------------------------------------------------
    def _keep_what_was_done(self) -> None:
        if self.mapper is not None and self.done > 0:
            save_map(self.out / "map.ply", self.mapper.store)
        self.journal.write_tracks()
        self.journal.recorder.close()

    def _write_outputs(self, wall_s: float) -> None:
        j = self.journal
        j.write_tracks()
        fusion = self.fusion_result
        if fusion is not None:
            fusion.naive.to_ply(self.out / "semantic_cloud_naive.ply")
            fusion.fused.to_las(self.out / "semantic_cloud.laz")   # the published cloud, for GIS tools
            j.recorder.log_cloud(j.tracks["train"].stamps_ns[-1], fusion.fused.xyz, fusion.fused.labels)
            if self.cfg.inventory.enabled:   # trees, posts, fruit of the published cloud (and map.ply)
                viewpoints = np.concatenate([np.array(t.poses)[:, :2, 3] for t in j.tracks.values() if t.poses])
                j.recorder.log_inventory(j.tracks["train"].stamps_ns[-1], run_inventory(
                    self.out, self.cfg.inventory, self.cfg.fusion.voxel_size_m, viewpoints))
        atomic_write_text(self.out / "run.json", json.dumps(self._run_info(wall_s), indent=1) + "\n")

    def _run_info(self, wall_s: float) -> dict:
        j, o, fusion = self.journal, self.opts, self.fusion_result
        steps = [r["steps"] for r in self.score.records] if self.score is not None else []
        return {
            "sequence": str(self.seq.root), "species": self.species, "variant": o.variant, "poses": o.poses,
            "stages": list(o.stages),
            "schedule": "fixed" if o.steps_per_keyframe is not None else "until-next",
            "speed": o.speed, "device": str(self.mapper.device if self.mapper is not None else o.device),
            "n_keyframes_train": len(j.tracks["train"].stamps_ns),
            "n_keyframes_val": len(j.tracks["val"].stamps_ns) if "val" in j.tracks else 0,
            "n_gaussians": len(self.mapper.store) if self.mapper is not None else 0,
            "max_active_gaussians": self.score.peak_active if self.score is not None else 0,
            "dormant": self.mapper.store.dormant.summary() if self.mapper is not None else None,
            "steps_per_keyframe_median": float(statistics.median(steps)) if steps else 0.0,
            "wall_s": round(wall_s, 3),
            "fusion_ms_per_keyframe_median": (round(1e3 * float(np.median(fusion.keyframe_seconds())), 3)
                                              if fusion is not None and fusion.keyframes else None),
            "timings": j.timings,
            "config": to_dict(self.cfg),
            "train_views": self.score.to_json() if self.score is not None else None,
            "labels": {name: s.to_json() for name, s in j.label_scores.items()},
            "fusion": fusion.summary() if fusion is not None else None,
            "final_pass": self.final_pass,
        }

    def _evaluate(self) -> dict:
        rec = self.journal.recorder
        try:
            metrics = evaluate_run(self.out, device=self.opts.device, sequence=self.seq)
            rec.log_scalars(self.journal.tracks["train"].stamps_ns[-1], {
                k: float(metrics[k]) for k in ("psnr_train_db", "ssim_train", "psnr_val_db", "miou_tv", "miou_ho",
                                               "cloud_struct_miou_fused", "n_gaussians")
                if metrics.get(k) is not None})
        finally:
            rec.close()
        return metrics
