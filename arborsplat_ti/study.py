"""Running the runs of a study (arborsplat_ti.experiments): one after another in this process, or as
Ray tasks on a local or an existing cluster, with one progress display and a final summary.

- Each run (preset x variant x seed) is an ordinary run folder; a finished one (metrics.json) is
  skipped, so a study resumes. A run that fails is reported in one line and the others go on.
- On Ray (`StudyRunner(ray_address=...)`; the optional extra `pip install '.[cluster]'`) every
  run is a task asking for `cpus_per_run` CPUs and, where the cluster has GPUs, `gpus_per_run`
  GPUs (default 1 there, 0 elsewhere); each task runs in a fresh worker process (one Taichi per
  process, `max_calls=1`), never retried. `ray_address="local"` starts a cluster on this machine
  (its CPUs), anything else is passed to `ray.init` (`auto`: the cluster `ray start --head`
  started here; `HOST:6379`; `ray://HOST:10001`). Sequences are generated before any task starts
  and read by path, so on several machines the data root and the output folder must be on a shared
  filesystem at the same path. The workers get the deterministic mode's one Taichi thread
  (`TI_CPU_MAX_NUM_THREADS`, `OMP_WAIT_POLICY`; and `PYTHONPATH`) through the task's runtime
  environment. A local cluster runs its workers at normal priority (Ray's default is niceness
  15); start the nodes of an existing cluster with `RAY_worker_niceness=0 ray start ...` for the
  same.
- Progress (`StudyProgress`): runs done, running, failed and an estimate of the time left (the
  mean duration of the runs finished so far times the runs left, over the runs that fit at once),
  one line per event; then a summary (done, skipped, failed with their errors, wall time).
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from .config import RunConfig
from .run import OnlineRun, RunOptions

# what a Ray worker needs from the driver's environment to run as the deterministic mode does here
WORKER_ENV = ("TI_CPU_MAX_NUM_THREADS", "OMP_WAIT_POLICY", "PYTHONPATH")
RAY_MISSING = "--ray needs Ray, an optional extra: pip install '.[cluster]' (or pip install ray==2.60.0)"


@dataclass(frozen=True)
class PlannedRun:
    row: str               # the table row it belongs to (variant or preset)
    preset: str
    variant: str
    seed: int              # the mapper seed
    sequence: Path
    run_dir: Path

    @property
    def name(self) -> str:
        return f"{self.preset}/{self.variant}/seed{self.seed}"

    @property
    def finished(self) -> bool:
        return (self.run_dir / "metrics.json").is_file()


@dataclass(frozen=True)
class StudyRunner:
    """Where the runs go: None = in this process one after another; else a Ray address ("local")."""

    ray_address: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float | None = None      # None: 1 where the cluster has GPUs, else 0
    arch: str = "auto"                     # each Ray worker's backend (select_backend)


def execute_run(run: PlannedRun, cfg: RunConfig, opts: RunOptions) -> float:
    """Map and evaluate one run of the study (resuming its checkpoint); returns its wall time [s]."""
    t0 = time.perf_counter()
    seeded = replace(cfg, mapper=replace(cfg.mapper, seed=run.seed))
    OnlineRun(run.sequence, run.run_dir, seeded, replace(opts, variant=run.variant, resume=True)).run()
    return time.perf_counter() - t0


def _ray_task(run: PlannedRun, cfg: RunConfig, opts: RunOptions, arch: str) -> float:
    """One run in a Ray worker: its own backend, then `execute_run`."""
    from .backend import select_backend

    backend = select_backend(arch)
    return execute_run(run, cfg, replace(opts, device=str(backend.device)))


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else '(no message)'}"


@dataclass
class StudySummary:
    total: int
    skipped: int = 0                       # finished before this invocation
    done: int = 0
    failed: dict[str, str] = field(default_factory=dict)   # run name -> one-line error
    seconds: dict[str, float] = field(default_factory=dict)  # run name -> wall time of a run done here
    wall_s: float = 0.0
    concurrency: int = 1                   # runs that fit at once
    runner: str = "sequential"

    def text(self) -> str:
        lines = [f"study: {self.done} run(s) done, {self.skipped} finished before, {len(self.failed)} failed, "
                 f"of {self.total}; wall time {_duration(self.wall_s)} ({self.runner}, up to {self.concurrency} at once)"]
        if self.seconds:
            s = sorted(self.seconds.values())
            lines.append(f"  run wall time: median {_duration(s[len(s) // 2])}, sum {_duration(sum(s))}")
        lines += [f"  failed: {name}: {error}" for name, error in self.failed.items()]
        return "\n".join(lines)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


class StudyProgress:
    """The study's progress: a bar (runs done or failed of those to run) with the counts and the
    time left, and one line per event."""

    def __init__(self, summary: StudySummary, to_run: int, log: Callable[[str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.summary, self.to_run, self.clock = summary, to_run, clock
        self.t0 = clock()
        self.running = 0
        self.bar = self.task = None
        self.log = log
        if log is None:             # the bar and the event lines on stderr: stdout is for the table
            from rich.console import Console

            from .progress import progress_bar

            self.bar = progress_bar(transient=False, console=Console(stderr=True, soft_wrap=True))
            self.task = self.bar.add_task("study runs", total=to_run, info="")
            self.log = self.bar.console.print

    def __enter__(self):
        if self.bar is not None:
            self.bar.__enter__()
        self._show(f"study: {self.to_run} run(s) to do, {self.summary.skipped} finished before")
        return self

    def __exit__(self, *exc):
        self.summary.wall_s = self.clock() - self.t0
        return self.bar.__exit__(*exc) if self.bar is not None else None

    def time_left_s(self) -> float | None:
        """Mean wall time of the runs done here x the runs left / the runs at once; None before any is done."""
        durations = list(self.summary.seconds.values())
        if not durations:
            return None
        left = self.to_run - self.summary.done - len(self.summary.failed)
        return sum(durations) / len(durations) * math.ceil(left / max(1, self.summary.concurrency))

    def status(self) -> str:
        s = self.summary
        left = self.time_left_s()
        return (f"{s.done + len(s.failed)}/{self.to_run} ({s.done} done, {self.running} running, {len(s.failed)} "
                f"failed), time left {'unknown' if left is None else '~' + _duration(left)}")

    def started(self, count: int, what: str) -> None:
        self.running += count
        self._show(f"started {what}")

    def finished(self, run: PlannedRun, seconds: float) -> None:
        self.running -= 1
        self.summary.done += 1
        self.summary.seconds[run.name] = seconds
        self._show(f"done {run.name} in {_duration(seconds)}")

    def failed(self, run: PlannedRun, error: str) -> None:
        self.running -= 1
        self.summary.failed[run.name] = error
        self._show(f"FAILED {run.name}: {error}")

    def _show(self, event: str) -> None:
        self.log(f"[{self.status()}] {event}")
        if self.bar is not None:
            self.bar.update(self.task, completed=self.summary.done + len(self.summary.failed),
                            info=f"{self.running} running, {len(self.summary.failed)} failed")


def run_study(planned: list[PlannedRun], cfg: RunConfig, opts: RunOptions, runner: StudyRunner,
              log: Callable[[str], None] | None = None) -> StudySummary:
    """Run the unfinished runs of `planned`; returns the summary (failures included, never raised)."""
    todo = [r for r in planned if not r.finished]
    summary = StudySummary(total=len(planned), skipped=len(planned) - len(todo))
    if not todo:
        return summary
    if runner.ray_address is None:
        with StudyProgress(summary, len(todo), log) as progress:
            _run_sequential(todo, cfg, opts, progress)
    else:
        _run_on_ray(todo, cfg, opts, runner, summary, log)
    return summary


def _run_sequential(todo: list[PlannedRun], cfg: RunConfig, opts: RunOptions, progress: StudyProgress) -> None:
    for run in todo:
        progress.started(1, run.name)
        t0 = time.perf_counter()
        try:
            execute_run(run, cfg, opts)
        except Exception as exc:     # one run's failure is reported; the study goes on
            progress.failed(run, _one_line(exc))
        else:
            progress.finished(run, time.perf_counter() - t0)


def require_ray():
    """The ray module, or a ValueError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ValueError(RAY_MISSING) from None
    return ray


def _run_on_ray(todo: list[PlannedRun], cfg: RunConfig, opts: RunOptions, runner: StudyRunner,
                summary: StudySummary, log: Callable[[str], None] | None) -> None:
    ray = require_ray()
    env = {k: os.environ[k] for k in WORKER_ENV if k in os.environ}
    # a cluster of this machine: the object store holds only the tasks' small arguments, and the
    # workers run at the priority of this process (Ray's default niceness 15 lets every other job on
    # a shared machine go first)
    local = {"include_dashboard": False, "object_store_memory": 100 * 2**20,
             "_system_config": {"worker_niceness": 0}} if runner.ray_address == "local" else {}
    try:
        ray.init(address=runner.ray_address, runtime_env={"env_vars": env}, logging_level="WARNING",
                 log_to_driver=False, **local)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ValueError(f"--ray {runner.ray_address}: no Ray cluster there ({_one_line(exc)})") from None
    try:
        resources = ray.cluster_resources()
        gpus = runner.gpus_per_run if runner.gpus_per_run is not None else (1.0 if resources.get("GPU", 0) else 0.0)
        fits = int(resources.get("CPU", 1) // runner.cpus_per_run) if runner.cpus_per_run > 0 else len(todo)
        if gpus > 0:
            fits = min(fits, int(resources.get("GPU", 0) // gpus))
        if fits < 1:
            raise ValueError(f"no node of the Ray cluster fits a run ({runner.cpus_per_run} CPUs, {gpus} GPUs; "
                             f"the cluster has {resources})")
        summary.concurrency, summary.runner = min(fits, len(todo)), f"Ray {runner.ray_address}"
        task = ray.remote(num_cpus=runner.cpus_per_run, num_gpus=gpus, max_calls=1, max_retries=0)(_ray_task)
        with StudyProgress(summary, len(todo), log) as progress:
            pending = {task.remote(run, cfg, opts, runner.arch): run for run in todo}
            # Ray starts a queued task as a slot frees, in an order of its own: counted, not named
            progress.started(summary.concurrency, f"{summary.concurrency} run(s) on the cluster")
            queued = len(todo) - summary.concurrency
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                run = pending.pop(ref)
                try:
                    progress.finished(run, ray.get(ref))
                except Exception as exc:     # RayTaskError (its cause) or a crashed worker
                    progress.failed(run, _one_line(getattr(exc, "cause", None) or exc))
                if queued:
                    queued -= 1
                    progress.started(1, "the next run")
    finally:
        ray.shutdown()
