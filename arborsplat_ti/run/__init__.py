"""The run: the online system of Fig. 1 over a sequence, and the offline studies as its stages.

    from arborsplat_ti.run import OnlineRun, RunOptions
    metrics = OnlineRun("data/pear_harvesting", "runs/pear", cfg, RunOptions()).run()

- online.py: `OnlineRun`, `RunOptions` (stages, poses, schedule, resume);
- keyframe_source.py: odometry (or ground-truth) poses and keyframe selection; tracking_worker.py:
  the odometry process that runs it;
- label_worker.py: the segmentation process; journal.py: tracks, labels, timings, recording,
  progress; checkpoint.py: the resumable checkpoint.
"""
from .checkpoint import CheckpointMismatch
from .folder import RunFolderBusy
from .journal import Progress
from .label_worker import LabelWorkerError
from .online import ONLINE_CHECKPOINT_S, STAGES, OnlineRun, RunError, RunOptions
from .tracking_worker import TrackingWorkerError

__all__ = ["CheckpointMismatch", "RunFolderBusy", "Progress", "LabelWorkerError", "ONLINE_CHECKPOINT_S", "STAGES", "OnlineRun",
           "RunError", "RunOptions", "TrackingWorkerError"]
